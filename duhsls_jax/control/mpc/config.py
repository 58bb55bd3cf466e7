"""The receding horizon's static settings: horizon, re-plan interval, iteration budgets, terminal cost."""

from __future__ import annotations

import dataclasses

from ..ilqr import ILQRConfig

TERMINAL_COSTS = ("lqr", "lqr-hold", "stage")
# The plans predict with explicit Euler steps of Ts (Eq. 13) whatever the plant integrates with: one re-plan
# (horizon 200, one iteration, float64, one core) took 1.9 ms median with Euler against 3.7 ms with RK4,
# and on the RK4 plant the flights land as close (the estimate absorbs the integration error):
# benchmarks/results/mpc.json, `latency`, `compared.latency_prediction_rk4`, `compared.prediction_rk4_*`.
PREDICTION_INTEGRATOR = "euler"


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """What shapes a receding-horizon controller's compiled code (hashable, static).

    Attributes:
        horizon: H, samples each plan looks ahead (H Ts seconds).
        replan_interval: r, samples between re-plans; in between the current
            plan's time-varying law u = u_k + K_k (x - x_k) flies. 1: a
            re-plan every sample.
        iterations: iLQR iterations per re-plan (a fixed budget; 1 is the
            real-time iteration). A re-plan stops earlier when it converges.
        warmup_iterations: the budget of the first plan, solved before the
            first sample from the first measurement.
        terminal: "lqr" (default): F = the stationary LQR value P of the
            design model at hover (`terminal.hover_lqr`), its target the
            LQR value of tracking the rest of the flight's command
            (`terminal.tail_targets`); "lqr-hold": the same P, its target
            the command at the horizon's end (as if held from there);
            "stage": F = Q, the same target.
        estimate_wind: the estimator estimates the wind speed beside the
            payload, and the prediction model has drag (`estimator`); False:
            the payload alone, and the design model has no drag.
        solver: the iLQR settings of every plan (`ts`, integrator, line
            search, limits); its `max_iterations` is replaced by the budgets.
            With `differentiable=True` every re-plan runs its budget as an
            unrolled scan, and the whole closed loop is differentiable with
            respect to the controller's data (weights, design model,
            reference) by reverse mode.
            Default: `ILQRConfig()` with `PREDICTION_INTEGRATOR` (Euler).
    """

    horizon: int = 200
    replan_interval: int = 10
    iterations: int = 1
    warmup_iterations: int = 50
    terminal: str = "lqr"
    estimate_wind: bool = True
    solver: ILQRConfig = ILQRConfig(integrator=PREDICTION_INTEGRATOR)

    def __post_init__(self):
        for name in ("horizon", "replan_interval", "iterations", "warmup_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"MPCConfig.{name} = {value!r} must be an integer >= 1")
        if self.replan_interval > self.horizon:
            raise ValueError(f"MPCConfig.replan_interval = {self.replan_interval} must be at most "
                             f"horizon = {self.horizon}: between re-plans the plan's law must exist")
        if self.terminal not in TERMINAL_COSTS:
            raise ValueError(f"MPCConfig.terminal = {self.terminal!r} is unknown: use one of "
                             f"{TERMINAL_COSTS}")
        if not isinstance(self.solver, ILQRConfig):
            raise ValueError(f"MPCConfig.solver = {self.solver!r} must be an ILQRConfig")

    @property
    def replan_solver(self) -> ILQRConfig:
        """The settings of every re-plan: `solver` with `iterations` as its cap."""
        return dataclasses.replace(self.solver, max_iterations=self.iterations)

    @property
    def warmup_solver(self) -> ILQRConfig:
        """The settings of the first plan: `solver` with `warmup_iterations` as its cap."""
        return dataclasses.replace(self.solver, max_iterations=self.warmup_iterations)
