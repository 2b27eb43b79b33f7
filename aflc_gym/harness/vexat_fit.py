"""Fit VEXAT's titin-actin bond to Herzog & Leonard 2002 Fig. 7B (REAL recordings, cat soleus).

    aflc-gym fit-vexat --out results/vexat-fit

As the VEXAT reference does (VEXAT-NOTES §3.2: fitFelineSoleusPevkActinBondLocation.m),
on the 9 mm stretch alone (9 mm/s, ending at +9 mm), one quantity after the other:

1. Q, where PEVK binds to actin (``titin_bond_point``), minimises the squared error of
   the force at 10 points during the ramp;
2. then β̃_1,A, the bond's damping at full activation (``active_bond_damping``), at 10
   points between the ramp's end and deactivation.

The force fitted is the stretch's minus the isometric trial's at +9 mm, measured and
simulated, where the reference fits the force itself: with its default f_o the model's
isometric force at +9 mm is 20.0 N against the recording's 23.6 N, and fitted to the
force itself the bond made up for that (β̃_1,A went to its bound, 1.5x its default,
and the enhancement grew further past the measured one).

Each starts at its default and is searched within ±50 % of it (Q within [0, 1]). The
reference halves the interval 8 times; here each quantity is searched on a grid of 17
values, then on 17 more across the best one's neighbours (a resolution of 1/128 of the
range), each grid one batched simulation. The muscle, its drive and its lengths are
those of ``aflc-gym validate``'s Herzog & Leonard 2002 experiment. The result is
:data:`aflc_gym.vexat.PRESETS` ``["hl2002"]`` (this command reproduces it; tested), a fit
to these data: the experiment reports it beside the defaults, its 9 mm row as fitted.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from .. import vexat
from ..realdata import load_recording
from ..results import Report, writable_dir, write_run
from . import validate as v

#: Values per grid, and grids per quantity.
GRID = 17
ROUNDS = 2
#: Points per window of the squared error.
POINTS = 10
TRIAL = "F57"  # the 9 mm stretch
ISOMETRIC = "F52"  # isometric at +9 mm


def trial() -> dict:
    """The 9 mm stretch and the isometric trial at +9 mm up to deactivation, as the validate
    experiment drives them: time (s), path displacements from 0 mm (m), (T, 2), activation,
    the measured enhancement (the stretch's force minus the isometric one's, N), and the
    sample indices of the ramp's and the hold's error points."""
    t_data, columns = load_recording(v.HL2_FILE)
    t = np.arange(round(v.HL2_DEACTIVATION / v.HL2_DT) + 1) * v.HL2_DT
    lengths = v._hl2_ramps(t, t_data, columns)
    length = lengths[TRIAL]
    isometric = np.interp(t, t_data, columns[ISOMETRIC])
    activation = v._hl2_drive(t, isometric)
    moving = np.nonzero((length > length[0]) & (length < length[-1]))[0]
    ramp_start, ramp_end = t[moving[0]], t[moving[-1]]
    at = lambda a, b: np.round(np.linspace(a, b, POINTS) / v.HL2_DT).astype(int)  # noqa: E731
    return {
        "t": t,
        "displacement": np.stack([length, lengths[ISOMETRIC]], 1) * 1e-3,
        "activation": activation,
        "enhancement": np.interp(t, t_data, columns[TRIAL]) - isometric,
        "ramp": at(ramp_start, ramp_end),
        "hold": at(ramp_end, v.HL2_DEACTIVATION),
    }


def errors(data: dict, **values: torch.Tensor) -> np.ndarray:
    """(2, K): the squared error of the enhancement (N²) at the ramp's and at the hold's
    points of K muscles, each with the given VEXAT parameters ((K,) tensors)."""
    k = next(iter(values.values())).shape[0]
    # Each muscle twice, side by side: the stretch, and the isometric trial.
    params = vexat.VexatParams.cat_soleus(**{name: x.repeat_interleave(2) for name, x in values.items()})
    path = v._hl2_path(params, np.tile(data["displacement"], (1, k)))
    drive = torch.as_tensor(np.repeat(data["activation"][:, None], 2 * k, 1))
    with torch.no_grad():
        force = vexat.simulate(path, drive, dt=v.HL2_DT, params=params).force.numpy()
    enhancement = force[:, 0::2] - force[:, 1::2]
    return np.stack(
        [((enhancement[data[w]] - data["enhancement"][data[w], None]) ** 2).sum(0) for w in ("ramp", "hold")]
    )


def fit(data: dict, progress=None) -> tuple[dict, list, set]:
    """The two quantities, fitted one after the other; each grid's (name, values, errors);
    and the quantities that ended on a bound of their search."""
    tick = progress or (lambda: None)
    defaults = vexat.VexatParams.cat_soleus()
    found: dict = {}
    searched = []
    on_bound = set()
    for name, window, bounds in (
        ("titin_bond_point", 0, (0.0, 1.0)),
        ("active_bond_damping", 1, (0.0, np.inf)),
    ):
        x0 = getattr(defaults, name)
        lo, hi = max(bounds[0], 0.5 * x0), min(bounds[1], 1.5 * x0)
        ends = lo, hi
        for _ in range(ROUNDS):
            grid = np.linspace(lo, hi, GRID)
            fixed = {k: torch.full((GRID,), x, dtype=torch.float64) for k, x in found.items() if k != name}
            e = errors(data, **fixed, **{name: torch.as_tensor(grid)})[window]
            searched.append((name, grid, e))
            best = int(np.argmin(e))
            lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, GRID - 1)]
            found[name] = float(grid[best])
            tick()
        if found[name] in ends:
            on_bound.add(name)
    return found, searched, on_bound


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="aflc-gym fit-vexat", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--out", type=Path, default=Path("results/vexat-fit"), help="folder for tables/vexat_fit.md and run.json"
    )
    args = ap.parse_args(argv)
    out = writable_dir(args.out)
    start = time.perf_counter()
    from tqdm import tqdm

    data = trial()
    print(
        f"Herzog & Leonard 2002 Fig. 7B (REAL recordings), 9 mm stretch: {ROUNDS} grids of {GRID} VEXAT muscles "
        f"for each of 2 quantities, {len(data['t'])} steps of {v.HL2_DT * 1e3:g} ms each (minutes on 2 cores)"
    )
    with tqdm(total=2 * ROUNDS, desc="fit-vexat", unit="grid") as bar:
        found, _, on_bound = fit(data, bar.update)
    defaults = vexat.VexatParams.cat_soleus()
    before = errors(data, **{k: torch.tensor([getattr(defaults, k)], dtype=torch.float64) for k in found})[:, 0]
    after = errors(data, **{k: torch.tensor([x], dtype=torch.float64) for k, x in found.items()})[:, 0]
    report = Report()
    report.say(
        "vexat_fit",
        "VEXAT's titin-actin bond fitted to Herzog & Leonard 2002 Fig. 7B (REAL recordings, cat soleus), "
        f"9 mm stretch at 9 mm/s: Q to its force minus the isometric force at +9 mm at {POINTS} points during "
        f"the ramp, then β̃_1,A at {POINTS} points between the ramp's end and deactivation (8.60 s); RMS error "
        "of that enhancement, N. A fit to these data.\n",
    )
    report.say(
        "vexat_fit", "| quantity | default | fitted | searched | RMS error, default (N) | RMS error, fitted (N) |"
    )
    report.say("vexat_fit", "|---|---|---|---|---|---|")
    for i, (name, value) in enumerate(found.items()):
        rms = lambda e: np.sqrt(e[i] / POINTS)  # noqa: E731
        report.say(
            "vexat_fit",
            f"| {name} | {getattr(defaults, name):g} | {value:.4g}{' (on its bound)' if name in on_bound else ''} | "
            f"±50 % of the default | {rms(before):.2f} | {rms(after):.2f} |",
        )
    preset = ", ".join(f'"{k}": {x:.4g}' for k, x in found.items())
    print(f"\nvexat.PRESETS['hl2002'] = {{{preset}}}")
    write_run(out, "aflc-gym fit-vexat", argv, report)
    print(f"wrote tables/vexat_fit.md and run.json to {out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
