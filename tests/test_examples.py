"""Every script in examples/ runs and prints what its docstring promises."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(name, *args):
    out = subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_core_example():
    out = run("core.py")
    assert "d mean force / d gamma" in out and "nan" not in out


def test_custom_plant_example():
    rmse = [float(x) for x in re.findall(r"RMSE ([0-9.]+) %", run("custom_plant.py"))]
    assert len(rmse) == 2 and all(r < 10 for r in rmse)


def test_fit_example_recovers_the_synthetic_truth():
    m = re.search(r"fitted gamma ([0-9.]+) .*activations ([0-9.]+), ([0-9.]+)", run("fit_gamma.py"))
    gamma, a1, a2 = map(float, m.groups())
    assert (
        gamma == pytest.approx(0.3, abs=0.02)
        and a1 == pytest.approx(0.2, abs=0.01)
        and a2 == pytest.approx(0.6, abs=0.01)
    )


@pytest.mark.slow  # trains
def test_training_example_runs():
    assert "before" in run("train_batched.py", "2048")
