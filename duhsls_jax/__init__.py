"""duhsls_jax: a differentiable JAX trajectory optimiser for the dual-helicopter slung-load system.

The front door: the names below are the public API. The plant is in
`duhsls_jax.model`, the controllers in `duhsls_jax.control`, the paper's
studies in `duhsls_jax.studies` (docs/ explains each). Importing the package
prints nothing and changes no JAX setting.
"""

import importlib
from importlib.metadata import PackageNotFoundError, version

from .control import ilqr as ilqr
from .control import lqr as lqr
from .control import lyapunov as lyapunov
from .control import mpc as mpc
from .control.cost import CostWeights as CostWeights
from .control.cost import paper_weights as paper_weights
from .control.ilqr import ILQRConfig as ILQRConfig
from .control.ilqr import ILQRProblem as ILQRProblem
from .control.ilqr import ILQRSolution as ILQRSolution
from .control.ilqr import InitialGuess as InitialGuess
from .control.ilqr import SolverStatus as SolverStatus
from .control.ilqr import design as design
from .model import paper_equations as paper_equations
from .model import simulation as simulation
from .model.discretisation import Discretisation as Discretisation
from .model.discretisation import ModelVectorField as ModelVectorField
from .model.discretisation import euler as euler
from .model.discretisation import linearize as linearize
from .model.discretisation import model_step as model_step
from .model.discretisation import rk4 as rk4
from .model.discretisation import rollout as rollout
from .model.dynamics import energy as energy
from .model.dynamics import hover_control as hover_control
from .model.dynamics import hover_state as hover_state
from .model.dynamics import mechanics as mechanics
from .model.dynamics import state_derivative as state_derivative
from .model.geometry import ANGLES as ANGLES
from .model.geometry import CONTROL_NAMES as CONTROL_NAMES
from .model.geometry import COORDINATES as COORDINATES
from .model.geometry import POSITION as POSITION
from .model.geometry import RATES as RATES
from .model.geometry import STATE_NAMES as STATE_NAMES
from .model.geometry import THRUST_ANGLES as THRUST_ANGLES
from .model.geometry import THRUSTS as THRUSTS
from .model.geometry import Control as Control
from .model.geometry import State as State
from .model.geometry import body_positions as body_positions
from .model.geometry import rotor_hubs as rotor_hubs
from .model.params import Params as Params
from .model.params import control_limits as control_limits
from .model.params import hover_thrusts as hover_thrusts
from .model.params import max_payload as max_payload
from .model.params import require_feasible_payload as require_feasible_payload
from .model.simulation import simulate as simulate
from .model.wind import ConstantWind as ConstantWind
from .model.wind import GustWind as GustWind
from .model.wind import SineWind as SineWind
from .model.wind import StepWind as StepWind
from .model.wind import TabulatedWind as TabulatedWind
from .model.wind import WindyParams as WindyParams
from .model.wind import constant_wind as constant_wind
from .model.wind import gust_wind as gust_wind
from .model.wind import paper_wind_profiles as paper_wind_profiles
from .model.wind import sinusoidal_wind as sinusoidal_wind
from .model.wind import step_wind as step_wind
from .model.wind import tabulate as tabulate_wind
from .model.wind import with_wind as with_wind
from .studies import metrics as metrics
from .studies import scenarios as scenarios

try:
    __version__ = version("duhsls_jax")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

# Loaded on first use: they bring matplotlib and the long-running studies.
_LAZY = {
    "montecarlo": ".studies.montecarlo",
    "plotting": ".studies.plotting",
    "reproduce": ".studies.reproduce",
    "tuning": ".studies.tuning",
}


def __getattr__(name):
    if name in _LAZY:
        module = importlib.import_module(_LAZY[name], __name__)
        globals()[name] = module
        return module
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ANGLES",
    "CONTROL_NAMES",
    "COORDINATES",
    "ConstantWind",
    "Control",
    "CostWeights",
    "Discretisation",
    "GustWind",
    "ILQRConfig",
    "ILQRProblem",
    "ILQRSolution",
    "InitialGuess",
    "ModelVectorField",
    "POSITION",
    "Params",
    "RATES",
    "STATE_NAMES",
    "SineWind",
    "SolverStatus",
    "State",
    "StepWind",
    "THRUSTS",
    "THRUST_ANGLES",
    "TabulatedWind",
    "WindyParams",
    "body_positions",
    "constant_wind",
    "control_limits",
    "design",
    "energy",
    "euler",
    "gust_wind",
    "hover_control",
    "hover_state",
    "hover_thrusts",
    "ilqr",
    "linearize",
    "lqr",
    "lyapunov",
    "max_payload",
    "mechanics",
    "metrics",
    "model_step",
    "montecarlo",
    "mpc",
    "paper_equations",
    "paper_weights",
    "paper_wind_profiles",
    "plotting",
    "reproduce",
    "require_feasible_payload",
    "rk4",
    "rollout",
    "rotor_hubs",
    "scenarios",
    "simulate",
    "simulation",
    "sinusoidal_wind",
    "state_derivative",
    "step_wind",
    "tabulate_wind",
    "tuning",
    "with_wind",
]
