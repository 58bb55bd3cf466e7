"""The plant: parameters, geometry, wind, Lagrangian dynamics, printed equations, discretisation, rollout."""

from . import discretisation as discretisation
from . import dynamics as dynamics
from . import geometry as geometry
from . import paper_equations as paper_equations
from . import params as params
from . import simulation as simulation
from . import wind as wind

__all__ = ["discretisation", "dynamics", "geometry", "paper_equations", "params", "simulation", "wind"]
