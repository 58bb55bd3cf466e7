"""Every script in examples/ runs at a tiny size and says what a user needs to see."""

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args: str, timeout: int = 300) -> str:
    done = subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_every_example_has_a_smoke_test():
    # tune_weights.py's is in test_tuning.py, where it reuses the tests' compiled objective.
    tested = {"solve_and_fly.py", "montecarlo_sweep.py", "tune_weights.py", "time_iteration.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested


@pytest.mark.slow
def test_solve_and_fly(tmp_path):
    out = run_example("solve_and_fly.py", "--duration", "2", "--ts", "0.05", "--out", str(tmp_path))
    assert out.startswith("converged:") and out.count("load ends") == 3
    assert (tmp_path / "states.png").stat().st_size > 0


@pytest.mark.slow
def test_montecarlo_sweep(tmp_path):
    out = run_example("montecarlo_sweep.py", "--masses", "300", "--runs", "2", "--duration", "1", "--ts",
                      "0.05", "--out", str(tmp_path))
    assert "| 300 |" in out and "on 2 devices" in out
    assert (tmp_path / "montecarlo.json").exists()


@pytest.mark.slow
def test_time_iteration():
    out = run_example("time_iteration.py", "--horizon", "20", "--repeats", "2")
    assert "one iteration =" in out and "rollouts" in out


@pytest.mark.slow
def test_the_readme_example_runs_as_written(capsys):
    import re

    readme = (EXAMPLES.parent / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", readme, re.S)[1]
    exec(compile(code, "README.md", "exec"), {})
    position = [float(v) for v in re.findall(r"-?\d+\.\d*(?:e-?\d+)?", capsys.readouterr().out)]
    assert len(position) == 2 and all(abs(v) < 100 for v in position)
