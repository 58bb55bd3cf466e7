"""The N = 5000 closed-loop gradient taken apart: three objectives, KKT against central differences.

Run: python -m benchmarks.bench_gradient_split [--groups Q,F] [--duration 50] [--ts 0.01] [--chunk 1024]

Objectives of one `ilqr.design` of the hover problem: a weighted sum of its
states and controls ("design"), a weighted sum of its gains ("gains"), and
the closed loop flown on a 330 kg plant (mean squared load position error,
"closed"). theta: the `--groups` among diag Q, diag F and m3, differentiated
in one reverse pass (`jax.jacrev`); the differences are of full re-solves
warm-started from the base design, steps `--steps` relative (default 1e-4),
each with the number of controls whose active set (at a limit or not) moved
between the two re-solves and the base. Prints one line per entry and step
(docs/tuning.md, "At the paper's scale").
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import duhsls_jax as dj  # noqa: E402
from duhsls_jax.control import ilqr  # noqa: E402
from duhsls_jax.control.ilqr.kkt import free_controls, optimal_costates  # noqa: E402
from duhsls_jax.model.discretisation import linearize  # noqa: E402
from duhsls_jax.model.geometry import POSITION  # noqa: E402
from duhsls_jax.model.simulation import simulate  # noqa: E402
from duhsls_jax.studies import scenarios  # noqa: E402

ENTRIES = (("F", 1), ("Q", 0), ("Q", 9), ("Q", 4), ("m3", 0))
NAMES = ("design", "gains", "closed")


def active_set_margins(problem, config, design):
    """How close the design is to a change of its active set: a text line.

    For the clamped controls, the multiplier of their limit (Q_u = R (u - u_ref) + B' lambda, relative to
    max |R (u - u_ref)| over the free ones): near zero, the limit is weakly active. For the free ones,
    the distance to the nearer limit relative to the limits' span.
    """
    A, B = linearize(config.step, design.states, design.controls, problem.params)
    costates = optimal_costates(config.step, problem, design.states, design.controls, A, B)
    free = np.asarray(free_controls(problem, design.controls))
    control_cost = np.asarray((design.controls - problem.control_ref) @ problem.weights.R)
    q_u = control_cost + np.asarray(jnp.einsum("kij,ki->kj", B, costates))
    scale = np.max(np.abs(np.where(free, control_cost, 0.0)))
    multiplier = np.abs(q_u[~free]) / scale
    low, high = np.asarray(problem.control_lower), np.asarray(problem.control_upper)
    u = np.asarray(design.controls)
    distance = (np.minimum(u - low, high - u) / (high - low))[free]
    order = np.argsort(multiplier)[:3]
    smallest = np.round(multiplier[order], 12).tolist()
    return (f"clamped: {int((~free).sum())}, smallest multipliers {smallest}; "
            f"free: smallest distance to a limit {np.sort(distance)[:3].tolist()}")


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_gradient_split", description=__doc__)
    parser.add_argument("--groups", default="Q,F", help="theta: Q, F and optionally m3 (default Q,F)")
    parser.add_argument("--duration", type=float, default=50.0)
    parser.add_argument("--ts", type=float, default=0.01)
    parser.add_argument("--chunk", type=int, default=ilqr.ILQRConfig.linearize_chunk,
                        help="ILQRConfig.linearize_chunk (steps per chunk of the KKT terms)")
    parser.add_argument("--steps", type=float, nargs="+", default=[1e-4],
                        help="relative steps of the central differences (a step-size study)")
    args = parser.parse_args(argv)
    problem = scenarios.scenario_problem("hover", duration=args.duration, ts=args.ts)
    config = ilqr.ILQRConfig(ts=args.ts, tolerance=1e-10, max_iterations=300, linearize_chunk=args.chunk)
    n = problem.control_ref.shape[0]
    rng = np.random.default_rng(0)
    weights = (jnp.asarray(rng.standard_normal((n + 1, 14))),
               jnp.asarray(rng.standard_normal((n, 4))) * jnp.asarray([[1e-3, 1e-3, 1.0, 1.0]]),
               jnp.asarray(rng.standard_normal((n, 4, 14))) * 1e-3)
    plant = problem.params.replace(m3=330.0)
    full = {"Q": jnp.diag(problem.weights.Q), "F": jnp.diag(problem.weights.F),
            "m3": jnp.asarray([problem.params.m3])}
    theta = {g: full[g] for g in args.groups.split(",")}

    def objectives(theta, initial):
        t = dict(full, **theta)
        p = problem._replace(weights=problem.weights._replace(Q=jnp.diag(t["Q"]), F=jnp.diag(t["F"])),
                             params=problem.params.replace(m3=t["m3"][0]))
        d = dj.design(p, config, initial=initial)
        run = simulate(ilqr.ilqr_policy(d), p.initial_state, plant, steps=n, dt=args.ts)
        error = run.states[:, POSITION] - p.reference[:, POSITION]
        return jnp.stack([jnp.sum(weights[0] * d.states) + jnp.sum(weights[1] * d.controls),
                          jnp.sum(weights[2] * d.gains), jnp.mean(jnp.sum(error**2, axis=1))]), d

    start = time.perf_counter()
    jacobian, design = jax.jit(jax.jacrev(objectives, has_aux=True))(theta, ilqr.initial_guess(problem, "lqr",
                                                                                                config))
    print(f"theta {args.groups}: compile and first call {time.perf_counter() - start:.1f} s, status "
          f"{ilqr.status_name(design.status)}, KKT residual {float(design.kkt_residual):.1e}, "
          f"{int(jnp.sum(~free_controls(problem, design.controls)))} controls at a limit", flush=True)
    forward = jax.jit(objectives)
    warm = ilqr.InitialGuess.from_solution(design)
    base_free = np.asarray(free_controls(problem, design.controls))
    print(active_set_margins(problem, config, design), flush=True)
    for group, i in ENTRIES:
        if group not in theta:
            continue
        kkt = np.asarray(jacobian[group][:, i])
        for relative in args.steps:
            h = relative * abs(float(full[group][i]))
            ends, moved = [], 0
            for s in (1.0, -1.0):
                value, d = forward(dict(theta, **{group: full[group].at[i].add(s * h)}), warm)
                ends.append(np.asarray(value))
                moved += int(np.sum(np.asarray(free_controls(problem, d.controls)) != base_free))
            fd = (ends[0] - ends[1]) / (2 * h)
            print(f"{group}[{i}] h {relative:.0e} (active set: {moved} changes) " + "  ".join(
                f"{name}: KKT {kkt[k]:.7e} FD {fd[k]:.7e} "
                f"rel {abs(kkt[k] - fd[k]) / max(abs(fd[k]), 1e-300):.1e}"
                for k, name in enumerate(NAMES)), flush=True)

if __name__ == "__main__":
    main()
