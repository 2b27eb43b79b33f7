"""aflc-gym warmup: what it compiles, and that a later process then loads it."""

import subprocess
import sys

import pytest

from aflc_gym import warmup
from aflc_gym.warmup import Job


def test_every_batch_size_shares_one_job_per_task_and_model():
    assert warmup.plan(["force", "stimulation"], [256, 1, 64], []) == [
        Job("force", 1, ""),
        Job("force", 64, ""),
        Job("stimulation", 1, ""),
        Job("stimulation", 64, ""),
    ]
    assert warmup.plan(["force"], [256], ["millard", "aflc2"]) == [
        Job("force", 256, "millard"),
        Job("force", 256, "aflc2"),
    ]


CHILD = """
import logging, gymnasium as gym, numpy as np, aflc_gym
logging.basicConfig(format="%(name)s: %(message)s")
env = gym.make("aflc_gym/ForceTracking-v0", backend="compile", model="millard")
env.reset(seed=0)
env.step(np.full(1, 0.4, np.float32))
"""


@pytest.mark.slow  # compiles a single env's step (or loads the one another test compiled)
def test_after_warmup_a_fresh_process_loads_the_step_without_compiling():
    from aflc_gym.cli import main

    assert main(["warmup", "--num-envs", "1", "--models", "millard"]) == 0
    child = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=600)
    assert child.returncode == 0, child.stderr
    assert "compiling" not in child.stderr, child.stderr
