"""Throughput of the tracking environments: env-steps per second.

``aflc-gym env-speed`` times, in one run and with each task's default physics
sub-stepping: for ``ForceTracking-v0`` (10 muscle steps of 1 ms per 10 ms
control step) the single env from ``gymnasium.make`` (eager and compiled
physics), the native batched vector env (numpy and torch outputs, eager and
compiled physics), ``gymnasium.vector.SyncVectorEnv`` of the single env, and
the SB3 adapter; for ``StimulationTracking-v0`` (8 muscle steps of 2.5 ms,
with pulses, calcium per motor-unit bin and fatigue, per 20 ms control step)
the single env and the native vector env, eager and compiled. Compiled
physics pays its compilation in the first step, reported apart.

With ``--myosuite-python``, the same run times MyoSuite's
``myoElbowPose1D6MRandom-v0`` as a peer of the single env, in MyoSuite's own
virtual environment (its pins clash with this stack's):

    python3 -m venv .myosuite && .myosuite/bin/pip install myosuite==3.0.0
    aflc-gym env-speed --myosuite-python .myosuite/bin/python
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from .force_tracking import ForceTrackingEnv, ForceTrackingVectorEnv, StimulationTrackingVectorEnv, make_sb3_vec_env
from .task import TaskConfig


def _rate(make, n, steps, repeats, torch_actions=False):
    """(env-steps/s, seconds of the first step: compilation for compiled physics)."""
    env = make(n)
    env.reset(seed=0) if not hasattr(env, "step_async") else env.reset()
    shape = (n, env.action_space.shape[-1]) if hasattr(env, "num_envs") else env.action_space.shape
    action = torch.full(shape, 0.4) if torch_actions else np.full(shape, 0.4, np.float32)
    start = time.perf_counter()
    env.step(action)
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            env.step(action)
        times.append(time.perf_counter() - start)
    return n * steps / statistics.median(times), first


def main(argv=None):
    ap = argparse.ArgumentParser(prog="aflc-gym env-speed", description=__doc__,
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--sizes", nargs="+", type=int, default=[1, 64, 1024, 4096, 16384], help="numbers of environments")
    ap.add_argument("--steps", type=int, default=20, help="control steps per timing")
    ap.add_argument("--repeats", type=int, default=3, help="timings per configuration; the median is reported")
    ap.add_argument("--sync-max", type=int, default=64,
                    help="largest num_envs for SyncVectorEnv: it costs num_envs single-env steps per step")
    ap.add_argument("--myosuite-python", metavar="PYTHON",
                    help="interpreter of a virtual environment with MyoSuite, to time it as a peer (see above)")
    args = ap.parse_args(argv)

    variants = {
        "single env, gym.make": (lambda n: gym.make("aflc_gym/ForceTracking-v0"), False),
        "single env, gym.make, compiled physics": (lambda n: gym.make("aflc_gym/ForceTracking-v0", backend="compile"), False),
        "native vector env, numpy": (lambda n: ForceTrackingVectorEnv(n), False),
        "native vector env, torch": (lambda n: ForceTrackingVectorEnv(n, output="torch"), True),
        "native vector env, numpy, compiled physics": (lambda n: ForceTrackingVectorEnv(n, backend="compile"), False),
        "SyncVectorEnv of ForceTrackingEnv": (lambda n: gym.vector.SyncVectorEnv([ForceTrackingEnv] * n), False),
        "SB3 adapter (make_sb3_vec_env)": (lambda n: make_sb3_vec_env(n), False),
        "stimulation: single env, gym.make": (lambda n: gym.make("aflc_gym/StimulationTracking-v0"), False),
        "stimulation: single env, gym.make, compiled physics": (
            lambda n: gym.make("aflc_gym/StimulationTracking-v0", backend="compile"), False),
        "stimulation: native vector env, numpy": (lambda n: StimulationTrackingVectorEnv(n), False),
        "stimulation: native vector env, numpy, compiled physics": (
            lambda n: StimulationTrackingVectorEnv(n, backend="compile"), False),
    }
    rates, first = {}, {}
    jobs = [(name, n) for name in variants for n in args.sizes
            if not (name.startswith("Sync") and n > args.sync_max) and not ("single env" in name and n != 1)]
    for name, n in tqdm(jobs, desc="env speed", unit="config"):
        make, torch_actions = variants[name]
        rates[(name, n)], first[(name, n)] = _rate(make, n, args.steps, args.repeats, torch_actions)

    print(f"\nenv-steps per second (force: control step 10 ms, 10 physics steps each; stimulation: 20 ms, 8 physics "
          f"steps each), median of {args.repeats} x "
          f"{args.steps} steps (torch {torch.__version__}, {torch.get_num_threads()} threads)\n")
    print("| environment | " + " | ".join(f"num_envs={n}" for n in args.sizes) + " |")
    print("|---|" + "---|" * len(args.sizes))
    for name in variants:
        cells = [f"{rates[(name, n)]:.3g}" if (name, n) in rates else "not run" for n in args.sizes]
        print(f"| {name} | " + " | ".join(cells) + " |")
    compiled = [(key, sec) for key, sec in first.items() if "compiled" in key[0]]
    if compiled:
        print("\nfirst step of compiled physics (compilation, or loading it from torch's on-disk cache): "
              + ", ".join(f"{name} at num_envs={n}: {sec:.1f} s" for (name, n), sec in compiled))
    n = max(args.sizes)
    env = ForceTrackingVectorEnv(n)
    env.reset(seed=0)
    start = time.perf_counter()
    env.reset(seed=1)
    reset_s = time.perf_counter() - start
    print(f"\nA reset (new episodes) of all {n} native envs takes {reset_s * 1e3:.0f} ms; the rates above exclude it. "
          f"An episode is 200 steps, so it adds {100 * reset_s / (200 * n / rates[('native vector env, numpy', n)]):.1f} % "
          f"to eager stepping.")
    if ("single env, gym.make", 1) in rates:
        print(f"single env, gym.make: compiled physics {rates[('single env, gym.make, compiled physics', 1)] / rates[('single env, gym.make', 1)]:.0f}x eager")
    sync = max((v for (name, _), v in rates.items() if name.startswith("Sync")), default=None)
    for name in ("native vector env, numpy", "native vector env, numpy, compiled physics"):
        if sync is not None:
            print(f"{name} at num_envs={n}: {rates[(name, n)] / sync:.0f}x the best SyncVectorEnv rate ({sync:.3g} env-steps/s)")
    print(f"SyncVectorEnv beyond num_envs={args.sync_max} is not run: it steps one env at a time, so its rate is flat in num_envs.")
    if args.myosuite_python:
        _myosuite_peer(args, rates)


#: MyoSuite's peer of the single env: one joint, six muscles.
MYOSUITE_ENV = "myoElbowPose1D6MRandom-v0"


def _myosuite_peer(args, rates):
    """Time MyoSuite's env in its own interpreter, and print it beside ours."""
    run = subprocess.run([args.myosuite_python, str(Path(__file__).with_name("myosuite_rate.py")), MYOSUITE_ENV,
                          str(args.steps), str(args.repeats)], capture_output=True, text=True)
    if run.returncode != 0:
        raise SystemExit(f"the MyoSuite peer failed ({args.myosuite_python}):\n{run.stderr[-2000:]}")
    peer = json.loads(run.stdout.strip().splitlines()[-1])
    ours = TaskConfig()
    print(f"\nPeer, same run: MyoSuite {peer['myosuite']} `{peer['env_id']}` (MuJoCo {peer['mujoco']}), single env from "
          f"its gym.make: {peer['rate']:.3g} env-steps/s. Its step: {peer['muscles']} MuJoCo muscle actuators "
          f"(rigid tendons: force from length and velocity, no tendon compliance, no solve), rigid-body dynamics of "
          f"{peer['dofs']} joint, {peer['substeps']} sub-steps of {peer['timestep_s'] * 1e3:g} ms, float64, its "
          f"observation and reward in numpy. Ours: 1 muscle with an elastic, damped tendon (a Newton solve for the "
          f"fiber length every sub-step), no skeleton, {ours.substeps} sub-steps of {ours.physics_dt * 1e3:g} ms, float32, "
          f"observation and reward in torch.")
    for name in ("single env, gym.make", "single env, gym.make, compiled physics"):
        if (name, 1) in rates:
            print(f"{name}: {rates[(name, 1)] / peer['rate']:.2g}x MyoSuite's env-steps/s")


if __name__ == "__main__":
    main()
