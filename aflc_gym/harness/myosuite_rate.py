"""Env-steps per second of one MyoSuite env: the peer of ``aflc-gym env-speed``.

MyoSuite pins ``gymnasium<1.3`` (aflc-gym's stack has 1.4), so it lives in
its own virtual environment, and ``env-speed`` runs this file with that
environment's interpreter (``--myosuite-python``). It imports nothing of
aflc-gym: only MyoSuite, MuJoCo and numpy. It prints one JSON object.

Protocol, as ``env-speed``'s for the single env: ``reset(seed=0)``, one
step, then ``repeats`` timings of ``steps`` steps of a constant action (0.4
in every component), the median reported; then the same with actions drawn
uniformly in the action space anew every step (drawn before the timings,
the same in each). A reset, if an episode ends, is left out of the time.

    python myosuite_rate.py ENV_ID STEPS REPEATS
"""

import json
import statistics
import sys
import time

import mujoco
import myosuite
import numpy as np
from myosuite.utils import gym


def _rate(env, actions, repeats: int) -> float:
    """Env-steps per second over ``actions``: the median of ``repeats`` timings."""
    times = []
    for _ in range(repeats):
        elapsed = 0.0
        for action in actions:
            start = time.perf_counter()
            out = env.step(action)
            elapsed += time.perf_counter() - start
            if out[2] or out[3]:
                env.reset()
        times.append(elapsed)
    return len(actions) / statistics.median(times)


def main(env_id: str, steps: int, repeats: int) -> dict:
    env = gym.make(env_id)
    env.reset(seed=0)
    space = env.action_space
    constant = np.full((steps, *space.shape), 0.4, np.float32)
    random = np.random.default_rng(0).uniform(space.low, space.high, (steps, *space.shape)).astype(np.float32)
    env.step(constant[0])
    rate = _rate(env, constant, repeats)
    rate_random = _rate(env, random, repeats)
    u = env.unwrapped
    return {
        "env_id": env_id,
        "rate": rate,
        "rate_random": rate_random,
        "muscles": int(u.mj_model.nu),
        "substeps": int(u.frame_skip),
        "timestep_s": float(u.mj_model.opt.timestep),
        "dofs": int(u.mj_model.nv),
        "myosuite": myosuite.__version__,
        "mujoco": mujoco.__version__,
    }


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))))
