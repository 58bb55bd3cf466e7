"""The study behind the `LMCGains` defaults: symmetric LMC gains tuned on the Table 4 hover run.

The paper gives no gains for its Lyapunov controller; this search (a log grid,
then Adam on the log-gains through the closed-loop `simulate`) is how ours
were chosen. It is a study, not the controller (`control.lyapunov`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..control.cost import paper_weights, total_cost
from ..control.lyapunov import LMCGains, lmc_policy
from ..model.dynamics import hover_control
from ..model.params import Params
from ..model.simulation import simulate
from .scenarios import hover_reference, table4_state


class TuningResult(NamedTuple):
    """Outcome of `tune_lmc_gains`."""

    gains: LMCGains  # the lowest-cost gains seen
    cost: jnp.ndarray  # () their closed-loop cost
    grid_gains: LMCGains | None  # the best grid point (the Adam start), None without a grid
    history: jnp.ndarray  # (steps + 1,) cost at each Adam iterate, the last after the final step


# Candidate (k_x, k_y, C_x, C_y, C_y3) values of the coarse search, N/m, N s/m, N s^3/m^3.
TUNING_GRID = (
    (10.0, 30.0, 100.0, 300.0),
    (30.0, 100.0, 300.0, 1000.0),
    (100.0, 300.0, 1000.0, 3000.0),
    (100.0, 300.0, 1000.0, 3000.0),
    (1.0, 30.0, 1000.0),
)


def _symmetric_from_log(log_gains):
    return LMCGains.symmetric(*(jnp.exp(log_gains[..., i]) for i in range(5)))


def tune_lmc_gains(
    params: Params | None = None,
    *,
    grid: tuple | None = TUNING_GRID,
    initial: tuple | None = None,
    steps: int = 60,
    learning_rate: float = 0.1,
    duration_s: float = 30.0,
    dt: float = 0.01,
    batch: int = 96,
) -> TuningResult:
    """Tune symmetric LMC gains on the Table 4 hover run: a log grid, then Adam through `simulate`.

    The procedure behind the `LMCGains` defaults: minimise `cost.total_cost`
    (paper Q and R, F = Q, u_ref = hover control) of the hover run, first over every grid combination
    (vmapped in batches), then by Adam on the natural-log gains, starting at
    the best grid point, with `jax.grad` through the RK4 closed loop. Gains
    stay positive and equal for both helicopters. Slow: about 35 s for the
    default grid and 45 s for 60 Adam steps on 2 CPU cores in float64.

    Args:
        params: model and plant parameters; default `Params()`.
        grid: five sequences of candidate (k_x, k_y, C_x, C_y, C_y3), or None
            to start Adam at `initial`.
        initial: Adam start (k_x, k_y, C_x, C_y, C_y3) when `grid` is None.
        steps: Adam steps.
        learning_rate: Adam step size on the log-gains.
        duration_s: run length, s.
        dt: sampling time, s.
        batch: grid points simulated at once.

    Returns:
        TuningResult with the best gains seen.

    Raises:
        ValueError: neither a grid nor an initial point.
    """
    params = Params() if params is None else params
    steps_n = int(round(duration_s / dt))
    initial_state, reference = table4_state(), hover_reference(steps_n)
    control_ref = hover_control(params, initial_state.dtype)
    weights = paper_weights(dtype=initial_state.dtype)

    def cost(log_gains):
        policy = lmc_policy(_symmetric_from_log(log_gains), reference, params)
        run = simulate(policy, initial_state, params, steps=steps_n, dt=dt)
        value = total_cost(run.states, run.controls, reference, control_ref, weights)
        return jnp.where(jnp.isfinite(value), value, jnp.inf)

    if grid is not None:
        points = np.log(np.array(np.meshgrid(*grid, indexing="ij"), float).reshape(5, -1).T)
        batched = jax.jit(jax.vmap(cost))
        values = np.concatenate([np.asarray(batched(jnp.asarray(chunk)))
                                 for chunk in np.array_split(points, max(1, -(-len(points) // batch)))])
        log_gains = jnp.asarray(points[int(np.argmin(values))])
        grid_gains = _symmetric_from_log(log_gains)
    elif initial is not None:
        log_gains, grid_gains = jnp.log(jnp.asarray(initial, dtype=jnp.result_type(float))), None
    else:
        raise ValueError("tune_lmc_gains needs a grid or an initial point")

    value_and_grad = jax.jit(jax.value_and_grad(cost))
    optimiser = optax.adam(learning_rate)
    state = optimiser.init(log_gains)
    history, best = [], (np.inf, log_gains)
    for _ in range(steps):
        value, grad = value_and_grad(log_gains)
        history.append(value)
        if value < best[0]:
            best = (float(value), log_gains)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        with jax.numpy_dtype_promotion("standard"):  # optax mixes its int32 step count with floats
            updates, state = optimiser.update(grad, state)
        log_gains = optax.apply_updates(log_gains, updates)
    final = jax.jit(cost)(log_gains)
    history.append(final)
    if final < best[0]:
        best = (float(final), log_gains)
    return TuningResult(_symmetric_from_log(best[1]), jnp.asarray(best[0]), grid_gains, jnp.stack(history))
