"""``aflc-gym validate``: the models against real cat-soleus measurements.

Every experiment uses data digitized from published figures (``data/real/``,
see its ``PROVENANCE.md``); every number it prints is a fit or a prediction
computed here, and the tables say which.

Experiments (``--experiments``):

- ``tetanic``: the preset's curves against Scott, Brown & Loeb 1996, and
  refitted (:func:`tetanic`).
- ``herzog-leonard``: force after isokinetic shortening and stretching,
  Herzog & Leonard 1997 (:func:`herzog_leonard`).
- ``rack-westbury``: rate-dependent active force-length, Rack & Westbury
  1969 Fig. 8 (the continuous curves d03..d60, distributed stimulation at 3, 5,
  10, 35 and 60 impulses/s). The figure's length ticks are unlabelled; they sit
  1.00 digitized unit apart and the ankle-angle axis implies ~1.3 cm moment
  arm per unit if a unit is 1 cm, so x is read as cm of MT length with an
  unknown offset: MT length = l_ref + (x − 4.34 cm) + ``length_offset``, the
  offset fitted. Tension (kg) × 9.80665 is N. The curves are active tension
  (passive subtracted), so predictions are too. Each model fits one activation
  per rate, the offset and f_o; ``aflc1 (fitted)``, ``aflc2 (fitted)`` and
  ``hatze (fitted)`` also fit their coupling coefficients; ``aflc1
  (γ = 0.15)`` keeps Lloyd & Besier's value.

Output: markdown tables on stdout, ``validate.csv`` with the columns
``experiment,model,quantity,measured,predicted,error`` (error = predicted −
measured; a row per data point, per peak length, per RMSE and per fitted
coefficient, ``measured`` empty where there is none), and one figure per
experiment.
"""
from __future__ import annotations

import argparse
import csv
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import fit as fitting
from .cli import writable_dir
from .models import get_model
from .params import MuscleParams
from .realdata import SOURCES, load_digitized
from .simulation import equilibrium

KG = 9.80665  # N per kg-force

#: Rack & Westbury 1969, Fig. 8: series -> stimulus rate, impulses/s.
RW_RATES = {"d03": 3, "d05": 5, "d10": 10, "d35": 35, "d60": 60}
#: x of the 35/s peak (digitized units, read as cm): the reference length.
RW_X_REF = 4.34

#: (label, model, fixed coefficients, free coefficients with bounds).
RW_MODELS = [
    ("millard", "millard", {}, {}),
    ("aflc1 (γ = 0.15)", "aflc1", {"gamma": 0.15}, {}),
    ("aflc1 (fitted)", "aflc1", {}, {"gamma": (0.0, 3.0)}),
    ("aflc2 (fitted)", "aflc2", {}, {"gamma": (0.0, 0.8), "slack_shift_ratio": (0.0, 1.6)}),
    ("hatze (fitted)", "hatze", {}, {"k": (2.0, 5.0), "c_eta": (0.1, 100.0), "nu": (1.0, 5.0)}),
]


@dataclass
class Experiment:
    """One experiment's output."""

    name: str
    source: str
    rows: list = field(default_factory=list)  # validate.csv rows
    tables: list = field(default_factory=list)  # markdown
    figures: list = field(default_factory=list)  # file names written


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, exp: Experiment, path: Path, title: str) -> None:
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    _pyplot().close(fig)
    exp.figures.append(path.name)


def rack_westbury(out: Path, progress=None, models=None) -> Experiment:
    """Fit ``models`` (rows of :data:`RW_MODELS`, default all) to Rack & Westbury's rate-dependent force-length curves."""
    tick = progress or (lambda label: None)
    models = RW_MODELS if models is None else models
    data = load_digitized("RackWestbury1969_Figure8")
    series = {rate: data[name][np.argsort(data[name][:, 0])] for name, rate in RW_RATES.items()}
    params = MuscleParams.cat_soleus()
    l_ref = params.reference_mt_length()
    to_lmt = lambda x: l_ref + 0.01 * (np.asarray(x) - RW_X_REF)  # noqa: E731
    trials = [fitting.Trial(to_lmt(xy[:, 0]), KG * xy[:, 1], group=rate, active_only=True, name=f"{rate}/s")
              for rate, xy in series.items()]
    peak_measured = max(float(t.force.max()) for t in trials)
    exp = Experiment("rack-westbury", SOURCES["RackWestbury1969_Figure8"])
    grid = np.linspace(1.5, 6.0, 451)
    fits = {}
    for label, model, fixed, free in models:
        quantities = {"activation": (0.0, 1.0), "length_offset": (-0.03, 0.03, 0.0), "max_isometric_force": (5.0, 100.0, 22.0), **free}
        res = fitting.fit(model, trials, quantities, params=params, coefficients=fixed)
        tick(f"rack-westbury: {label}")
        act = res.values["activation"]
        offset = res.values["length_offset"]
        curves = {}
        for rate in series:
            lmt = to_lmt(grid) + offset
            total = equilibrium(model, lmt, act[rate], params=res.params, **res.coefficients).force
            rest = equilibrium(model, lmt, 0.0, params=res.params.replace(minimum_activation=0.0), **res.coefficients).force
            curves[rate] = (total - rest).numpy()
        fits[label] = (res, curves)
        for trial, pred, (rate, xy) in zip(trials, res.predicted, series.items()):
            for x, m, p in zip(xy[:, 0], trial.force, pred):
                exp.rows.append((exp.name, label, f"active tension N, {rate}/s, x={x:.3f}", m, p, p - m))
            exp.rows.append((exp.name, label, f"rmse N, {rate}/s", "", float(np.sqrt(np.mean((pred - trial.force) ** 2))), ""))
            exp.rows.append((exp.name, label, f"peak length cm, {rate}/s", float(xy[np.argmax(xy[:, 1]), 0]),
                             float(grid[np.argmax(curves[rate])]), float(grid[np.argmax(curves[rate])] - xy[np.argmax(xy[:, 1]), 0])))
        exp.rows.append((exp.name, label, "rmse N, all", "", res.rmse, ""))
        for name, value in res.values.items():
            for g, v in (value.items() if isinstance(value, dict) else [(None, value)]):
                q = name if g is None else f"{name}, {g}/s"
                se = res.standard_errors[name] if g is None else res.standard_errors[name][g]
                exp.rows.append((exp.name, label, f"fitted {q} (se {se:.3g})", "", v, ""))

    rates = list(series)
    head = "| model | RMSE (N) | % of peak | " + " | ".join(f"{r}/s" for r in rates) + " | coefficients (± SE) | on a bound |"
    lines = [f"Rack & Westbury 1969 Fig. 8 (REAL data, cat soleus): active tension vs MT length. RMSE of the FIT, N and "
             f"% of the largest measured tension ({peak_measured:.1f} N); each model fits one activation per rate, a "
             f"length offset and f_o\n", head, "|---|---|---|" + "---|" * len(rates) + "---|---|"]
    for label, (res, _) in fits.items():
        coeffs = ", ".join(f"{k} {res.values[k]:.3g} ± {res.standard_errors[k]:.2g}" for k in res.values
                           if k not in ("activation", "length_offset", "max_isometric_force")) or "-"
        lines.append(f"| {label} | {res.rmse:.2f} | {100 * res.rmse / peak_measured:.1f} | "
                     + " | ".join(f"{e:.2f}" for e in res.rmse_per_trial) + f" | {coeffs} | {', '.join(res.on_bound) or '-'} |")
    exp.tables.append("\n".join(lines))

    lines = ["Length of peak active tension, cm on the figure's length axis (measured: the highest digitized point; "
             "model: the maximum of the fitted curve on x in [1.5, 6])\n",
             "| rate | measured | " + " | ".join(fits) + " |", "|---|---|" + "---|" * len(fits)]
    for rate, xy in series.items():
        measured = f"{xy[np.argmax(xy[:, 1]), 0]:.2f}" + (" (last point)" if np.argmax(xy[:, 1]) == len(xy) - 1 else "")
        cells = [f"{grid[np.argmax(c[rate])]:.2f}" + (" (grid end)" if np.argmax(c[rate]) == len(grid) - 1 else "")
                 for _, c in fits.values()]
        lines.append(f"| {rate}/s | {measured} | " + " | ".join(cells) + " |")
    exp.tables.append("\n".join(lines))

    lines = ["Optimum shift γ (1 − a) per rate, in l_opt, of the AFLC fits: the quantity the data determine when γ and "
             "the activations trade off along a ridge\n",
             "| model | " + " | ".join(f"{r}/s" for r in rates) + " |", "|---|" + "---|" * len(rates)]
    for label, (res, _) in fits.items():
        gamma = res.coefficients.get("gamma")
        if gamma is not None and label.startswith("aflc"):
            lines.append(f"| {label} | " + " | ".join(f"{gamma * (1 - res.values['activation'][r]):.3f}" for r in rates) + " |")
    exp.tables.append("\n".join(lines))

    lines = ["Fitted activation per rate, length offset (mm) and f_o (N), ± SE\n",
             "| model | " + " | ".join(f"a {r}/s" for r in rates) + " | offset (mm) | f_o (N) |", "|---|" + "---|" * (len(rates) + 2)]
    for label, (res, _) in fits.items():
        a, se = res.values["activation"], res.standard_errors["activation"]
        lines.append(f"| {label} | " + " | ".join(f"{a[r]:.3f} ± {se[r]:.2g}" for r in rates)
                     + f" | {1e3 * res.values['length_offset']:.1f} ± {1e3 * res.standard_errors['length_offset']:.1f}"
                     f" | {res.values['max_isometric_force']:.1f} ± {res.standard_errors['max_isometric_force']:.1f} |")
    exp.tables.append("\n".join(lines))

    plt = _pyplot()
    fig, axes = plt.subplots(1, len(fits), figsize=(3.6 * len(fits), 3.4), sharey=True, squeeze=False)
    axes = axes[0]
    colors = {r: f"C{i}" for i, r in enumerate(rates)}
    for ax, (label, (res, curves)) in zip(axes, fits.items()):
        for rate, xy in series.items():
            ax.plot(xy[:, 0], KG * xy[:, 1], "o", ms=3, color=colors[rate], label=f"{rate}/s")
            ax.plot(grid, curves[rate], "-", lw=1, color=colors[rate])
        ax.set_title(f"{label}\nRMSE {res.rmse:.2f} N", fontsize=9)
        ax.set_xlabel("muscle length (cm, figure axis; offset fitted)", fontsize=8)
        ax.set_xlim(1.4, 5.6)
    axes[0].set_ylabel("active tension (N)")
    axes[0].legend(fontsize=7, title="measured / fit", title_fontsize=7)
    _save(fig, exp, out / "rack_westbury.png", "REAL data: Rack & Westbury 1969 Fig. 8 (cat soleus), points; model fits, lines")
    return exp


#: Curve parameters fitted in the tetanic experiment, with bounds. Bounds keep
#: each curve buildable; a combination a curve refuses is skipped by the fit.
TETANIC_FREE = {
    "active": {"active_force_length.min_norm_active_fiber_length": (0.3, 0.6),
               "active_force_length.transition_norm_fiber_length": (0.61, 0.9),
               "active_force_length.max_norm_active_fiber_length": (1.2, 2.4),
               "active_force_length.shallow_ascending_slope": (0.0, 2.0)},
    "passive": {"passive_force_length.strain_at_one_norm_force": (0.2, 1.5),
                "passive_force_length.stiffness_at_one_norm_force": (1.5, 12.0),
                "passive_force_length.stiffness_at_low_force": (0.01, 0.6),
                "passive_force_length.curviness": (0.0, 1.0)},
    "velocity": {"force_velocity.concentric_slope_near_vmax": (0.01, 0.99),
                 "force_velocity.isometric_slope": (1.1, 15.0),
                 "force_velocity.eccentric_slope_near_vmax": (0.01, 0.5),
                 "force_velocity.max_eccentric_velocity_force_multiplier": (1.05, 2.0),
                 "force_velocity.concentric_curviness": (0.0, 1.0),
                 "force_velocity.eccentric_curviness": (0.0, 1.0)},
}


#: The refitted curves on the cat-soleus muscle, written by ``tetanic`` and
#: shipped as ``data/real/`` + this name (:meth:`MuscleParams.cat_soleus_scott1996`).
PRESET_FILE = "cat_soleus_scott1996.json"


def tetanic(out: Path, progress=None) -> Experiment:
    """The cat-soleus preset's curves against Scott, Brown & Loeb 1996 (Figs. 3A, 4A), and refitted.

    The data are normalised by the papers: force in F0, fascicle length in L0,
    velocity in L0/s (lengthening positive), so x = velocity / v_max for the
    force-velocity curve (v_max = 4.65 L0/s in the preset). The curves are
    compared as the ``millard`` model uses them (OpenSim's damped variant:
    active minimum 0, flat force-velocity ends). Each curve is refitted alone
    through :func:`aflc_gym.fit.fit`, on a unit rigid-tendon muscle (l_opt =
    l_s = 1, no pennation), so the model force is the curve itself; one start,
    the preset's values. The refitted curves on the preset's muscle are written
    to :data:`PRESET_FILE`.
    """
    tick = progress or (lambda label: None)
    fl3 = load_digitized("fig_ScottBrownLoeb1996_fig3")
    fv4 = load_digitized("fig_ScottBrownLoeb1996_fig4")["fv"]
    active = np.concatenate([v for k, v in fl3.items() if k.startswith("fl")])
    passive = np.concatenate([v for k, v in fl3.items() if k.startswith("fp")])
    preset = MuscleParams.cat_soleus()
    vmax = preset.max_contraction_velocity
    in_use = get_model("millard").curves_in_use(preset)
    unit = MuscleParams(max_isometric_force=1.0, optimal_fiber_length=1.0, tendon_slack_length=1.0, pennation_angle=0.0,
                        max_contraction_velocity=vmax, minimum_activation=0.0,
                        active_force_length=in_use.active_force_length, force_velocity=in_use.force_velocity,
                        passive_force_length=in_use.passive_force_length, tendon_force_length=in_use.tendon_force_length)
    dt = 1e-3
    t = np.arange(3) * dt
    cases = {
        "active": ("active force-length (F0 vs L0)", active, "active_force_length", lambda c, x: c.exact(x)[0].numpy(),
                   [fitting.Trial(1.0 + active[:, 0], active[:, 1], activation=1.0, active_only=True)]),
        "passive": ("passive force-length (F0 vs L0)", passive, "passive_force_length", lambda c, x: c.exact(x)[0].numpy(),
                    [fitting.Trial(1.0 + passive[:, 0], passive[:, 1], activation=0.0)]),
        # One three-sample ramp per point; the middle sample is at l = l_opt
        # with MT velocity v, where the rigid muscle's force is f_V(v / v_max).
        "velocity": ("force-velocity (F/F_iso vs L0/s)", fv4, "force_velocity", lambda c, x: c.exact(x / vmax)[0].numpy(),
                     [fitting.Trial(2.0 + v * (t - dt), np.full(3, f), activation=1.0, dt=dt, weight=[0.0, 1.0, 0.0])
                      for v, f in fv4]),
    }
    exp = Experiment("tetanic", SOURCES["fig_ScottBrownLoeb1996_fig3"] + " and Fig. 4A")
    results = {}
    for key, (label, data, curve_name, evaluate, trials) in cases.items():
        before = evaluate(getattr(in_use, curve_name), data[:, 0])
        res = fitting.fit("millard-rigid", trials, TETANIC_FREE[key], params=unit, restarts=1, max_iterations=25)
        tick(f"tetanic: {key}")
        after = evaluate(getattr(res.params, curve_name), data[:, 0])
        results[key] = (label, data, curve_name, evaluate, before, after, res)
        for (x, y), b, a in zip(data, before, after):
            exp.rows.append((exp.name, "preset", f"{key} x={x:.4f}", y, float(b), float(b - y)))
            exp.rows.append((exp.name, "fitted", f"{key} x={x:.4f}", y, float(a), float(a - y)))
        exp.rows.append((exp.name, "preset", f"{key} rmse", "", float(np.sqrt(np.mean((before - data[:, 1]) ** 2))), ""))
        exp.rows.append((exp.name, "fitted", f"{key} rmse", "", float(np.sqrt(np.mean((after - data[:, 1]) ** 2))), ""))
        for q, v in res.values.items():
            name = q.split(".")[1]
            was = getattr(getattr(in_use, curve_name), fitting.CURVE_ALIASES.get(name, name))
            exp.rows.append((exp.name, "fitted", f"{q} (se {res.standard_errors[q]:.3g})", was, v, v - was))

    # The refitted curves on the preset's muscle: MuscleParams.cat_soleus_scott1996() ships this file.
    refit = preset.replace(**{curve_name: getattr(res.params, curve_name) for _, _, curve_name, _, _, _, res in results.values()})
    refit.save(out / PRESET_FILE)

    lines = ["Scott, Brown & Loeb 1996 (REAL data, cat soleus, specimens S8-S12): RMSE of the cat-soleus preset's curves "
             "(as the millard model uses them) and of the same curves REFITTED to these data, in F0\n",
             "| curve | points | RMSE preset | RMSE fitted | fitted parameters (± SE) | on a bound |", "|---|---|---|---|---|---|"]
    for key, (label, data, curve_name, _, before, after, res) in results.items():
        params_ = ", ".join(f"{q.split('.')[1]} {v:.3g} ± {res.standard_errors[q]:.2g}" for q, v in res.values.items())
        lines.append(f"| {label} | {len(data)} | {np.sqrt(np.mean((before - data[:, 1]) ** 2)):.3f} | "
                     f"{np.sqrt(np.mean((after - data[:, 1]) ** 2)):.3f} | {params_} | "
                     f"{', '.join(q.split('.')[1] for q in res.on_bound) or '-'} |")
    exp.tables.append("\n".join(lines))

    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, (key, (label, data, curve_name, evaluate, _, _, res)) in zip(axes, results.items()):
        lo, hi = data[:, 0].min(), data[:, 0].max()
        x = np.linspace(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), 300)
        ax.plot(data[:, 0], data[:, 1], "k.", ms=4, label="measured")
        ax.plot(x, evaluate(getattr(in_use, curve_name), x), "C0", label="cat-soleus preset")
        ax.plot(x, evaluate(getattr(res.params, curve_name), x), "C3--", label="refitted")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("L0/s" if key == "velocity" else "fascicle length (L0)", fontsize=8)
    axes[0].set_ylabel("force (F0)")
    axes[0].legend(fontsize=7)
    exp.figures.append(PRESET_FILE)
    _save(fig, exp, out / "tetanic.png", "REAL data: Scott, Brown & Loeb 1996 Figs. 3A, 4A (cat soleus) against the preset's curves")
    return exp


#: Models driven with Herzog & Leonard's measured lengths, at their default coefficients.
HL_MODELS = ("millard", "aflc1", "aflc2")
HL_DT = 1e-3  # s, the uniform grid the digitized traces are put on
HL_START = 1.0  # s: simulations start in the isometric hold before the ramps
HL_END = 4.15  # s: the last time every digitized force trace reaches
HL_ISOMETRIC_FORCE = "c11"  # the dashed line: isometric force at the final length (0 mm)


def _on_grid(xy: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A digitized trace on the grid ``t``: points sorted by time, points at the
    same time averaged, then linear interpolation (no extrapolation needed:
    the grid lies inside every trace)."""
    order = np.argsort(xy[:, 0], kind="stable")
    x, y = xy[order, 0], xy[order, 1]
    ux, inverse = np.unique(x, return_inverse=True)
    uy = np.bincount(inverse, weights=y) / np.bincount(inverse)
    return np.interp(t, ux, uy)


def herzog_leonard(out: Path, progress=None) -> Experiment:
    """History dependence after isokinetic ramps: Herzog & Leonard 1997, Fig. 1A.

    The ten traces (c01-c05: shortening from +4 mm, c06-c10: stretching from
    −4 mm, to 0 mm at several speeds, then held) are put on a 1 ms grid
    (:func:`_on_grid`); the length traces are the digitized corner points,
    joined by straight lines as in the figure. 0 mm is taken as the preset's
    reference MT length plus an offset, and activation 1 (tetanic nerve
    stimulation) at the holds; f_o and the offset are fitted to the three
    isometric forces at −4, 0 (the dashed line, c11) and +4 mm. Then, as the
    AFLC paper's protocol does, each trace's activation is inverted from its
    own isometric hold just before the ramp (mean force over 1.3-1.5 s), and
    each model is driven from 1.0 s with the measured length. Reported: RMSE
    during the ramp and during the hold after it, and the force left at the
    end relative to the isometric force at 0 mm (force depression after
    shortening, enhancement after stretching), measured beside predicted.
    """
    from .benchmark.pipeline import inverse_activation
    from .simulation import simulate

    tick = progress or (lambda label: None)
    forces = load_digitized("fig_HerzogLeonard1997Fig1A_forces")
    lengths = load_digitized("fig_HerzogLeonard1997Fig1A_length")
    names = [f"c{i:02d}" for i in range(1, 11)]
    t = np.arange(round((HL_END - HL_START) / HL_DT) + 1) * HL_DT + HL_START
    force = np.stack([_on_grid(forces[n], t) for n in names], 1)  # (T, 10) N
    disp = np.stack([_on_grid(lengths[n], t) for n in names], 1) * 1e-3  # (T, 10) m
    ramp_end = np.array([lengths[n][np.argsort(lengths[n][:, 0])][2, 0] for n in names])  # s
    ramp_start = np.array([lengths[n][np.argsort(lengths[n][:, 0])][1, 0] for n in names])
    iso_force = float(forces[HL_ISOMETRIC_FORCE][:, 1].mean())
    hold = (t >= 1.3) & (t <= 1.5)
    params = MuscleParams.cat_soleus()
    l_ref = params.reference_mt_length()
    # The three isometric forces: each hold's mean at +-4 mm, the dashed line at 0 mm.
    iso = [(4e-3, force[hold][:, :5].mean()), (-4e-3, force[hold][:, 5:].mean()), (0.0, iso_force)]
    exp = Experiment("herzog-leonard", SOURCES["fig_HerzogLeonard1997Fig1A_forces"])
    predicted = {}
    for model in HL_MODELS:
        static = fitting.fit(model, [fitting.Trial(l_ref + np.array([d for d, _ in iso]), np.array([f for _, f in iso]),
                                                   activation=1.0)],
                             {"max_isometric_force": (5.0, 200.0, 40.0), "length_offset": (-0.02, 0.02, 0.0)}, params=params)
        p, offset = static.params, static.values["length_offset"]
        lmt = l_ref + offset + disp
        act = inverse_activation(model, force[hold].mean(0), lmt[hold].mean(0), p).numpy().clip(0, 1)
        sim = simulate(model, lmt, np.tile(act, (len(t), 1)), dt=HL_DT, params=p).force.detach().numpy()
        iso_model = equilibrium(model, l_ref + offset, act, params=p).force.numpy()
        predicted[model] = (sim, iso_model, static, act)
        tick(f"herzog-leonard: {model}")

    end = t >= HL_END - 0.05
    rows = []
    for j, n in enumerate(names):
        ramp = (t >= ramp_start[j]) & (t <= ramp_end[j])
        after = t > ramp_end[j]
        speed = 4.0 / (ramp_end[j] - ramp_start[j])
        kind = "shortening" if j < 5 else "stretching"
        left = float(force[end, j].mean() - iso_force)
        cells = []
        for model, (sim, iso_model, _, _) in predicted.items():
            e_ramp = float(np.sqrt(np.mean((sim[ramp, j] - force[ramp, j]) ** 2)))
            e_after = float(np.sqrt(np.mean((sim[after, j] - force[after, j]) ** 2)))
            left_model = float(sim[end, j].mean() - iso_model[j])
            cells.append((model, e_ramp, e_after, left_model))
            exp.rows += [(exp.name, model, f"rmse N during ramp, {n}", "", e_ramp, ""),
                         (exp.name, model, f"rmse N during hold after ramp, {n}", "", e_after, ""),
                         (exp.name, model, f"force left vs isometric N, {n}", left, left_model, left_model - left)]
        rows.append((n, kind, speed, left, cells))

    lines = ["Herzog & Leonard 1997 Fig. 1A (REAL data, cat soleus): each model driven with the measured length, "
             "activation inverted from each trace's isometric hold; RMSE (N) during the ramp / the hold after it, and "
             f"the force left at {HL_END - 0.05:.2f}-{HL_END:.2f} s minus the isometric force at 0 mm ({iso_force:.1f} N "
             "measured; each model's own)\n",
             "| trace | ramp | speed (mm/s) | force left, measured (N) | " + " | ".join(f"{m}: RMSE ramp / hold, left (N)" for m in HL_MODELS) + " |",
             "|---|---|---|---|" + "---|" * len(HL_MODELS)]
    for n, kind, speed, left, cells in rows:
        lines.append(f"| {n} | {kind} | {speed:.1f} | {left:+.1f} | "
                     + " | ".join(f"{a:.1f} / {b:.1f}, {c:+.1f}" for _, a, b, c in cells) + " |")
    lines.append("\nFitted to the three isometric forces (activation 1): " + "; ".join(
        f"{m}: f_o {st.values['max_isometric_force']:.1f} N, offset {1e3 * st.values['length_offset']:.1f} mm, "
        f"RMSE {st.rmse:.2f} N, activations inverted from the holds {a.min():.3f}-{a.max():.3f}"
        for m, (_, _, st, a) in predicted.items()))
    exp.tables.append("\n".join(lines))

    plt = _pyplot()
    fig, axes = plt.subplots(1, len(HL_MODELS), figsize=(4.2 * len(HL_MODELS), 3.4), sharey=True, squeeze=False)
    for ax, (model, (sim, *_)) in zip(axes[0], predicted.items()):
        for j in range(10):
            ax.plot(t, force[:, j], color="k", lw=0.8, alpha=0.6)
            ax.plot(t, sim[:, j], color="C0" if j < 5 else "C3", lw=0.8)
        ax.axhline(iso_force, color="k", ls="--", lw=0.6)
        ax.set_title(f"{model} (blue: shortening, red: stretching; black: measured)", fontsize=8)
        ax.set_xlabel("time (s)")
    axes[0, 0].set_ylabel("force (N)")
    _save(fig, exp, out / "herzog_leonard.png", "REAL data: Herzog & Leonard 1997 Fig. 1A (cat soleus) and models driven by its lengths")
    return exp


EXPERIMENTS = {"rack-westbury": rack_westbury, "tetanic": tetanic, "herzog-leonard": herzog_leonard}
#: Fits each experiment runs (for the progress bar).
FITS = {"rack-westbury": len(RW_MODELS), "tetanic": len(TETANIC_FREE), "herzog-leonard": len(HL_MODELS)}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="aflc-gym validate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/validate"),
                    help="folder for validate.csv and the figures (default: results/validate)")
    ap.add_argument("--experiments", nargs="+", choices=list(EXPERIMENTS), default=list(EXPERIMENTS),
                    help="experiments to run (default: all)")
    args = ap.parse_args(argv)
    out = writable_dir(args.out)
    start = time.perf_counter()
    results = []
    with tqdm(total=sum(FITS[name] for name in args.experiments), desc="validate", unit="fit") as bar:
        def done(label):
            bar.set_postfix_str(label)
            bar.update(1)

        for name in args.experiments:
            results.append(EXPERIMENTS[name](out, progress=done))
    with open(out / "validate.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["experiment", "model", "quantity", "measured", "predicted", "error"])
        for exp in results:
            w.writerows([(e, m, q, *(f"{v:.6g}" if isinstance(v, float) else v for v in rest)) for e, m, q, *rest in exp.rows])
    print("\nREAL data: digitized from published figures (data/real/PROVENANCE.md). Values are fits to these data.\n")
    for exp in results:
        print(f"## {exp.name}: {exp.source}\n")
        for table in exp.tables:
            print(table + "\n")
    figures = ", ".join(f for exp in results for f in exp.figures)
    print(f"wrote validate.csv, {figures} to {out} in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
