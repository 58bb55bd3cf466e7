"""The paper's studies: scenarios, metrics, figures, the reproduction, the Monte Carlo sweep, weight tuning.

`scenarios`, `metrics` and `progress` load with the package; `plotting`
(matplotlib), `reproduce`, `montecarlo`, `tuning` and `lmc_gains` load when
first imported.
"""

from . import metrics as metrics
from . import progress as progress
from . import scenarios as scenarios

__all__ = ["metrics", "progress", "scenarios"]
