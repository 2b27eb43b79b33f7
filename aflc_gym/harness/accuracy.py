"""Accuracy of the implicit step against OpenSim 4.6, by step size and Newton iterations.

``aflc-gym accuracy`` runs random smooth trials (±4 mm, activation 0.02-1,
1 s) through OpenSim's Millard2012EquilibriumMuscle (adaptive integrator,
accuracy 1e-7, output every 1 ms) and through the batched core, and prints the
RMS force error in % of f_o: the measurements behind the choice of BDF2 with
``NEWTON_ITERATIONS`` Newton iterations at 1 kHz. A step may take more
iterations, or a bracketed solve, where Newton has not converged
(``NEWTON_TOLERANCE``), so the columns differ by what stopping after k
iterations costs where it is allowed.
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path

import numpy as np
import torch

from .. import models
from . import oracle
from ..results import writable_dir
from .oracle import opensim_trial
from ..params import MuscleParams
from ..results import Report, write_run
from ..simulation import simulate
from ..trials import random_trial


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="aflc-gym accuracy", description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument(
        "--trials", type=int, default=4, help="number of random 1 s trials (one OpenSim run each, per model)"
    )
    ap.add_argument(
        "--steps-ms",
        nargs="+",
        type=float,
        default=[1.0, 2.0, 5.0, 10.0],
        help="step sizes of the batched core, ms (each a whole multiple of OpenSim's 1 ms output)",
    )
    ap.add_argument(
        "--iterations",
        nargs="+",
        type=int,
        default=[1, 2, 3],
        help="Newton iterations before each step's convergence test, to compare",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("results/accuracy"),
        help="folder for the table (tables/accuracy.md) and the run's run.json",
    )
    args = ap.parse_args(argv)
    if args.trials < 1:
        ap.error(f"--trials must be at least 1, got {args.trials}")
    if any(not 1 <= k <= models.MAX_NEWTON_ITERATIONS for k in args.iterations):
        ap.error(f"--iterations must be in [1, {models.MAX_NEWTON_ITERATIONS}] (MAX_NEWTON_ITERATIONS)")
    if any(s <= 0 or abs(s - round(s)) > 1e-9 for s in args.steps_ms):
        ap.error(f"--steps-ms must be positive whole milliseconds, got {args.steps_ms}")
    if not oracle.available():
        raise SystemExit(f"error: aflc-gym accuracy compares against OpenSim. {oracle.MISSING}")
    out = writable_dir(args.out)

    p = MuscleParams.cat_soleus()
    fo = p.max_isometric_force
    rng = np.random.default_rng(2026)
    fine = 1e-3
    trials = [random_trial(rng, 1001, fine, p.reference_mt_length(), 0.004) for _ in range(args.trials)]
    lmt = np.stack([t[0] for t in trials], 1)
    act = np.stack([t[1] for t in trials], 1)

    report = Report()
    say = partial(report.say, "accuracy")
    say(f"RMS force error against OpenSim 4.6, % of f_o, mean (max) over {args.trials} random trials\n")
    say("| model | step (ms) | " + " | ".join(f"{k} Newton" for k in args.iterations) + " |")
    say("|---|---|" + "---|" * len(args.iterations))
    default = models.NEWTON_ITERATIONS
    try:
        for name in ("millard", "millard-equilibrium", "millard-rigid"):
            ref = np.stack(
                [opensim_trial(name, lmt[:, i], act[:, i], dt=fine, params=p)["force"] for i in range(args.trials)], 1
            )
            for step_ms in args.steps_ms:
                stride = round(step_ms * 1e-3 / fine)
                cells = []
                for k in args.iterations:
                    models.NEWTON_ITERATIONS = k
                    with torch.no_grad():
                        f = simulate(name, lmt[::stride], act[::stride], dt=step_ms * 1e-3, params=p).force.numpy()
                    err = 100 * np.sqrt(np.mean((f - ref[::stride]) ** 2, axis=0)) / fo
                    cells.append(f"{err.mean():.4f} ({err.max():.4f})")
                    if name == "millard-rigid":  # no Newton solve: one column says it all
                        cells += ["same"] * (len(args.iterations) - 1)
                        break
                say(f"| {name} | {step_ms:g} | " + " | ".join(cells) + " |")
    finally:
        models.NEWTON_ITERATIONS = default
    write_run(out, "aflc-gym accuracy", argv, report)
    print(f"\nwrote tables/accuracy.md and run.json to {out}")


if __name__ == "__main__":
    main()
