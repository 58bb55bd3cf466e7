"""Tuning Q, R, F by gradient through the iLQR design (or the receding horizon) and the closed loop."""

from .objective import ClosedLoopTerms as ClosedLoopTerms
from .objective import LogWeights as LogWeights
from .objective import ObjectiveCoefficients as ObjectiveCoefficients
from .objective import OptimiserState as OptimiserState
from .objective import StepRecord as StepRecord
from .objective import closed_loop_terms as closed_loop_terms
from .objective import objective_and_grad as objective_and_grad
from .objective import objective_value as objective_value
from .objective import optimise as optimise
from .objective import paper_log_weights as paper_log_weights
from .objective import weighted_objective as weighted_objective
from .run import CONTROLLERS as CONTROLLERS
from .run import MPC_TUNING as MPC_TUNING
from .run import QUICK as QUICK
from .run import TuningConfig as TuningConfig
from .run import run_tuning as run_tuning
from .run import skipped_wind_cases as skipped_wind_cases
from .run import stack_trees as stack_trees
from .step import no_gradient_reason as no_gradient_reason
from .step import unverified_designs as unverified_designs

__all__ = [
    "CONTROLLERS",
    "MPC_TUNING",
    "QUICK",
    "ClosedLoopTerms",
    "LogWeights",
    "ObjectiveCoefficients",
    "OptimiserState",
    "StepRecord",
    "TuningConfig",
    "closed_loop_terms",
    "no_gradient_reason",
    "objective_and_grad",
    "objective_value",
    "optimise",
    "paper_log_weights",
    "run_tuning",
    "skipped_wind_cases",
    "stack_trees",
    "unverified_designs",
    "weighted_objective",
]
