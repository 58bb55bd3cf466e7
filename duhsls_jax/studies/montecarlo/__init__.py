"""The Monte Carlo payload-mass sweep of Section 4.1 (Table 6, Figure 12): settings, batch, report, run.

`config` holds a sweep's settings and draws, `batch` evaluates runs batched
and sharded over devices, `report` turns per-run metrics into verdicts,
statistics, Table 6 and Figure 12, and `run` runs or resumes a whole sweep
chunk by chunk (docs/montecarlo.md).
"""

from .batch import RunMetrics as RunMetrics
from .batch import evaluate_runs as evaluate_runs
from .batch import window_steps as window_steps
from .config import MODES as MODES
from .config import PAPER_MASSES as PAPER_MASSES
from .config import SweepConfig as SweepConfig
from .config import design_nominal as design_nominal
from .config import disturbance_half_widths as disturbance_half_widths
from .config import initial_states as initial_states
from .config import run_masses as run_masses
from .report import summarise as summarise
from .report import table6_markdown as table6_markdown
from .run import run_sweep as run_sweep
from .run import settings_hash as settings_hash

__all__ = [
    "MODES",
    "PAPER_MASSES",
    "RunMetrics",
    "SweepConfig",
    "design_nominal",
    "disturbance_half_widths",
    "evaluate_runs",
    "initial_states",
    "run_masses",
    "run_sweep",
    "settings_hash",
    "summarise",
    "table6_markdown",
    "window_steps",
]
