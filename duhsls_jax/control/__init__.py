"""Controllers: the quadratic cost, LQR, the Lyapunov (LMC) controller and iLQR."""

from . import cost as cost
from . import ilqr as ilqr
from . import lqr as lqr
from . import lyapunov as lyapunov

__all__ = ["cost", "ilqr", "lqr", "lyapunov"]
