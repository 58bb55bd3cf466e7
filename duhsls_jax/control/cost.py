"""The quadratic tracking cost of the paper's Eq. (15) and its weights.

J = 1/2 (X_N - Xc_N)' F (X_N - Xc_N)
  + 1/2 sum_{k<N} [(X_k - Xc_k)' Q (X_k - Xc_k) + (u_k - u_ref_k)' R (u_k - u_ref_k)]

The paper penalises u itself (u_ref = 0, "paper-literal"); our default u_ref
is the hover equilibrium control, a deviation cost (see README: with the
paper's R, holding the 5390 N hover thrust costs as much as a 44 m height
error, so the literal cost trades height for thrust).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..model.geometry import NUM_CONTROLS, NUM_STATES
from ..validation import check_finite, is_concrete

PAPER_Q_DIAGONAL = (102.0, 305.0, 510.0, 510.0, 8200.0, 8200.0, 8200.0,
                    250.0, 500.0, 5100.0, 5150.0, 5000.0, 5000.0, 5000.0)
PAPER_R_DIAGONAL = (0.01, 0.01, 0.001, 0.001)
CONTROL_REFERENCES = ("hover", "zero")


class CostWeights(NamedTuple):
    """Weights of Eq. (15): state Q (14, 14), control R (4, 4), terminal F (14, 14)."""

    Q: jnp.ndarray
    R: jnp.ndarray
    F: jnp.ndarray

    @classmethod
    def from_diagonals(cls, diagonals: dict, dtype=None) -> CostWeights:
        """Diagonal weights from {"Q": 14, "R": 4, "F": 14 numbers} (a tuning.json's `weights`)."""
        return cls(*(jnp.diag(jnp.asarray(diagonals[k], dtype=dtype or float)) for k in ("Q", "R", "F")))


def paper_weights(terminal_scale: float = 1.0, dtype=None) -> CostWeights:
    """The paper's hover weights (Section 4.1); F = terminal_scale * Q.

    The paper gives no F; we use F = Q (terminal_scale = 1) by default.
    """
    Q = jnp.diag(jnp.asarray(PAPER_Q_DIAGONAL, dtype=dtype))
    R = jnp.diag(jnp.asarray(PAPER_R_DIAGONAL, dtype=dtype))
    return CostWeights(Q, R, terminal_scale * Q)


WEIGHT_ROUND_OFF = 100  # the weight rules' tolerance, in eps of the dtype times the matrix's scale


def _weight_rule(name: str, matrix, xp):
    """(symmetric, definite, smallest eigenvalue) of one weight, in numpy (`xp=np`) or jax.numpy (traced).

    The one statement of the rules (`validate_weights`, `weights_are_valid`):
    symmetric, and positive semi-definite (R: definite) up to
    `WEIGHT_ROUND_OFF` eps of the dtype times the matrix's scale (its largest
    entry, at least 1). A matrix that is not finite fails both.
    """
    scale = xp.maximum(xp.max(xp.abs(matrix)), 1.0)
    tolerance = WEIGHT_ROUND_OFF * xp.finfo(matrix.dtype).eps * scale
    symmetric = xp.max(xp.abs(matrix - matrix.T)) <= tolerance
    smallest = xp.min(xp.linalg.eigvalsh(0.5 * (matrix + matrix.T)))
    definite = smallest > 0 if name == "R" else smallest >= -tolerance
    return symmetric, definite, smallest


def validate_weights(weights: CostWeights, n_states: int = NUM_STATES,
                     n_controls: int = NUM_CONTROLS) -> None:
    """Raise ValueError unless Q, F are symmetric PSD and R symmetric PD (shapes always, values if concrete).

    Traced weights are checked by `weights_are_valid` instead (`ilqr.design`'s status).
    """
    shapes = {"Q": (n_states, n_states), "R": (n_controls, n_controls), "F": (n_states, n_states)}
    for name, shape in shapes.items():
        matrix = getattr(weights, name)
        if np.shape(matrix) != shape:
            raise ValueError(f"weight {name} must have shape {shape}, got {np.shape(matrix)}")
        check_finite(f"weight {name}", matrix)
        if not is_concrete(matrix):
            continue
        m = np.asarray(matrix)
        m = m if np.issubdtype(m.dtype, np.floating) else m.astype(float)
        symmetric, definite, smallest = _weight_rule(name, m, np)
        if not symmetric:
            raise ValueError(f"weight {name} must be symmetric: max |{name} - {name}'| = "
                             f"{float(np.max(np.abs(m - m.T))):.3g}")
        if not definite:
            kind = "positive definite" if name == "R" else "positive semi-definite"
            raise ValueError(f"weight {name} must be {kind}: its smallest eigenvalue is "
                             f"{float(smallest):.3g}")


def weights_are_valid(weights: CostWeights):
    """`validate_weights`'s rules as a bool array (traced weights too): finite, symmetric, PSD (R: PD)."""
    rules = [jnp.all(jnp.isfinite(m)) & jnp.all(jnp.stack(_weight_rule(name, m, jnp)[:2]))
             for name, m in zip(CostWeights._fields, weights)]
    return jnp.all(jnp.stack(rules))


def stage_costs(states, controls, reference, control_ref, weights: CostWeights):
    """Per-step costs (N,) and the terminal cost, for states (N+1, 14), controls (N, 4).

    `reference` is (N + 1, 14); `control_ref` is (N, 4) or one (4,) control for every step.
    """
    dx = states - reference
    du = controls - jnp.broadcast_to(control_ref, controls.shape)
    running = 0.5 * (jnp.einsum("ki,ij,kj->k", dx[:-1], weights.Q, dx[:-1])
                     + jnp.einsum("ki,ij,kj->k", du, weights.R, du))
    terminal = 0.5 * dx[-1] @ weights.F @ dx[-1]
    return running, terminal


def total_cost(states, controls, reference, control_ref, weights: CostWeights):
    """J of Eq. (15); NaN becomes +inf so comparisons reject it."""
    running, terminal = stage_costs(states, controls, reference, control_ref, weights)
    cost = jnp.sum(running) + terminal
    return jnp.where(jnp.isnan(cost), jnp.inf, cost)
