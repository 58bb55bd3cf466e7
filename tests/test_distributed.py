"""The cluster path run for real: a sweep as two `jax.distributed` processes on this machine.

Each process has one CPU device; the coordinator listens on a free local
port; the per-run metrics are gathered across the processes with CPU
collectives (gloo, jax 0.12.1's default `jax_cpu_collectives_implementation`).
Checked: the two-process sweep writes the same montecarlo.json (per-run
metrics, per-mass statistics, designs) as one process with two devices, only
process 0 writes files (an audit hook in process 1 records every file it
opens for writing), and after a process is killed mid-sweep a rerun of both
resumes from the chunk written before. The processes run `duhsls
montecarlo` with the cluster flags, as docs/montecarlo.md says.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

# The per-mass mode (4 masses, 540 kg infeasible, so the designs are gathered from process 0 too), 8 runs
# in two chunks of 4, 2 s at Ts = 0.05 s with Euler steps and the hover guess (cheaper to compile than RK4
# and the LQR guess): the command of
# docs/montecarlo.md, "Running on a cluster", at a small size. The redesign mode passes the same checks
# (SWEEP_MODE=redesign; about twice the compile time).
SWEEP = ["montecarlo", "--mode", os.environ.get("SWEEP_MODE", "per-mass"), "--masses", "200,210,220,540",
         "--runs-per-mass", "2", "--duration", "2", "--ts", "0.05", "--chunk-size", "4",
         "--integrator", "euler", "--design-init", "hover", "--tolerance", "1e-9",
         "--redesign-tolerance", "1e-9"]

# `duhsls` in a process that records the files it opens for writing under the output folder (an audit
# hook) and, with SWEEP_KILL_AT = k, kills itself (SIGKILL) as it starts chunk k.
SCRIPT = textwrap.dedent("""
    import json, os, signal, sys
    argv, record = json.loads(sys.argv[1]), sys.argv[2]
    out_dir = os.path.realpath(argv[argv.index("--out") + 1])
    written = []

    def audit(event, args):
        if event == "open" and isinstance(args[0], (str, os.PathLike)) and args[1] and \\
                any(c in str(args[1]) for c in "wax+"):
            if os.path.realpath(os.fspath(args[0])).startswith(out_dir):
                written.append(os.fspath(args[0]))
        elif event == "os.rename" and os.path.realpath(os.fspath(args[1])).startswith(out_dir):
            written.append(os.fspath(args[1]))

    sys.addaudithook(audit)
    kill_at = int(os.environ.get("SWEEP_KILL_AT", "-1"))
    if kill_at >= 0:
        from duhsls_jax.studies.montecarlo import run as sweep_run
        evaluate_chunk, calls = sweep_run.evaluate_chunk, []

        def killed_at(*args, **kwargs):
            if len(calls) == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            calls.append(1)
            return evaluate_chunk(*args, **kwargs)

        sweep_run.evaluate_chunk = killed_at
    from duhsls_jax.cli.main import main
    code = main(argv)
    with open(record, "w") as f:
        json.dump({"code": code, "written": written}, f)
    sys.exit(code)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _start(argv, record, cache, kill_at=-1):
    """`duhsls argv` in a process; its output goes to a file beside `record` (a pipe nobody reads would
    block it)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", DUHSLS_CACHE_DIR=str(cache), SWEEP_KILL_AT=str(kill_at),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    log = open(record.with_suffix(f".{time.monotonic_ns()}.log"), "w")  # noqa: SIM115 (closed in _finish)
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, json.dumps(argv), str(record)], cwd=ROOT, env=env,
                            stdout=log, stderr=subprocess.STDOUT)
    proc.log = log
    return proc


def _pair(out, records, cache, kill_at=-1):
    """The two processes of the job, one CPU device each, on a free local port."""
    port = _free_port()
    cluster = ["--devices", "1", "--out", str(out), "--coordinator", f"localhost:{port}",
               "--num-processes", "2"]
    return [_start(SWEEP + cluster + ["--process-id", str(i)], records / f"process{i}.json", cache,
                   kill_at=kill_at if i == 1 else -1)
            for i in (0, 1)]


def _output(proc) -> str:
    proc.log.close()
    return Path(proc.log.name).read_text()[-3000:]


def _finish(procs, timeout=240, kill=False):
    """The last lines of the outputs of `procs` once they end (killed at once with `kill`, else after
    `timeout` s)."""
    deadline = time.monotonic() + timeout
    for p in procs:
        if not kill:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        if p.poll() is None:
            p.kill()
        p.wait()
    return [_output(p) for p in procs]


def _strip(value):
    """A report without wall-clock seconds, the process count and provenance (they differ by construction)."""
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items()
                if not k.endswith("_s") and k not in ("processes", "provenance")}
    return value


def _chunk(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.slow
@pytest.mark.extended
def test_two_processes_write_what_one_process_writes_and_resume_after_a_kill(tmp_path):
    out, records, cache = tmp_path / "sweep", tmp_path / "records", tmp_path / "cache"
    records.mkdir()
    start = time.perf_counter()
    started = []
    try:
        # The one-process reference, with as many devices as the job (one device gives the same runs
        # to the last digit, not bit for bit: its vmapped batches have another size), beside the job.
        reference = _start(SWEEP + ["--devices", "2", "--out", str(tmp_path / "reference")],
                           records / "reference.json", cache)
        started.append(reference)
        # 1. Both processes start; process 1 is killed (SIGKILL) as it starts the second chunk. Process 0,
        # alone in that chunk's gather, is killed too, as a batch system ends a job that lost a task.
        first = _pair(out, records, cache, kill_at=1)
        started += first
        chunk0 = out / "chunks" / "chunk_0000.npz"
        first[1].wait(timeout=300)
        deadline = time.monotonic() + 60
        while not chunk0.exists() and time.monotonic() < deadline and first[0].poll() is None:
            time.sleep(0.2)
        time.sleep(1.0)
        logs = _finish(first, kill=True)
        print(f"phase 1: {time.perf_counter() - start:.1f} s")
        assert first[1].returncode == -signal.SIGKILL, logs[1]
        assert chunk0.exists(), logs[0]
        assert sorted(f.name for f in (out / "chunks").iterdir()) == ["chunk_0000.npz"]
        assert (out / "designs.npz").exists() and not (out / "montecarlo.json").exists()
        saved = chunk0.read_bytes()
        # 2. A rerun of both resumes: the designs and the first chunk come from the files.
        second = _pair(out, records, cache)
        started += second
        logs = _finish(second)
        print(f"phase 2: {time.perf_counter() - start:.1f} s")
        for p, log in zip(("process0", "process1"), logs):
            assert (records / f"{p}.json").exists(), log
        (log,) = _finish([reference])
        print(f"phase 3: {time.perf_counter() - start:.1f} s")
        assert (records / "reference.json").exists(), log
    finally:
        for p in started:
            if p.poll() is None:
                p.kill()
                p.wait()
    elapsed = time.perf_counter() - start

    zero, one, alone = (json.loads((records / f"{n}.json").read_text())
                        for n in ("process0", "process1", "reference"))
    assert zero["code"] == one["code"] == alone["code"] == 0
    report, single = (json.loads((folder / "montecarlo.json").read_text())
                      for folder in (out, tmp_path / "reference"))
    assert report["settings"]["processes"] == 2 and single["settings"]["processes"] == 1
    assert report["settings"]["devices"] == single["settings"]["devices"] == 2
    assert report["timing_s"]["design"] == 0.0  # the designs were loaded, not solved again
    assert chunk0.read_bytes() == saved  # the first chunk was kept, not recomputed
    # Only process 0 writes.
    assert one["written"] == [] and zero["written"]
    # The same sweep as one process: per-run metrics, per-mass statistics, designs.
    assert _strip(report) == _strip(single)
    for name in ("chunk_0000.npz", "chunk_0001.npz"):
        two, single = _chunk(out / "chunks" / name), _chunk(tmp_path / "reference" / "chunks" / name)
        assert two.keys() == single.keys()
        for key in two:
            np.testing.assert_array_equal(two[key], single[key], err_msg=f"{name}: {key}")
    designs, single = _chunk(out / "designs.npz"), _chunk(tmp_path / "reference" / "designs.npz")
    for key in designs:
        if key != "records":  # its solve_s differ
            np.testing.assert_array_equal(designs[key], single[key], err_msg=key)
    csv = (tmp_path / "reference" / "montecarlo_runs.csv").read_text()
    assert (out / "montecarlo_runs.csv").read_text() == csv
    assert report["masses"]["540"]["design_mass_kg"] == 220.0
    if report["settings"]["mode"] == "redesign":
        assert report["solves"]["not_solved"] == 2
    print(f"distributed sweep test: {elapsed:.1f} s")
