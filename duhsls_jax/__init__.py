"""duhsls_jax: a differentiable JAX trajectory optimiser for the dual-helicopter slung-load system."""

from importlib.metadata import PackageNotFoundError, version

from . import ilqr as ilqr
from . import lqr as lqr
from . import lyapunov as lyapunov
from . import metrics as metrics
from . import paper_equations as paper_equations
from . import scenarios as scenarios
from . import simulation as simulation
from .cost import CostWeights as CostWeights
from .cost import paper_weights as paper_weights
from .discretisation import Discretisation as Discretisation
from .discretisation import ModelVectorField as ModelVectorField
from .discretisation import euler as euler
from .discretisation import linearize as linearize
from .discretisation import model_step as model_step
from .discretisation import rk4 as rk4
from .discretisation import rollout as rollout
from .dynamics import energy as energy
from .dynamics import hover_control as hover_control
from .dynamics import hover_state as hover_state
from .dynamics import mechanics as mechanics
from .dynamics import state_derivative as state_derivative
from .geometry import CONTROL_NAMES as CONTROL_NAMES
from .geometry import STATE_NAMES as STATE_NAMES
from .geometry import body_positions as body_positions
from .geometry import rotor_hubs as rotor_hubs
from .ilqr import ILQRConfig as ILQRConfig
from .ilqr import ILQRProblem as ILQRProblem
from .ilqr import ILQRSolution as ILQRSolution
from .ilqr import InitialGuess as InitialGuess
from .params import Params as Params
from .params import control_limits as control_limits
from .params import hover_thrusts as hover_thrusts
from .params import max_payload as max_payload
from .params import require_feasible_payload as require_feasible_payload
from .simulation import simulate as simulate
from .wind import constant_wind as constant_wind
from .wind import gust_wind as gust_wind
from .wind import paper_wind_profiles as paper_wind_profiles
from .wind import sinusoidal_wind as sinusoidal_wind
from .wind import step_wind as step_wind

try:
    __version__ = version("duhsls_jax")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

__all__ = sorted(
    [
        "CONTROL_NAMES",
        "CostWeights",
        "ILQRConfig",
        "ILQRProblem",
        "ILQRSolution",
        "InitialGuess",
        "control_limits",
        "ilqr",
        "lqr",
        "lyapunov",
        "metrics",
        "paper_weights",
        "scenarios",
        "simulate",
        "simulation",
        "Discretisation",
        "ModelVectorField",
        "Params",
        "STATE_NAMES",
        "body_positions",
        "constant_wind",
        "energy",
        "euler",
        "gust_wind",
        "hover_control",
        "hover_state",
        "hover_thrusts",
        "linearize",
        "max_payload",
        "mechanics",
        "model_step",
        "paper_equations",
        "paper_wind_profiles",
        "require_feasible_payload",
        "rk4",
        "rollout",
        "rotor_hubs",
        "sinusoidal_wind",
        "state_derivative",
        "step_wind",
    ]
)
