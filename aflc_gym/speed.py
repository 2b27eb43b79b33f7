"""Speed of the batched core against batch size, backend and OpenSim 4.6.

``aflc-gym speed`` prints muscle-steps per second (median of repeats) for each
model, batch size, dtype float32, device and backend, then the same trial
through OpenSim's Millard2012EquilibriumMuscle, all in one run.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from tqdm import tqdm

from . import oracle
from .models import MODELS
from .params import MuscleParams
from .simulation import simulate
from .trials import random_trial

DT = 1e-3


def _trial(steps: int, seed: int = 0):
    reference = MuscleParams.cat_soleus().reference_mt_length()
    return random_trial(np.random.default_rng(seed), steps, DT, reference, 0.004)


def _time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def core_speed(models, sizes, steps, repeats, backends, devices, dtype=torch.float32):
    """Rows of (model, device, backend, N, muscle-steps/s, seconds per call)."""
    lmt, act = _trial(steps)
    rows = []
    configs = [(m, d, b, n) for d in devices for b in backends for m in models for n in sizes]
    for model, device, backend, n in tqdm(configs, desc="core speed", unit="config"):
        L = torch.tensor(lmt, dtype=dtype, device=device)[:, None].expand(steps, n).contiguous()
        A = torch.tensor(act, dtype=dtype, device=device)[:, None].expand(steps, n).contiguous()
        with torch.no_grad():
            run = lambda: simulate(model, L, A, dt=DT, backend=backend)  # noqa: E731
            run()  # warm-up: tables, and compilation for "compile"
            sec = _time(run, repeats)
        rows.append((model, device, backend, n, n * steps / sec, sec))
    return rows


def table_build_seconds() -> float:
    """Seconds to build one model's four curve tables from scratch: what the
    first ``simulate()`` of a process pays once."""
    p = MODELS["millard"].curves_in_use(MuscleParams.cat_soleus())
    start = time.perf_counter()
    for curve in (p.active_force_length, p.force_velocity, p.passive_force_length, p.tendon_force_length):
        curve._build_table()
    return time.perf_counter() - start


def opensim_speed(steps: int):
    """OpenSim's damped Millard muscle on the same trial: wall time at accuracy
    1e-7, and the RMS force deviation (N) of that run and of ours from an
    OpenSim run at 1e-9."""
    from .oracle import opensim_trial

    lmt, act = _trial(steps)
    p = MuscleParams.cat_soleus()
    ref = opensim_trial("millard", lmt, act, dt=DT, params=p, accuracy=1e-9)
    runs = [opensim_trial("millard", lmt, act, dt=DT, params=p, accuracy=1e-7) for _ in range(3)]
    ours = simulate("millard", lmt, act, dt=DT, params=p).force.numpy()
    rms = lambda f: float(np.sqrt(np.mean((f - ref["force"]) ** 2)))  # noqa: E731
    return statistics.median(r["seconds"] for r in runs), rms(runs[0]["force"]), rms(ours)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="aflc-gym speed", description=__doc__,
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS), help="models to time")
    ap.add_argument("--sizes", nargs="+", type=int, default=[1, 64, 4096, 65536], help="batch sizes N (muscles per call)")
    ap.add_argument("--steps", type=int, default=500, help="time steps per call (dt = 1 ms)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per configuration; the median is reported")
    ap.add_argument("--backends", nargs="+", default=["eager", "compile"], choices=["eager", "compile"],
                    help="step backends (compile: torch.compile, compiles on first use)")
    ap.add_argument("--no-opensim", action="store_true", help="skip the OpenSim comparison")
    args = ap.parse_args(argv)
    if min(args.sizes) < 1 or args.steps < 1 or args.repeats < 1:
        ap.error("--sizes, --steps and --repeats must be positive")
    if not args.no_opensim and not oracle.available():
        print(f"{oracle.MISSING}\nSkipping the OpenSim comparison (as with --no-opensim).")
        args.no_opensim = True

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    build = statistics.median(table_build_seconds() for _ in range(args.repeats))
    rows = core_speed(args.models, args.sizes, args.steps, args.repeats, args.backends, devices)

    print(f"\nmuscle-steps per second, float32, dt = 1 ms, {args.steps} steps per call, median of {args.repeats} "
          f"(torch {torch.__version__}, {torch.get_num_threads()} threads)\n")
    header = "| model | device | backend | " + " | ".join(f"N={n}" for n in args.sizes) + " |"
    print(header)
    print("|" + "---|" * (3 + len(args.sizes)))
    table = {}
    for model, device, backend, n, rate, _ in rows:
        table.setdefault((model, device, backend), {})[n] = rate
    for (model, device, backend), rates in table.items():
        print(f"| {model} | {device} | {backend} | " + " | ".join(f"{rates[n]:.3g}" for n in args.sizes) + " |")

    print(f"\nstart-up: one model's four curve tables build in {build:.3f} s (median of {args.repeats}), "
          f"paid once by the first simulate() of a process")
    if "aflc1" in args.models and "aflc2" in args.models:
        print()
        for device in devices:
            for backend in args.backends:
                n = max(args.sizes)
                ratio = table[("aflc1", device, backend)][n] / table[("aflc2", device, backend)][n]
                print(f"AFLC 2 / AFLC 1 run time at N={n}, {device}, {backend}: {ratio:.2f}x (paper: ~17x)")

    if not args.no_opensim:
        sec, osim_err, our_err = opensim_speed(args.steps)
        trial_s = args.steps * DT
        print(f"\nOpenSim 4.6 Millard2012EquilibriumMuscle (damped), one muscle, accuracy 1e-7: {sec:.3f} s for a "
              f"{trial_s:g} s trial = {trial_s / sec:.3g} muscle-seconds per wall-second")
        print(f"RMS force deviation from OpenSim at accuracy 1e-9: OpenSim 1e-7 {osim_err:.2e} N, aflc-gym {our_err:.2e} N")
        for device in devices:
            for backend in args.backends:
                n = max(args.sizes)
                rate = table[("millard", device, backend)][n] * DT  # muscle-seconds per wall-second
                print(f"aflc-gym millard, N={n}, {device}, {backend}: {rate:.3g} muscle-seconds per wall-second "
                      f"= {rate / (trial_s / sec):.3g}x OpenSim")


if __name__ == "__main__":
    main()
