"""The solver's input rules on values that may be traced: flags, and the NaN that carries them.

`validate_problem` refuses a bad concrete input; under `jit`, `vmap` or
`grad` the values are not known when it runs, so `solve` and `design`
check the same rules here, as bool arrays (`input_defects`), and make every
output and cotangent NaN where one fails (`nan_where`), with a status that
says why. Each rule is also a `checkify.debug_check` naming its input.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import checkify

from ...model.params import Params, max_payload
from ...model.wind import WindyParams
from ...validation import all_finite
from ..cost import weights_are_valid
from .types import ILQRProblem, SolverStatus


def input_defects(problem: ILQRProblem):
    """(invalid, infeasible): `validate_problem`'s rules on values, as bool arrays that may be traced.

    invalid: an initial state, reference, control reference or params entry
    that is not finite, a weight that is not finite, symmetric and positive
    semi-definite (R: definite), or a control limit that is NaN or not below
    its upper limit; infeasible: a DUH-SLS payload m3 above `max_payload`.
    Each rule is also a `checkify.debug_check` naming its input, so
    `checkify.checkify(design)` raises where `design` returns a status.
    """
    problem = jax.lax.stop_gradient(problem)
    rules = [(all_finite(getattr(problem, name)), f"{name} holds a value that is not finite", ())
             for name in ("initial_state", "reference", "control_ref", "params")]
    rules.append((weights_are_valid(problem.weights), "a weight (Q, R, F) is not finite, symmetric and "
                  "positive semi-definite (R: definite): smallest eigenvalues {}, {}, {}",
                  tuple(jnp.linalg.eigvalsh(0.5 * (w + w.T))[0] for w in problem.weights)))
    low, high = problem.control_lower, problem.control_upper
    rules.append((jnp.all(low < high), "control_lower = {} must be below control_upper = {} (NaN: use -inf / "
                  "+inf for no bound)", (low, high)))
    for holds, message, values in rules:
        checkify.debug_check(holds, message, *values)
    invalid = ~jnp.all(jnp.stack([holds for holds, _, _ in rules]))
    params = problem.params.params if isinstance(problem.params, WindyParams) else problem.params
    infeasible = jnp.array(False)
    if isinstance(params, Params):
        limit = max_payload(params)
        infeasible = ~(jnp.asarray(params.m3) <= limit)
        checkify.debug_check(~infeasible, "payload m3 = {} kg is infeasible: the thrust limit holds at most "
                             "{} kg in hover", jnp.asarray(params.m3), jnp.asarray(limit))
    return invalid, infeasible


def nan_where(invalid, tree):
    """`tree` with every float entry NaN where `invalid` (a bool array), unchanged bit for bit elsewhere.

    The factor is constant, so every cotangent through it is NaN where
    `invalid` too: no masked path of the solve can turn it into a zero. It
    is weakly typed, so every leaf keeps its dtype (a float32 problem's
    Python-number params stay weak, as they came).
    """
    scale = jnp.where(invalid, jnp.nan, 1.0)
    return jax.tree.map(lambda x: x * scale if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree)


def defect_status(invalid, infeasible, status):
    """INVALID_INPUT where `invalid`, else INFEASIBLE where `infeasible`, else `status` (int arrays)."""
    return jnp.where(invalid, SolverStatus.INVALID_INPUT,
                     jnp.where(infeasible, SolverStatus.INFEASIBLE, status)).astype(jnp.asarray(status).dtype)
