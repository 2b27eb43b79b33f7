"""Wall time of 4 short training trials run one after another, against the
same 4 as a Ray Tune sweep on this machine's CPUs, in one run.

    python agents/sweep_speed.py             # 4 PPO trials of 2048 steps each
    python agents/sweep_speed.py --steps 8192 --cpus 2

Both sides run ``train.main`` with the same flags and one torch thread per
trial; the sequential side runs them in this process, the sweep side through
``agents/sweep.py`` (Ray start-up, workers importing torch and SB3, and
Tune's bookkeeping included). Prints both times and their ratio.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

import sweep
import train


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2048, help="environment steps per trial")
    ap.add_argument("--cpus", type=int, default=2, help="CPUs Ray may use (one trial each)")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.cpus < 1:
        ap.error("--steps and --cpus must be positive")
    import ray  # noqa: PLC0415 - optional extra

    flags = {
        "total_timesteps": args.steps,
        "num_envs": 4,
        "n_steps": 16,
        "batch_size": 32,
        "n_epochs": 1,
        "physics_backend": "eager",
        "checkpoint_every": args.steps,
    }
    seeds = [0, 1, 2, 3]
    with tempfile.TemporaryDirectory() as tmp:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        start = time.perf_counter()
        for seed in seeds:
            train.main(sweep._argv({**flags, "seed": seed, "out": f"{tmp}/sequential/{seed}"}))
        sequential = time.perf_counter() - start
        torch.set_num_threads(threads)

        start = time.perf_counter()
        ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
        try:
            sweep.main(
                [
                    "--out",
                    f"{tmp}/sweep",
                    "--seeds",
                    *map(str, seeds),
                    "--train",
                    *(f"{k}={v}" for k, v in flags.items()),
                ]
            )
        finally:
            ray.shutdown()
        swept = time.perf_counter() - start
    print(
        f"\n4 PPO trials of {args.steps} steps (4 envs, one torch thread each), torch {torch.__version__}, ray {ray.__version__}:"
    )
    print(f"sequential, in one process: {sequential:.1f} s")
    print(f"Ray Tune sweep on {args.cpus} CPUs (Ray start-up included): {swept:.1f} s")
    print(f"speed-up: {sequential / swept:.2f}x")


if __name__ == "__main__":
    main()
