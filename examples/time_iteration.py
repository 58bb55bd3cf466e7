"""Time one iLQR iteration against a baseline measured in the same run: one closed-loop rollout.

Run: python examples/time_iteration.py [--horizon 5000] [--repeats 9] [--dtype float64]
An iteration linearises the model along the trajectory, runs the Riccati
recursion and rolls the new law out (one or more rollouts), so "iteration /
rollout" says how much more than a plain simulation of the same horizon it
costs; the ratio travels between machines where absolute times do not.
Compile time is reported apart. `python -m benchmarks` does this at scale.
"""

import argparse
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from duhsls_jax import ilqr, scenarios  # noqa: E402


def _timed(compiled, args, repeats):
    jax.block_until_ready(compiled(*args))  # warm-up
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=5000, help="steps N of Ts = 0.01 s")
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    args = parser.parse_args(argv)

    ts = 0.01
    problem = scenarios.scenario_problem("hover", duration=args.horizon * ts, ts=ts,
                                         dtype=jnp.dtype(args.dtype))
    config = ilqr.ILQRConfig(ts=ts)
    loop = ilqr.initial_loop(problem, ilqr.initial_guess(problem, "lqr", config), config)

    def iteration(loop):
        return ilqr.iteration(config, problem, loop).cost

    def rollout(loop):
        states, controls = ilqr.feedback_rollout(config.step, problem, loop.states, loop.controls, loop.gains,
                                                 loop.feedforward, jnp.ones((), loop.states.dtype),
                                                 problem.control_lower, problem.control_upper)
        return ilqr.trajectory_cost(problem, states, controls)

    figures = {}
    for name, fn in (("iteration", iteration), ("rollout", rollout)):
        start = time.perf_counter()
        compiled = jax.jit(fn).lower(loop).compile()
        figures[name] = (time.perf_counter() - start, _timed(compiled, (loop,), args.repeats))
    for name, (compile_s, run_s) in figures.items():
        print(f"{name:9s} N = {args.horizon} {args.dtype}: {1e3 * run_s:8.2f} ms (median of {args.repeats}), "
              f"compile {compile_s:.2f} s")
    print(f"one iteration = {figures['iteration'][1] / figures['rollout'][1]:.1f} rollouts "
          f"on {jax.devices()[0].device_kind}")


if __name__ == "__main__":
    main()
