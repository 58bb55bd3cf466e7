"""One training step of a tuning: the retry, warm-start and no-gradient policy around an evaluation.

`training_step` calls the training objective (`run_tuning` passes the
scenarios' summed `objective_and_grad`; the tests a fake one) and decides,
from its value, gradient and the designs' statuses, whether to solve again,
which warm start the next solve gets and what to tell the user. It is pure
apart from the evaluation it calls: what one step hands the next is a
`TrainingState`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ...control import ilqr
from ...control.ilqr.kkt import KKT_TOLERANCE
from .objective import LogWeights


class TrainingState(NamedTuple):
    """What a training step hands the next."""

    guess: object  # the next solve's warm start (ilqr.InitialGuess, stacked over the scenarios)
    status: list[str] | None  # the last attempt's solver status per scenario; None before the first step
    approximate: list[str]  # scenarios whose gradient was Gauss-Newton at the last step


class StepOutcome(NamedTuple):
    """`training_step`'s result."""

    value: float  # the training objective (the last attempt's)
    grads: LogWeights  # its gradient (NaN where there is none)
    state: TrainingState  # for the next step
    attempts: list[list[str]]  # per attempt, per scenario: "<status>, KKT residual <r>"
    messages: list[str]  # lines for the progress output, in order


def training_step(evaluate: Callable, log_weights: LogWeights, before: TrainingState, *, names, gradient: str,
                  retries: int) -> StepOutcome:
    """Evaluate the training objective at `log_weights`, solving again where a retry can give a gradient.

    Args:
        evaluate: (log_weights, guess) -> (value: float, aux, grads), aux
            with "status" (S,) solver status codes, "kkt_residual" (S,) and
            "guess" (the designs reached, a warm start).
        log_weights: where to evaluate.
        before: the previous step's `TrainingState` (its guess is the warm start).
        names: the S training scenarios.
        gradient: "implicit" or "unrolled".
        retries: implicit path: how many times an attempt with a finite
            value but no gradient is solved again from the designs it
            reached (its warm start), at the same weights.

    Returns:
        The last attempt's value and gradient, the next `TrainingState`
        (implicit path: the designs reached when value and designs are
        finite, else the old warm start; unrolled: always the old one, since
        an unrolled solve started at its optimum stops after one Gauss-Newton
        step, and its derivative is then that step's, not the optimum's),
        every attempt's statuses, and the messages: why there is no
        gradient, or (implicit path) which designs gave a Gauss-Newton
        gradient, said only when that set differs from the last step's.
    """
    implicit = gradient == "implicit"
    guess, attempts = before.guess, []
    for _ in range(1 + (retries if implicit else 0)):
        value, aux, grads = evaluate(log_weights, guess)
        status = [ilqr.status_name(s) for s in np.asarray(aux["status"]).round().astype(int)]
        kkt = np.asarray(aux["kkt_residual"])
        residuals = kkt if implicit else None
        attempts.append([f"{s}, KKT residual {r:.1e}" for s, r in zip(status, kkt)])
        finite = math.isfinite(value) and all(bool(jnp.all(jnp.isfinite(a))) for a in aux["guess"])
        if implicit and finite:
            guess = aux["guess"]
        has_gradient = all(bool(jnp.all(jnp.isfinite(g))) for g in grads)
        if not finite or has_gradient:
            break  # a gradient, or nothing to retry from
    approximate = unverified_designs(names, status, residuals)
    messages = []
    if not has_gradient:
        messages.append(no_gradient_reason(names, status, residuals))
    elif approximate and implicit and list(approximate) != before.approximate:
        messages.append(f"Gauss-Newton (approximate) gradient from the design of {_named(approximate)}: "
                        "not a verified optimum")
    return StepOutcome(value, grads, TrainingState(guess, status, list(approximate)), attempts, messages)


def unverified_designs(names, statuses, residuals=None) -> dict[str, str]:
    """The designs that are not verified optima: {name: "(status, KKT residual r)"}.

    A design is a verified optimum when its solve ended converged and, on
    the implicit path (`residuals` given), its polished KKT residual is at
    most `kkt.KKT_TOLERANCE` (`ilqr.design`): only there is its gradient exact.
    """
    checked = residuals is not None
    residuals = [float(r) for r in residuals] if checked else [math.nan] * len(names)
    return {name: f"({status}" + (f", KKT residual {residual:.1e})" if checked else ")")
            for name, status, residual in zip(names, statuses, residuals)
            if status != "converged" or (checked and not residual <= KKT_TOLERANCE)}


def _named(designs: dict[str, str]) -> str:
    return ", ".join(f"{name} {why}" for name, why in designs.items())


def no_gradient_reason(names, statuses, residuals=None) -> str:
    """Why a training step has no gradient: the designs that are not verified optima, by name.

    When every design passed (`unverified_designs`), what is left is named.
    """
    checked = residuals is not None
    failed = unverified_designs(names, statuses, residuals)
    if failed:
        return (f"no gradient from the design of {_named(failed)}: not a verified optimum (a gradient "
                f"needs a converged solve and a KKT residual <= {KKT_TOLERANCE:g})")
    kkt = "a KKT LQR found a Q_uu that is not positive definite (not a strict local minimum), or "
    return (f"no gradient although every design converged: {kkt if checked else ''}a closed loop or its "
            "reverse pass is not finite")
