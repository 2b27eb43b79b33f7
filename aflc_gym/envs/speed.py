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
"""
from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from .force_tracking import ForceTrackingEnv, ForceTrackingVectorEnv, StimulationTrackingVectorEnv, make_sb3_vec_env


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


if __name__ == "__main__":
    main()
