"""The Monte Carlo payload-mass sweep of Section 4.1 (Table 6, Figure 12): settings, designs, runs, report.

`config` holds a sweep's settings and draws, `controllers` the laws it can
fly (each on the same sampled plants), `tables` its per-run metrics
and verdict rules (each declared once), `permass` the per-mass mode's
designs (one per payload mass, by continuation), `batch` evaluates runs
batched and sharded over devices, `report` turns per-run metrics into
verdicts, statistics, Table 6 and Figure 12, and `run` runs or resumes a
whole sweep chunk by chunk (docs/montecarlo.md).
"""

from .batch import evaluate_runs as evaluate_runs
from .config import MODES as MODES
from .config import PAPER_MASSES as PAPER_MASSES
from .config import REDESIGN_INITS as REDESIGN_INITS
from .config import SweepConfig as SweepConfig
from .config import VerdictThresholds as VerdictThresholds
from .config import design_controllers as design_controllers
from .config import design_nominal as design_nominal
from .config import disturbance_half_widths as disturbance_half_widths
from .config import initial_states as initial_states
from .config import run_masses as run_masses
from .controllers import CONTROLLERS as CONTROLLERS
from .controllers import Controller as Controller
from .permass import MassDesigns as MassDesigns
from .permass import design_summary as design_summary
from .permass import infeasibility as infeasibility
from .permass import solve_designs as solve_designs
from .report import classify_runs as classify_runs
from .report import paired_differences as paired_differences
from .report import summarise as summarise
from .report import table6_markdown as table6_markdown
from .report import verdict_rules as verdict_rules
from .run import check_sweep_memory as check_sweep_memory
from .run import claim_folder as claim_folder
from .run import run_sweep as run_sweep
from .run import settings_hash as settings_hash
from .run import solve_summary as solve_summary
from .tables import METRICS as METRICS
from .tables import RULES as RULES
from .tables import VERDICTS as VERDICTS
from .tables import Metric as Metric
from .tables import Rule as Rule
from .tables import RunMetrics as RunMetrics

__all__ = [
    "CONTROLLERS",
    "METRICS",
    "MODES",
    "PAPER_MASSES",
    "REDESIGN_INITS",
    "RULES",
    "VERDICTS",
    "Controller",
    "MassDesigns",
    "Metric",
    "Rule",
    "RunMetrics",
    "SweepConfig",
    "VerdictThresholds",
    "check_sweep_memory",
    "claim_folder",
    "classify_runs",
    "design_controllers",
    "design_nominal",
    "design_summary",
    "disturbance_half_widths",
    "evaluate_runs",
    "infeasibility",
    "initial_states",
    "paired_differences",
    "run_masses",
    "run_sweep",
    "settings_hash",
    "solve_designs",
    "solve_summary",
    "summarise",
    "table6_markdown",
    "verdict_rules",
]
