"""Controllers: the quadratic cost, LQR, the Lyapunov (LMC) controller, iLQR and the receding-horizon iLQR."""

from . import cost as cost
from . import ilqr as ilqr
from . import lqr as lqr
from . import lyapunov as lyapunov
from . import mpc as mpc

__all__ = ["cost", "ilqr", "lqr", "lyapunov", "mpc"]
