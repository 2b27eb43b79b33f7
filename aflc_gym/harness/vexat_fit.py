"""Fit VEXAT's cat soleus through simulation to real data, as its reference does (``aflc-gym fit-vexat``).

    aflc-gym fit-vexat --out results/vexat-fit

Two fits, in the reference's order (VEXAT-NOTES §3.2), each through simulations of the
experiment it is fitted to, as ``aflc-gym validate`` runs them:

1. **Crossbridges ← Kirsch, Boskov & Rymer 1994, Fig. 12** (REAL data, cat soleus): the
   stiffness and damping k̃_x,max and β̃_x,max so that the spring-damper K + jωB fitted to
   the force under the 90 Hz, ±1.6 mm perturbation, at the activation of a 5 N static
   force (the reference's force), is the soleus points' K and B at its tonic force. The
   reference fits them by a static formula, whose simulated stiffness comes out ~0.6-0.7x
   the target (VEXAT-NOTES §3.2, §5.3); here two grids of simulated muscles (5 x 5 scales
   of the defaults from 0.5 to 1.5, then 3 x 3 from -10 % to +10 % of the first's
   answer), each with K and B fitted by a plane in the two scales and solved for the
   target.
2. **The titin-actin bond ← Herzog & Leonard 2002, Fig. 7B** (REAL recordings), its 9 mm
   stretch at 9 mm/s, with the crossbridges of 1: the PEVK bond point Q
   (``titin_bond_point``) minimises the squared error of the force at 10 points during
   the ramp; then the bond's damping at full activation β̃_1,A (``active_bond_damping``),
   at 10 points between the ramp's end and deactivation. Each is searched within ±50 %
   of its default (Q within [0, 1]). The reference halves the interval 8 times; here a
   grid of 17 values, then 17 more across the best one's neighbours (a resolution of
   1/128 of the range), each grid one batched simulation. The force fitted is the
   stretch's minus the isometric trial's at +9 mm, measured and simulated, where the
   reference fits the force itself: with its default f_o the model's isometric force at
   +9 mm is 20.0 N against the recording's 23.6 N, and fitted to the force itself the
   bond made up for that (β̃_1,A went to its bound, 1.5x its default, and the
   enhancement grew further past the measured one).

The result is :data:`aflc_gym.vexat.PRESETS` ``["fitted"]`` (this command reproduces it;
tested): a fit to these data, which ``aflc-gym validate`` reports beside the defaults.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from .. import vexat
from ..realdata import load_digitized, load_recording
from ..results import Report, writable_dir, write_run
from . import validate as v

#: Values per grid of the bond's search, and grids per quantity.
GRID = 17
ROUNDS = 2
#: Points per window of the bond's squared error.
POINTS = 10
TRIAL = "F57"  # the 9 mm stretch
ISOMETRIC = "F52"  # isometric at +9 mm
#: Kirsch: the static force (N) that sets the trial's activation, its bandwidth (Hz), and
#: the scales of the default crossbridge stiffness and damping on each grid (per axis).
KIRSCH_FORCE = 5.0
KIRSCH_BANDWIDTH = 90.0
KIRSCH_GRIDS = (np.linspace(0.5, 1.5, 5), np.linspace(0.9, 1.1, 3))


def kirsch_trial() -> dict:
    """Kirsch's 90 Hz perturbation as validate runs it (m, (T,)) and Fig. 12's soleus K
    (N/mm) and B (N s/mm) against tonic force (N), each (points, 2) sorted by force."""
    n = round(v.KBR_SECONDS / v.KBR_DT) + 1
    k12 = load_digitized("fig_KirschBoskovRymer1994_Fig12_K")["Curve1"]
    b12 = load_digitized("fig_KirschBoskovRymer1994_Fig12_D")["Curve1"]
    return {
        "displacement": v.KBR_AMPLITUDE * v._kirsch_shapes(n)[KIRSCH_BANDWIDTH],
        "K": k12[np.argsort(k12[:, 0])],
        "B": b12[np.argsort(b12[:, 0])],
    }


def impedance(data: dict, **values: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K (N/mm), B (N s/mm) and tonic force (N) of K muscles with the given VEXAT parameters
    ((K,) tensors) under Kirsch's perturbation, each (K,)."""
    params = vexat.VexatParams.cat_soleus(**values)
    k = next(iter(values.values())).shape[0]
    reference = params.reference_mt_length()
    steps = data["displacement"].shape[0]
    path = torch.full((k,), reference, dtype=torch.float64)
    with torch.no_grad():
        activation = vexat.inverse_activation(torch.full((k,), KIRSCH_FORCE, dtype=torch.float64), path, params)
        disp = np.repeat(data["displacement"][:, None], k, 1)
        trial = vexat.simulate(
            reference + torch.as_tensor(disp), activation.expand(steps, k), dt=v.KBR_DT, params=params
        )
    keep = slice(round(v.KBR_SKIP / v.KBR_DT), None)
    force = trial.force.numpy()[keep]
    freq, H, _ = v._welch(1e3 * disp[keep], force, v.KBR_DT, v.KBR_SEGMENT)
    k_fit, b_fit = np.array([v._spring_damper(freq, H[:, c], KIRSCH_BANDWIDTH) for c in range(k)]).T
    return k_fit, b_fit, force.mean(0)


def fit_crossbridges(data: dict, progress=None) -> dict:
    """k̃_x,max and β̃_x,max whose simulated K and B are Fig. 12's at the tonic force."""
    tick = progress or (lambda: None)
    defaults = vexat.VexatParams.cat_soleus()
    scale = np.ones(2)
    for grid in KIRSCH_GRIDS:
        ks, bs = (a.ravel() for a in np.meshgrid(scale[0] * grid, scale[1] * grid))
        K, B, tonic = impedance(
            data,
            crossbridge_stiffness=torch.as_tensor(ks * defaults.crossbridge_stiffness),
            crossbridge_damping=torch.as_tensor(bs * defaults.crossbridge_damping),
        )
        # Each quantity's miss from the data at its own tonic force, as a plane in the two scales.
        x = np.stack([np.ones_like(ks), ks, bs], 1)
        miss_k = np.linalg.lstsq(x, K - np.interp(tonic, *data["K"].T), rcond=None)[0]
        miss_b = np.linalg.lstsq(x, B - np.interp(tonic, *data["B"].T), rcond=None)[0]
        scale = np.linalg.solve(np.stack([miss_k[1:], miss_b[1:]]), -np.array([miss_k[0], miss_b[0]]))
        tick()
    return {
        "crossbridge_stiffness": float(scale[0] * defaults.crossbridge_stiffness),
        "crossbridge_damping": float(scale[1] * defaults.crossbridge_damping),
    }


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


def fit(data: dict, progress=None, fixed: dict | None = None) -> tuple[dict, set]:
    """The bond's two quantities, fitted one after the other with the parameters ``fixed``
    (floats) held, and the quantities that ended on a bound of their search."""
    tick = progress or (lambda: None)
    defaults = vexat.VexatParams.cat_soleus()
    found: dict = {}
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
            held = {k: torch.full((GRID,), x, dtype=torch.float64) for k, x in {**(fixed or {}), **found}.items()}
            held.pop(name, None)
            e = errors(data, **held, **{name: torch.as_tensor(grid)})[window]
            best = int(np.argmin(e))
            lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, GRID - 1)]
            found[name] = float(grid[best])
            tick()
        if found[name] in ends:
            on_bound.add(name)
    return found, on_bound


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

    kirsch, hl2002 = kirsch_trial(), trial()
    print(
        f"Kirsch et al. 1994 Fig. 12 (REAL data), then Herzog & Leonard 2002 Fig. 7B (REAL recordings), 9 mm "
        f"stretch: {len(KIRSCH_GRIDS)} grids of VEXAT muscles for the crossbridges, {ROUNDS} grids of {GRID} for "
        "each of the bond's 2 quantities (minutes on 2 cores)"
    )
    with tqdm(total=len(KIRSCH_GRIDS) + 2 * ROUNDS, desc="fit-vexat", unit="grid") as bar:
        crossbridges = fit_crossbridges(kirsch, bar.update)
        bond, on_bound = fit(hl2002, bar.update, crossbridges)
    found = {**crossbridges, **bond}
    defaults = vexat.VexatParams.cat_soleus()
    both = lambda names: {k: torch.tensor([getattr(defaults, k), found[k]], dtype=torch.float64) for k in names}  # noqa: E731
    K, B, tonic = impedance(kirsch, **both(crossbridges))
    ramp, hold = errors(hl2002, **both(found))
    report = Report()
    report.say(
        "vexat_fit",
        "VEXAT's cat soleus fitted through simulation (a fit to these REAL data): the crossbridges to Kirsch, "
        f"Boskov & Rymer 1994 Fig. 12's soleus K and B at the tonic force of a {KIRSCH_FORCE:g} N static force "
        f"under the {KIRSCH_BANDWIDTH:g} Hz, ±1.6 mm perturbation; then the titin-actin bond to Herzog & "
        f"Leonard 2002 Fig. 7B's 9 mm stretch: Q to its force minus the isometric force at +9 mm at {POINTS} "
        f"points during the ramp, β̃_1,A at {POINTS} points between the ramp's end and deactivation (8.60 s)\n",
    )
    report.say("vexat_fit", "| quantity | default | fitted | fitted to | all defaults | all fitted | data |")
    report.say("vexat_fit", "|---|---|---|---|---|---|---|")
    data_k, data_b = (np.interp(tonic, *kirsch[q].T) for q in ("K", "B"))
    rows = [
        ("crossbridge_stiffness", f"K (N/mm) at {tonic[0]:.2f} / {tonic[1]:.2f} N", K, data_k, "{:.2f}"),
        ("crossbridge_damping", "B (N s/mm), same", B, data_b, "{:.4f}"),
        ("titin_bond_point", "RMS enhancement error, ramp (N)", np.sqrt(ramp / POINTS), None, "{:.2f}"),
        ("active_bond_damping", "RMS enhancement error, hold (N)", np.sqrt(hold / POINTS), None, "{:.2f}"),
    ]
    for name, target, got, data, fmt in rows:
        bound = " (on its search bound)" if name in on_bound else ""
        want = "" if data is None else f"{fmt.format(data[0])} / {fmt.format(data[1])}"
        report.say(
            "vexat_fit",
            f"| {name} | {getattr(defaults, name):g} | {found[name]:.4g}{bound} | {target} | "
            f"{fmt.format(got[0])} | {fmt.format(got[1])} | {want} |",
        )
    preset = ", ".join(f'"{k}": {x:.4g}' for k, x in found.items())
    print(f"\nvexat.PRESETS['fitted'] = {{{preset}}}")
    write_run(out, "aflc-gym fit-vexat", argv, report)
    print(f"wrote tables/vexat_fit.md and run.json to {out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
