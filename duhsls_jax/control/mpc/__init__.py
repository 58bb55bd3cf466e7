"""Receding-horizon iLQR (MPC): re-plans as it flies, with an offset-free estimate of payload and bias."""

from .config import PREDICTION_INTEGRATOR as PREDICTION_INTEGRATOR
from .config import TERMINAL_COSTS as TERMINAL_COSTS
from .config import MPCConfig as MPCConfig
from .controller import MPCRecord as MPCRecord
from .controller import MPCState as MPCState
from .controller import Plan as Plan
from .controller import RecedingHorizon as RecedingHorizon
from .controller import receding_horizon as receding_horizon
from .controller import shift_plan as shift_plan
from .estimator import Estimate as Estimate
from .estimator import EstimatorSettings as EstimatorSettings
from .estimator import estimator_settings as estimator_settings
from .terminal import HoverLQR as HoverLQR
from .terminal import hover_lqr as hover_lqr
from .terminal import solve_dare as solve_dare
from .terminal import tail_targets as tail_targets

__all__ = [
    "PREDICTION_INTEGRATOR",
    "TERMINAL_COSTS",
    "Estimate",
    "EstimatorSettings",
    "HoverLQR",
    "MPCConfig",
    "MPCRecord",
    "MPCState",
    "Plan",
    "RecedingHorizon",
    "estimator_settings",
    "hover_lqr",
    "receding_horizon",
    "shift_plan",
    "solve_dare",
    "tail_targets",
]
