"""diffilqrax, a peer JAX iLQR, on our problems, in a process of its own.

diffilqrax 1.0 (`pip install -e ".[peers]"`) switches JAX to float64 for the
whole process when it is imported (`jax.config.update("jax_enable_x64",
True)` in `diffilqrax.ilqr`), so it never runs in the process that times our
solver: `PeerProcess` starts this module as a subprocess (`--serve`) and
talks to it in JSON lines, so the two solvers can be timed in alternation
from one parent (`benchmarks/bench_peers.py`). Run alone it solves one
problem and prints one JSON object:

    python -m benchmarks.baselines.diffilqrax_peer --scenario hover --horizon 1000 --repeats 3

What diffilqrax gets is ours: `System(cost, costf, dynamics, dims)` with
`dynamics(t, x, u, theta) = ILQRConfig(ts).step(x, u, t * Ts, params)` (our
RK4 step of our closed-form vector field, the function our solver calls),
the cost of `ilqr.trajectory_cost` written as its running and final cost
(1/2 (x - r_k)' Q (x - r_k) + 1/2 (u - u_ref_k)' R (u - u_ref_k), 1/2 (x_N -
r_N)' F (x_N - r_N)), the problem's initial state and the controls of our
LQR guess (`--controls`, an .npy the parent writes; computed here when not
given). diffilqrax replays those controls open loop (`ilqr_simulate`); our
solver flies the guess's closed loop, which on this unstable plant is not
the same trajectory beyond a few seconds (the replay amplifies round-off):
each side reports the initial cost it saw. Its Jacobians are its own
(`jax.jacrev` of our step), and it has no control limits, so the problems
here have none (`unconstrained_problem`: bounds of -inf and +inf; with the
paper's bounds our rollouts would clip the controls whatever
`ILQRConfig.enforce_limits` says).

Its stationarity measure, `stationarity` below (max |hu| of its
unregularised backward pass and max |dL/dU| of its KKT residual, what its
`kkt_tol` test reads), is applied to our iterates too, so "iterations to the
same stationarity" is one function of both trajectories.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import importlib.util
import io
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
TS = 0.01  # s
MAX_ITER = 200  # diffilqrax's iteration cap here (its default is 100; its kkt_tol 1e-10 is not met)
GRADIENT_STEPS = (1e-3, 1e-4)  # central finite-difference steps, relative to each direction
_MARK = "@@peer "  # reply lines start with it; anything else on the pipe is ignored


def available() -> bool:
    """Whether diffilqrax is installed (found without importing it: importing it enables x64)."""
    return importlib.util.find_spec("diffilqrax") is not None


def version() -> str | None:
    try:
        return importlib.metadata.version("diffilqrax")
    except importlib.metadata.PackageNotFoundError:
        return None


# -- shared by both processes (no diffilqrax here) -----------------------------------------------


def unconstrained_problem(scenario: str, n: int, ts: float = TS):
    """Our scenario problem over n steps, float64, with no control limits (bounds -inf, +inf)."""
    import jax.numpy as jnp

    from duhsls_jax import scenarios

    problem = scenarios.scenario_problem(scenario, duration=n * ts, ts=ts, dtype=jnp.float64)
    inf = jnp.full(problem.control_lower.shape, jnp.inf, jnp.float64)
    return problem._replace(control_lower=-inf, control_upper=inf)


def lqr_guess_controls(problem, ts: float = TS) -> np.ndarray:
    """The controls of our LQR guess (what both solvers start from)."""
    from duhsls_jax import ilqr

    config = ilqr.ILQRConfig(ts=ts, enforce_limits=False)
    return np.asarray(ilqr.initial_guess(problem, "lqr", config).controls)


def tracking_objective(problem, states):
    """L = Ts sum_k |x_k - r_k|^2 of an optimal trajectory: what the gradients differentiate."""
    import jax.numpy as jnp

    return problem.ts * jnp.sum((states - problem.reference) ** 2)


class Theta(NamedTuple):
    """What the gradients are taken with respect to: the weights' diagonals and the initial state."""

    q: Any  # (14,) diag Q
    r: Any  # (4,) diag R
    f: Any  # (14,) diag F
    x0: Any  # (14,)


def theta_of(problem) -> Theta:
    import jax.numpy as jnp

    Q, R, F = problem.weights
    return Theta(jnp.diag(Q), jnp.diag(R), jnp.diag(F), problem.initial_state)


def with_theta(problem, theta: Theta):
    """The problem with diagonal weights diag(theta.q), ... and initial state theta.x0."""
    import jax.numpy as jnp

    from duhsls_jax import CostWeights

    weights = CostWeights(jnp.diag(theta.q), jnp.diag(theta.r), jnp.diag(theta.f))
    return problem._replace(weights=weights, initial_state=theta.x0)


def gradient_directions(problem, seed: int = 0) -> dict[str, Theta]:
    """Seeded directions in Theta: each weight diagonal scaled by random signs (a relative change of
    every entry), and the initial state moved 1 m in each position and 1 deg in each angle (random signs).
    """
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    base = theta_of(problem)
    zero = Theta(*(jnp.zeros_like(v) for v in base))

    def signs(k):
        return jnp.asarray(rng.choice([-1.0, 1.0], k))

    x0 = np.r_[np.ones(2), np.full(5, np.pi / 180), np.zeros(7)] * rng.choice([-1.0, 1.0], 14)
    return {
        "Q": zero._replace(q=base.q * signs(14)),
        "R": zero._replace(r=base.r * signs(4)),
        "F": zero._replace(f=base.f * signs(14)),
        "x0": zero._replace(x0=jnp.asarray(x0)),
    }


def directional(gradient: Theta, direction: Theta) -> float:
    return float(sum(np.vdot(np.asarray(g), np.asarray(d)) for g, d in zip(gradient, direction)))


def shifted(theta: Theta, direction: Theta, h: float) -> Theta:
    return Theta(*(t + h * d for t, d in zip(theta, direction)))


def _summary(samples: list[float]) -> dict[str, Any]:
    return {"median_s": statistics.median(samples), "min_s": min(samples), "max_s": max(samples),
            "repeats": len(samples)}


# -- the peer itself (this process imports diffilqrax) ------------------------------------------


class _Weights(NamedTuple):
    """diffilqrax's theta: our weights (full matrices)."""

    Q: Any
    R: Any
    F: Any


_VERBOSE = re.compile(r"it=(\d+) J=(\S+) max\|dLdU\|=(\S+) max\|hu\|=(\S+) mu=(\S+) accepted=(\S+)")


class _Solver:
    """diffilqrax's `ilqr_solver` on one of our problems, its programs compiled once."""

    def __init__(self, scenario: str, n: int, controls: np.ndarray, max_iter: int, ts: float = TS):
        import jax
        import jax.numpy as jnp
        from diffilqrax.ilqr import ilqr_solver
        from diffilqrax.typs import ModelDims, System, iLQRParams

        from duhsls_jax import ilqr

        self.problem = problem = unconstrained_problem(scenario, n, ts)
        step = ilqr.ILQRConfig(ts=ts, enforce_limits=False).step
        reference, control_ref, params = problem.reference, problem.control_ref, problem.params

        def dynamics(t, x, u, theta):
            return step(x, u, t * step.dt, params)

        def cost(t, x, u, theta):
            dx, du = x - reference[t], u - control_ref[t]
            return 0.5 * dx @ theta.Q @ dx + 0.5 * du @ theta.R @ du

        def costf(x, theta):
            dx = x - reference[-1]
            return 0.5 * dx @ theta.F @ dx

        self.model = System(cost, costf, dynamics, ModelDims(n=14, m=4, horizon=n, dt=step.dt))
        self.iLQRParams = iLQRParams
        self.max_iter = max_iter
        self.controls = jnp.asarray(controls, jnp.float64)
        self.theta = _Weights(*problem.weights)
        self.x0 = problem.initial_state
        self.programs: dict[str, Any] = {}
        self.compile_s: dict[str, float] = {}

        def solver(cap, verbose=False):
            def run(x0, theta, controls):
                return ilqr_solver(self.model, iLQRParams(x0, theta), controls, max_iter=cap,
                                   verbose=verbose, return_info=True)
            return run

        # max_iter=0 does not trace (it indexes an empty cost history): one iteration is timed as
        # max_iter=2 minus max_iter=1, its second iteration.
        self._builders = {"solve": solver(max_iter), "iteration1": solver(1), "iteration2": solver(2),
                          "verbose": solver(max_iter, verbose=True)}
        self.jax = jax

    def compile(self, name: str) -> float:
        if name not in self.programs:
            start = time.perf_counter()
            self.programs[name] = self.jax.jit(self._builders[name]).lower(
                self.x0, self.theta, self.controls).compile()
            self.compile_s[name] = time.perf_counter() - start
        return self.compile_s[name]

    def call(self, name: str):
        return self.jax.block_until_ready(self.programs[name](self.x0, self.theta, self.controls))

    def time(self, name: str, repeats: int) -> list[float]:
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            self.call(name)
            samples.append(time.perf_counter() - start)
        return samples

    def result(self, name: str = "solve") -> dict[str, Any]:
        """Run `name` once: its solution (kept as `self.solution`) and figures."""
        (states, controls, _), cost, history, converged, iterations = self.call(name)
        self.solution = (np.asarray(states), np.asarray(controls))
        from duhsls_jax import ilqr

        return {"cost": float(cost), "initial_cost": float(history[0]), "iterations": int(iterations),
                "converged_kkt_tol_1e-10": bool(converged), "max_iter": self.max_iter,
                "cost_history": [float(c) for c in np.asarray(history)],
                "our_trajectory_cost_of_its_solution": float(ilqr.trajectory_cost(self.problem, states,
                                                                                  controls))}

    def history(self) -> dict[str, Any]:
        """The verbose solve: J, max |dL/dU|, max |hu| and mu of every iteration (its own print)."""
        self.compile("verbose")
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            self.call("verbose")
        rows = [m.groups() for m in _VERBOSE.finditer(out.getvalue())]
        return {
            # Row i: hu and dL/dU at the iterate before iteration i + 1, J after it.
            "cost_after": [float(r[1]) for r in rows],
            "dLdU_max_before": [float(r[2]) for r in rows],
            "hu_max_before": [float(r[3]) for r in rows],
            "mu": [float(r[4]) for r in rows],
            "accepted": [r[5] == "True" for r in rows],
            "compile_s": self.compile_s["verbose"],
        }

    def stationarity(self, states, controls) -> dict[str, float]:
        """diffilqrax's convergence measures at one trajectory (its `ilqr_solver.stationarity`)."""
        import jax
        import jax.numpy as jnp
        from diffilqrax import lqr
        from diffilqrax.ilqr import approx_lqr, kkt_input_residual

        if not hasattr(self, "_stationarity"):
            def measure(states, controls, theta):
                params = self.iLQRParams(states[0], theta)
                lin = approx_lqr(self.model, states, controls, params)
                dJ, _, _, hu_max = lqr.regularised_backward_pass(lin, 0.0, return_grad=True)
                return hu_max, jnp.max(jnp.abs(kkt_input_residual(lin))), -(dJ.V + dJ.v)

            self._stationarity = jax.jit(measure)
        hu, dl, predicted = self._stationarity(jnp.asarray(states), jnp.asarray(controls), self.theta)
        return {"hu_max": float(hu), "dLdU_max": float(dl), "predicted_decrease": float(predicted)}

    def gradients(self, steps, seed: int = 0) -> dict[str, Any]:
        """dL/dtheta by `diff_ilqr.dilqr` (exact and Gauss-Newton Hessians) against central differences
        of L(ilqr_solver(theta)), along `gradient_directions`: the differences once from the initial
        controls, once from the nominal optimum's controls (the minimum the gradient is taken at; the
        gradient starts there too)."""
        import jax
        import jax.numpy as jnp
        from diffilqrax.diff_ilqr import dilqr
        from diffilqrax.ilqr import ilqr_solver

        problem = self.problem

        def parts(theta: Theta):
            weights = _Weights(jnp.diag(theta.q), jnp.diag(theta.r), jnp.diag(theta.f))
            return self.iLQRParams(theta.x0, weights)

        def solved(theta, controls):
            (states, optimal, _), _, _, converged, iterations = ilqr_solver(
                self.model, parts(theta), controls, max_iter=self.max_iter, return_info=True)
            return tracking_objective(problem, states), converged, iterations, optimal

        def differentiated(theta, controls, exact):
            tau = dilqr(self.model, parts(theta), controls, exact_hessian=exact, max_iter=self.max_iter)
            return tracking_objective(problem, tau[:, :14])

        theta = theta_of(problem)
        directions = gradient_directions(problem, seed)
        record: dict[str, Any] = {"steps": list(steps)}
        start = time.perf_counter()
        forward = jax.jit(solved).lower(theta, self.controls).compile()
        record["forward_compile_s"] = time.perf_counter() - start
        value, converged, iterations, warm = forward(theta, self.controls)
        record.update({"value": float(value), "converged_kkt_tol_1e-10": bool(converged),
                       "iterations": int(iterations)})
        again = forward(theta, warm)
        record["warm_restart"] = {"value": float(again[0]), "converged_kkt_tol_1e-10": bool(again[1]),
                                  "iterations": int(again[2])}

        def central(d, h, controls):
            up, down = forward(shifted(theta, d, h), controls)[0], forward(shifted(theta, d, -h), controls)[0]
            return (float(up) - float(down)) / (2 * h)

        for label, controls, hs in (("finite_differences", warm, steps),
                                    ("finite_differences_from_lqr_guess", self.controls, steps[-1:])):
            record[label] = {name: {str(h): central(d, h, controls) for h in hs}
                             for name, d in directions.items()}
        for exact in (True, False):
            key = "exact_hessian" if exact else "gauss_newton_hessian"
            start = time.perf_counter()
            grad = jax.grad(lambda t, c, e=exact: differentiated(t, c, e))
            grad = jax.jit(grad).lower(theta, warm).compile()
            compile_s = time.perf_counter() - start
            start = time.perf_counter()
            g = jax.block_until_ready(grad(theta, warm))
            run_s = time.perf_counter() - start
            finite = bool(all(np.all(np.isfinite(np.asarray(v))) for v in g))
            record[key] = {"compile_s": compile_s, "run_s": run_s, "all_finite": finite,
                           "directional": {name: directional(g, d) for name, d in directions.items()}}
        return record


class _Server:
    """The `--serve` loop: one JSON request a line on stdin, one reply a line on the original stdout."""

    def __init__(self, reply_stream):
        self.reply_stream = reply_stream
        self.solvers: dict[str, _Solver] = {}

    def reply(self, payload: dict) -> None:
        self.reply_stream.write(_MARK + json.dumps(payload) + "\n")
        self.reply_stream.flush()

    def handle(self, request: dict) -> dict:
        op = request["op"]
        if op == "hello":
            import jax

            return {"diffilqrax_version": version(), "jax_version": jax.__version__,
                    "x64_enabled": bool(jax.config.jax_enable_x64), "pid": os.getpid()}
        if op == "prepare":
            controls = np.load(request["controls"])
            solver = _Solver(request["scenario"], int(request["horizon"]), controls,
                             int(request.get("max_iter", MAX_ITER)), float(request.get("ts", TS)))
            self.solvers[request["key"]] = solver
            compile_s = {name: solver.compile(name) for name in request.get("programs", ["solve"])}
            return {"compile_s": compile_s, **(solver.result("solve") if "solve" in compile_s else {})}
        solver = self.solvers[request["key"]]
        if op == "time":
            return {"samples_s": solver.time(request["program"], int(request["repeats"]))}
        if op == "history":
            return solver.history()
        if op == "stationarity":
            data = np.load(request["path"])
            rows = [solver.stationarity(x, u) for x, u in zip(data["states"], data["controls"])]
            return {key: [r[key] for r in rows] for key in rows[0]} if rows else {}
        if op == "own_stationarity":
            return solver.stationarity(*solver.solution)
        if op == "save_solution":
            np.savez(request["path"], states=solver.solution[0], controls=solver.solution[1])
            return {"path": request["path"]}
        if op == "gradients":
            return solver.gradients(request.get("steps", GRADIENT_STEPS), int(request.get("seed", 0)))
        raise ValueError(f"unknown op {op!r}")

    def serve(self, requests) -> None:
        for line in requests:
            if not line.strip():
                continue
            request = json.loads(line)
            if request.get("op") == "quit":
                self.reply({"bye": True})
                return
            try:
                self.reply(self.handle(request))
            except Exception as error:  # noqa: BLE001 - reported to the parent, which decides
                self.reply({"error": f"{type(error).__name__}: {error}"})


def _start_peer_process():
    """Before anything else of JAX: float64, as diffilqrax sets it anyway (explicit here)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import diffilqrax  # noqa: F401  (sets x64 itself)


# -- the parent's side ---------------------------------------------------------------------------


class PeerError(RuntimeError):
    """The peer process answered with an error or died."""


class PeerProcess:
    """diffilqrax in a subprocess (`--serve`), driven by JSON requests; use as a context manager."""

    def __init__(self, log_path: Path | None = None):
        self.log_path = log_path or Path(tempfile.mkstemp(prefix="diffilqrax_peer_", suffix=".log")[1])
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.baselines.diffilqrax_peer", "--serve"], cwd=ROOT,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True, bufsize=1)
        self.info = self.call("hello")

    def call(self, op: str, **request) -> dict:
        try:
            self.proc.stdin.write(json.dumps({"op": op, **request}) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError as error:
            raise PeerError(f"diffilqrax peer is gone: {self._tail()}") from error
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise PeerError(f"diffilqrax peer died during {op!r}: {self._tail()}")
            if line.startswith(_MARK):
                reply = json.loads(line[len(_MARK):])
                if "error" in reply:
                    raise PeerError(f"{op}: {reply['error']}")
                return reply

    def _tail(self) -> str:
        self._log.flush()
        return Path(self.log_path).read_text()[-3000:]

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.call("quit")
            except PeerError:
                pass
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.baselines.diffilqrax_peer",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--serve", action="store_true", help="JSON requests on stdin (for PeerProcess)")
    parser.add_argument("--scenario", default="hover")
    parser.add_argument("--horizon", type=int, default=1000)
    parser.add_argument("--controls", type=Path, help=".npy (N, 4) initial controls (default: our LQR guess)")
    parser.add_argument("--max-iter", type=int, default=MAX_ITER)
    parser.add_argument("--repeats", type=int, default=3, help="timed solves after the first")
    args = parser.parse_args(argv)
    _start_peer_process()
    if args.serve:
        # Replies go to the original stdout; anything else printed (C or Python) to stderr.
        reply_stream = os.fdopen(os.dup(1), "w")
        os.dup2(2, 1)
        sys.stdout = sys.stderr
        _Server(reply_stream).serve(sys.stdin)
        return {}
    controls = args.controls
    with tempfile.TemporaryDirectory() as tmp:
        if controls is None:
            controls = Path(tmp) / "controls.npy"
            np.save(controls, lqr_guess_controls(unconstrained_problem(args.scenario, args.horizon)))
        solver = _Solver(args.scenario, args.horizon, np.load(controls), args.max_iter)
        compile_s = solver.compile("solve")
        record = {"solver": "diffilqrax", "diffilqrax_version": version(), "scenario": args.scenario,
                  "horizon": args.horizon, "dtype": "float64", "compile_s": compile_s, **solver.result()}
        record["solve"] = _summary(solver.time("solve", args.repeats))
    print(json.dumps(record))
    return record


if __name__ == "__main__":
    main()
