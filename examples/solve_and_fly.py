"""Solve the paper's hover problem by iLQR, check its status, and fly the online law on other plants.

Run: python examples/solve_and_fly.py [--duration 20] [--ts 0.01] [--out hover_example]
Settings the paper leaves open: Ts = 0.01 s, RK4, F = Q, u_ref = hover control.
"""

import argparse
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # the library never changes this itself

import numpy as np  # noqa: E402

import duhsls_jax as dj  # noqa: E402
from duhsls_jax import ilqr, scenarios  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="horizon, s")
    parser.add_argument("--ts", type=float, default=0.01, help="sampling time, s")
    parser.add_argument("--out", default=None, help="folder for states.png and controls.png (none: no plots)")
    args = parser.parse_args(argv)

    # Table 4 start, load commanded to (15, 5) m, the 300 kg design model.
    problem = scenarios.scenario_problem("hover", duration=args.duration, ts=args.ts)
    config = ilqr.ILQRConfig(ts=args.ts)
    solution = ilqr.solve(problem, ilqr.initial_guess(problem, "lqr", config), config)
    status = solution.solver_status
    print(f"{status.label}: {int(solution.iterations)} iterations, "
          f"J {float(solution.cost_history[0]):.6g} -> {float(solution.cost):.6g}")
    if status != ilqr.SolverStatus.CONVERGED:
        raise SystemExit(status.message)

    # The online law u = u_opt + K (x - x_opt) on plants the design did not know.
    steps = problem.control_ref.shape[0]
    command = np.asarray(problem.reference[-1, :2])
    for payload, wind in ((300.0, None), (380.0, None), (300.0, dj.constant_wind(5.0))):
        run = dj.simulate(ilqr.ilqr_policy(solution), problem.initial_state, dj.Params(m3=payload),
                          steps=steps, dt=args.ts, wind=wind)
        error = float(np.hypot(*(np.asarray(run.states[-1, :2]) - command)))
        weather = "5 m/s wind" if wind else "no wind"
        print(f"plant {payload:g} kg, {weather}: load ends {error:.3f} m from the command")

    if args.out:
        from duhsls_jax.studies import plotting

        times = args.ts * np.arange(problem.reference.shape[0])
        out = Path(args.out)
        plotting.compare_states_figure({"iLQR": (times, np.asarray(solution.states))},
                                       ("x_s", "y_s", "theta1", "theta2", "eta1", "eta2"), out / "states.png",
                                       "iLQR hover solution", (times, np.asarray(problem.reference)))
        plotting.controls_figure({"iLQR": (times[:-1], np.asarray(solution.controls))}, out / "controls.png",
                                 "iLQR hover controls")
        print(f"wrote {out}/states.png and {out}/controls.png")


if __name__ == "__main__":
    main()
