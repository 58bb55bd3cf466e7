"""Solve the paper's hover problem (Table 4 start, command (15, 5) m) and plot states and controls.

Run: python examples/solve_hover.py [--duration 20] [--out hover_example]
Settings the paper leaves open: Ts = 0.01 s, RK4, F = Q, u_ref = hover control.
"""

import argparse
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from duhsls_jax.control import ilqr  # noqa: E402
from duhsls_jax.studies import plotting, scenarios


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="horizon, s")
    parser.add_argument("--ts", type=float, default=0.01, help="sampling time, s")
    parser.add_argument("--out", default="hover_example")
    args = parser.parse_args()

    problem = scenarios.scenario_problem("hover", duration=args.duration, ts=args.ts)
    config = ilqr.ILQRConfig(ts=args.ts)
    solution = ilqr.solve(problem, ilqr.initial_guess(problem, "lqr", config), config)
    print(
        f"status {ilqr.status_name(solution.status)}, {int(solution.iterations)} iterations, "
        f"cost {float(solution.cost_history[0]):.6g} -> {float(solution.cost):.6g}"
    )

    times = args.ts * np.arange(problem.reference.shape[0])
    states = np.asarray(solution.states)
    out = Path(args.out)
    plotting.compare_states_figure(
        {"iLQR": (times, states)},
        ("x_s", "y_s", "theta1", "theta2", "eta1", "eta2"),
        out / "states.png",
        "iLQR hover solution",
        (times, np.asarray(problem.reference)),
    )
    plotting.controls_figure(
        {"iLQR": (times[:-1], np.asarray(solution.controls))}, out / "controls.png", "iLQR hover controls"
    )
    print(f"wrote {out}/states.png and {out}/controls.png")


if __name__ == "__main__":
    main()
