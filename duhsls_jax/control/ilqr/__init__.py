"""iLQR (the paper's Section 3.2): problem and result types, the solver, its forward pass, its gradients."""

from .gradient import GRADIENTS as GRADIENTS
from .gradient import Design as Design
from .gradient import design as design
from .line_search import feedback_rollout as feedback_rollout
from .line_search import trajectory_cost as trajectory_cost
from .solver import INITIALISATIONS as INITIALISATIONS
from .solver import ilqr_policy as ilqr_policy
from .solver import initial_guess as initial_guess
from .solver import initial_loop as initial_loop
from .solver import iteration as iteration
from .solver import solve as solve
from .solver import solve_unchecked as solve_unchecked
from .solver import validate_problem as validate_problem
from .types import VARIANTS as VARIANTS
from .types import ILQRConfig as ILQRConfig
from .types import ILQRProblem as ILQRProblem
from .types import ILQRSolution as ILQRSolution
from .types import InitialGuess as InitialGuess
from .types import SolverStatus as SolverStatus
from .types import status_name as status_name

__all__ = [
    "GRADIENTS",
    "INITIALISATIONS",
    "VARIANTS",
    "Design",
    "ILQRConfig",
    "ILQRProblem",
    "ILQRSolution",
    "InitialGuess",
    "SolverStatus",
    "design",
    "feedback_rollout",
    "ilqr_policy",
    "initial_guess",
    "initial_loop",
    "iteration",
    "solve",
    "solve_unchecked",
    "status_name",
    "trajectory_cost",
    "validate_problem",
]
