"""``aflc-gym validate``: the models against real cat-soleus measurements.

Every experiment uses data digitized from published figures (``data/real/``,
see its ``PROVENANCE.md``); every number it prints is a fit or a prediction
computed here, and the tables say which.

Experiments (``--experiments``):

- ``tetanic``: the preset's curves against Scott, Brown & Loeb 1996, refitted,
  and both against Brown et al. 1996 and 1998, held out (:func:`tetanic`).
- ``herzog-leonard``: force after isokinetic shortening and stretching,
  Herzog & Leonard 1997 (:func:`herzog_leonard`).
- ``kirsch``: stiffness and damping under stochastic length perturbations,
  Kirsch, Boskov & Rymer 1994 (:func:`kirsch`).
- ``herzog-leonard-2002``: force enhancement after active stretch, Herzog &
  Leonard 2002 Fig. 7B (recordings, not digitized), with VEXAT beside the
  Hill models (:func:`herzog_leonard_2002`).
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
import dataclasses
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .. import fit as fitting
from .. import vexat
from ..cache import written_beside
from ..results import writable_dir
from ..models import get_model, muscle_tensors
from ..params import MuscleParams
from ..realdata import SOURCES, load_digitized, load_recording
from ..results import write_run
from ..simulation import activation_of, equilibrium, inverse_activation, simulate

KG = 9.80665  # N per kg-force

#: Rack & Westbury 1969, Fig. 8: series -> stimulus rate, impulses/s.
RW_RATES = {"d03": 3, "d05": 5, "d10": 10, "d35": 35, "d60": 60}
#: x of the 35/s peak (digitized units, read as cm): the reference length.
RW_X_REF = 4.34

#: (label, model, fixed coefficients, free coefficients with bounds, muscle). A
#: VEXAT muscle is fitted through the ``millard`` balance on its muscle and
#: curves (:meth:`~aflc_gym.vexat.VexatParams.at_rest_hill`), and its rows
#: are its own rest forces at the fitted values (:func:`_vexat_at_fit`); its
#: two presets differ only out of rest, so one row fits both.
RW_MODELS = [
    ("millard", "millard", {}, {}, MuscleParams.cat_soleus()),
    ("aflc1 (γ = 0.15)", "aflc1", {"gamma": 0.15}, {}, MuscleParams.cat_soleus()),
    ("aflc1 (fitted)", "aflc1", {}, {"gamma": (0.0, 3.0)}, MuscleParams.cat_soleus()),
    (
        "aflc2 (fitted)",
        "aflc2",
        {},
        {"gamma": (0.0, 0.8), "slack_shift_ratio": (0.0, 1.6)},
        MuscleParams.cat_soleus(),
    ),
    (
        "hatze (fitted)",
        "hatze",
        {},
        {"k": (2.0, 5.0), "c_eta": (0.1, 100.0), "nu": (1.0, 5.0)},
        MuscleParams.cat_soleus(),
    ),
    ("vexat", "millard", {}, {}, vexat.VexatParams.cat_soleus()),
]


@dataclass
class Experiment:
    """One experiment's output."""

    name: str
    source: str
    rows: list = field(default_factory=list)  # validate.csv rows
    tables: list = field(default_factory=list)  # markdown
    figures: list = field(default_factory=list)  # file names written


def _rmse(predicted, measured) -> float:
    return float(np.sqrt(np.mean((np.asarray(predicted) - np.asarray(measured)) ** 2)))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _trace_panels(t, measured, simulated: dict, color, legend: str):
    """One panel per model of its force traces (T, K) over the measured ones
    (black): the figure and its panels."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(simulated), figsize=(4.2 * len(simulated), 3.4), sharey=True, squeeze=False)
    for ax, (model, sim) in zip(axes[0], simulated.items()):
        for j in range(measured.shape[1]):
            ax.plot(t, measured[:, j], color="k", lw=0.8, alpha=0.6)
            ax.plot(t, sim[:, j], color=color(j), lw=0.8)
        ax.set_title(f"{model} {legend}", fontsize=8)
        ax.set_xlabel("time (s)")
    axes[0, 0].set_ylabel("force (N)")
    return fig, axes[0]


def _save(fig, exp: Experiment, path: Path, title: str) -> None:
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    _pyplot().close(fig)
    exp.figures.append(path.name)


def _rest_tension(model: str, params, coefficients: dict, lmt, activation: float) -> np.ndarray:
    """Active tension (N) of ``model`` at rest at MT lengths ``lmt`` (m) and
    one activation: its total minus its passive force."""
    total = equilibrium(model, lmt, activation, params=params, **coefficients).force
    return (total - fitting.passive_force(model, lmt, params, **coefficients)).numpy()


def _vexat_at_fit(res: fitting.FitResult, params, trials, offset: float) -> fitting.FitResult:
    """``res``, fitted through VEXAT's Hill balance at rest, as VEXAT's: its
    muscle ``params`` with the fitted f_o, and its own rest forces at the
    fitted values. That balance is VEXAT's rest once the low-activation gate
    has closed, and carries less below a ≈ 0.2 (0.4 % at a = 0.1, 13 % at
    0.05: the gate pulls the XE towards zero strain). ``fit("vexat", ...)``
    on the same trials found the same RMSE to the table's digits, at many
    times the cost: its equilibrium is a Newton solve per call, where the
    Hill balance is a few bisections."""
    muscle = params.replace(max_isometric_force=res.values["max_isometric_force"])
    activation = res.values["activation"]
    predicted = [_rest_tension("vexat", muscle, {}, t.mt_length + offset, activation[t.group]) for t in trials]
    errors = [p - t.force for p, t in zip(predicted, trials)]
    return dataclasses.replace(
        res,
        params=muscle,
        predicted=predicted,
        rmse=float(np.sqrt(np.mean(np.concatenate(errors) ** 2))),
        rmse_per_trial=[float(np.sqrt(np.mean(e**2))) for e in errors],
    )


def rack_westbury(out: Path, progress=None, models=None) -> Experiment:
    """Fit ``models`` (rows of :data:`RW_MODELS`, default all) to Rack & Westbury's rate-dependent force-length curves."""
    tick = progress or (lambda label: None)
    models = RW_MODELS if models is None else models
    data = load_digitized("RackWestbury1969_Figure8")
    series = {rate: data[name][np.argsort(data[name][:, 0])] for name, rate in RW_RATES.items()}
    peak_measured = KG * max(float(xy[:, 1].max()) for xy in series.values())
    exp = Experiment("rack-westbury", SOURCES["RackWestbury1969_Figure8"])
    grid = np.linspace(1.5, 6.0, 451)
    fits = {}
    for label, model, fixed, free, params in models:
        l_ref = params.reference_mt_length()
        to_lmt = lambda x: l_ref + 0.01 * (np.asarray(x) - RW_X_REF)  # noqa: E731
        trials = [
            fitting.Trial(to_lmt(xy[:, 0]), KG * xy[:, 1], group=rate, active_only=True, name=f"{rate}/s")
            for rate, xy in series.items()
        ]
        quantities = {
            "activation": (0.0, 1.0),
            "length_offset": (-0.03, 0.03, 0.0),
            "max_isometric_force": (5.0, 100.0, 22.0),
            **free,
        }
        own = isinstance(params, vexat.VexatParams)
        res = fitting.fit(
            model, trials, quantities, params=params.at_rest_hill() if own else params, coefficients=fixed
        )
        tick(f"rack-westbury: {label}")
        act = res.values["activation"]
        offset = res.values["length_offset"]
        if own:
            res = _vexat_at_fit(res, params, trials, offset)
        name = "vexat" if own else model
        curves = {
            rate: _rest_tension(name, res.params, res.coefficients, to_lmt(grid) + offset, act[rate]) for rate in series
        }
        fits[label] = (res, curves)
        for trial, pred, (rate, xy) in zip(trials, res.predicted, series.items()):
            for x, m, p in zip(xy[:, 0], trial.force, pred):
                exp.rows.append((exp.name, label, f"active tension N, {rate}/s, x={x:.3f}", m, p, p - m))
            exp.rows.append((exp.name, label, f"rmse N, {rate}/s", "", _rmse(pred, trial.force), ""))
            exp.rows.append(
                (
                    exp.name,
                    label,
                    f"peak length cm, {rate}/s",
                    float(xy[np.argmax(xy[:, 1]), 0]),
                    float(grid[np.argmax(curves[rate])]),
                    float(grid[np.argmax(curves[rate])] - xy[np.argmax(xy[:, 1]), 0]),
                )
            )
        exp.rows.append((exp.name, label, "rmse N, all", "", res.rmse, ""))
        for name, value in res.values.items():
            for g, v in value.items() if isinstance(value, dict) else [(None, value)]:
                q = name if g is None else f"{name}, {g}/s"
                se = res.standard_errors[name] if g is None else res.standard_errors[name][g]
                exp.rows.append((exp.name, label, f"fitted {q} (se {se:.3g})", "", v, ""))

    rates = list(series)
    head = (
        "| model | RMSE (N) | % of peak | "
        + " | ".join(f"{r}/s" for r in rates)
        + " | coefficients (± SE) | on a bound |"
    )
    lines = [
        f"Rack & Westbury 1969 Fig. 8 (REAL data, cat soleus): active tension vs MT length. RMSE of the FIT, N and "
        f"% of the largest measured tension ({peak_measured:.1f} N); each model fits one activation per rate, a "
        f"length offset (from its muscle's reference length) and f_o. vexat is its own muscle (Herzog & Leonard "
        f"2002's cat soleus, its curves), fitted through the Hill balance on those (VexatParams.at_rest_hill), which "
        f"is its rest above a ≈ 0.2; its errors are of its own rest forces at the fitted values\n",
        head,
        "|---|---|---|" + "---|" * len(rates) + "---|---|",
    ]
    for label, (res, _) in fits.items():
        coeffs = (
            ", ".join(
                f"{k} {res.values[k]:.3g} ± {res.standard_errors[k]:.2g}"
                for k in res.values
                if k not in ("activation", "length_offset", "max_isometric_force")
            )
            or "-"
        )
        lines.append(
            f"| {label} | {res.rmse:.2f} | {100 * res.rmse / peak_measured:.1f} | "
            + " | ".join(f"{e:.2f}" for e in res.rmse_per_trial)
            + f" | {coeffs} | {', '.join(res.on_bound) or '-'} |"
        )
    exp.tables.append("\n".join(lines))

    lines = [
        "Length of peak active tension, cm on the figure's length axis (measured: the highest digitized point; "
        "model: the maximum of the fitted curve on x in [1.5, 6])\n",
        "| rate | measured | " + " | ".join(fits) + " |",
        "|---|---|" + "---|" * len(fits),
    ]
    for rate, xy in series.items():
        measured = f"{xy[np.argmax(xy[:, 1]), 0]:.2f}" + (" (last point)" if np.argmax(xy[:, 1]) == len(xy) - 1 else "")
        cells = [
            f"{grid[np.argmax(c[rate])]:.2f}" + (" (grid end)" if np.argmax(c[rate]) == len(grid) - 1 else "")
            for _, c in fits.values()
        ]
        lines.append(f"| {rate}/s | {measured} | " + " | ".join(cells) + " |")
    exp.tables.append("\n".join(lines))

    lines = [
        "Optimum shift γ (1 − a) per rate, in l_opt, of the AFLC fits: the quantity the data determine when γ and "
        "the activations trade off along a ridge\n",
        "| model | " + " | ".join(f"{r}/s" for r in rates) + " |",
        "|---|" + "---|" * len(rates),
    ]
    for label, (res, _) in fits.items():
        gamma = res.coefficients.get("gamma")
        if gamma is not None and label.startswith("aflc"):
            lines.append(
                f"| {label} | " + " | ".join(f"{gamma * (1 - res.values['activation'][r]):.3f}" for r in rates) + " |"
            )
    exp.tables.append("\n".join(lines))

    lines = [
        "Fitted activation per rate, length offset (mm) and f_o (N), ± SE\n",
        "| model | " + " | ".join(f"a {r}/s" for r in rates) + " | offset (mm) | f_o (N) |",
        "|---|" + "---|" * (len(rates) + 2),
    ]
    for label, (res, _) in fits.items():
        a, se = res.values["activation"], res.standard_errors["activation"]
        lines.append(
            f"| {label} | "
            + " | ".join(f"{a[r]:.3f} ± {se[r]:.2g}" for r in rates)
            + f" | {1e3 * res.values['length_offset']:.1f} ± {1e3 * res.standard_errors['length_offset']:.1f}"
            f" | {res.values['max_isometric_force']:.1f} ± {res.standard_errors['max_isometric_force']:.1f} |"
        )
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
    _save(
        fig,
        exp,
        out / "rack_westbury.png",
        "REAL data: Rack & Westbury 1969 Fig. 8 (cat soleus), points; model fits, lines",
    )
    return exp


#: Curve parameters fitted in the tetanic experiment, with bounds. Bounds keep
#: each curve buildable; a combination a curve refuses is skipped by the fit.
TETANIC_FREE = {
    "active": {
        "active_force_length.min_norm_active_fiber_length": (0.3, 0.6),
        "active_force_length.transition_norm_fiber_length": (0.61, 0.9),
        "active_force_length.max_norm_active_fiber_length": (1.2, 2.4),
        "active_force_length.shallow_ascending_slope": (0.0, 2.0),
    },
    "passive": {
        "passive_force_length.strain_at_one_norm_force": (0.2, 1.5),
        "passive_force_length.stiffness_at_one_norm_force": (1.5, 12.0),
        "passive_force_length.stiffness_at_low_force": (0.01, 0.6),
        "passive_force_length.curviness": (0.0, 1.0),
    },
    "velocity": {
        "force_velocity.concentric_slope_near_vmax": (0.01, 0.99),
        "force_velocity.isometric_slope": (1.1, 15.0),
        "force_velocity.eccentric_slope_near_vmax": (0.01, 0.5),
        "force_velocity.max_eccentric_velocity_force_multiplier": (1.05, 2.0),
        "force_velocity.concentric_curviness": (0.0, 1.0),
        "force_velocity.eccentric_curviness": (0.0, 1.0),
    },
}


#: Held-out tetanic data: compared before and after the refit, not fitted. The
#: Brown et al. papers come from the same laboratory (Brown, Scott & Loeb 1996
#: is the model paper built on Scott, Brown & Loeb's measurements), so this
#: tests the refit on other figures and specimens, not on independent muscles.
TETANIC_HELD_OUT: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "active": [("fig_BrownScottLoeb1996_fig7", ("fl",)), ("BrownChengLoeb1998_Fig2", ("fl0",))],
    "passive": [("BrownChengLoeb1998_Fig2", ("fpe0", "fpe1", "fpe2"))],
    "velocity": [("fig_BrownScottLoeb1996_Fig8", ("fv",)), ("fig_BrownScottLoeb1996_Fig9", ("fv",))],
}


#: The refitted curves on the cat-soleus muscle, written by ``tetanic`` and
#: shipped as ``data/real/`` + this name (:meth:`MuscleParams.cat_soleus_scott1996`).
PRESET_FILE = "cat_soleus_scott1996.json"


def tetanic(out: Path, progress=None) -> Experiment:
    """The cat-soleus preset's curves against tetanic cat-soleus data, and refitted.

    Fitted: Scott, Brown & Loeb 1996 Figs. 3A (active and passive force-length,
    specimens S8-S12) and 4A (force-velocity). Held out (:data:`TETANIC_HELD_OUT`):
    Brown, Scott & Loeb 1996 Figs. 7-9 and Brown, Cheng & Loeb 1998 Fig. 2,
    compared with the curves before and after the refit. The data are
    normalised by the papers: force in F0, fascicle length in L0, velocity in
    L0/s (lengthening positive), so x = velocity / v_max for the force-velocity
    curve (v_max = 4.65 L0/s in the preset). The curves are compared as the
    ``millard`` model uses them (OpenSim's damped variant: active minimum 0,
    flat force-velocity ends). Each curve is refitted alone through
    :func:`aflc_gym.fit.fit`, on a unit rigid-tendon muscle (l_opt = l_s = 1,
    no pennation), so the model force is the curve itself; one start, the
    preset's values. The refitted curves on the preset's muscle are written to
    :data:`PRESET_FILE`.

    Brown, Scott & Loeb 1996 Fig. 3 (the digitization names its series
    ``fpe``; the x label is cut off the image) is read as the series-elastic
    element, force against SE length over L_T0, the SE length at F0: its force
    reaches F0 at x = 1.00, as that normalisation implies, and no passive
    fascicle curve in these data comes near F0 at L0. It is compared with the
    preset's tendon curve at l_T/l_s = x (1 + ε0), ε0 the curve's strain at
    F0, and not refitted: a fit runs through a model, and in an elastic-tendon
    model the tendon force is also the fiber's.
    """
    tick = progress or (lambda label: None)
    fl3 = load_digitized("fig_ScottBrownLoeb1996_fig3")
    fv4 = load_digitized("fig_ScottBrownLoeb1996_fig4")["fv"]
    fitted_on = {
        "active": np.concatenate([v for k, v in fl3.items() if k.startswith("fl")]),
        "passive": np.concatenate([v for k, v in fl3.items() if k.startswith("fp")]),
        "velocity": fv4,
    }
    held_out = {
        key: [(stem, np.concatenate([load_digitized(stem)[n] for n in names])) for stem, names in sources]
        for key, sources in TETANIC_HELD_OUT.items()
    }
    preset = MuscleParams.cat_soleus()
    vmax = preset.max_contraction_velocity
    in_use = get_model("millard").curves_in_use(preset)
    # VEXAT's steady forces are these curves' (at rest, and f_V under steady shortening: tested); its v_max is
    # the preset's, so the force-velocity data read alike.
    vexat_curves = vexat.VexatParams.cat_soleus().at_rest_hill()
    unit = MuscleParams(
        max_isometric_force=1.0,
        optimal_fiber_length=1.0,
        tendon_slack_length=1.0,
        pennation_angle=0.0,
        max_contraction_velocity=vmax,
        minimum_activation=0.0,
        active_force_length=in_use.active_force_length,
        force_velocity=in_use.force_velocity,
        passive_force_length=in_use.passive_force_length,
        tendon_force_length=in_use.tendon_force_length,
    )
    dt = 1e-3
    t = np.arange(3) * dt
    active, passive = fitted_on["active"], fitted_on["passive"]
    cases = {
        "active": (
            "active force-length (F0 vs L0)",
            "active_force_length",
            lambda c, x: c.exact(x)[0].numpy(),
            [fitting.Trial(1.0 + active[:, 0], active[:, 1], activation=1.0, active_only=True)],
        ),
        "passive": (
            "passive force-length (F0 vs L0)",
            "passive_force_length",
            lambda c, x: c.exact(x)[0].numpy(),
            [fitting.Trial(1.0 + passive[:, 0], passive[:, 1], activation=0.0)],
        ),
        # One three-sample ramp per point; the middle sample is at l = l_opt
        # with MT velocity v, where the rigid muscle's force is f_V(v / v_max).
        "velocity": (
            "force-velocity (F/F_iso vs L0/s)",
            "force_velocity",
            lambda c, x: c.exact(x / vmax)[0].numpy(),
            [
                fitting.Trial(
                    2.0 + v * (t - dt), np.full(3, f), activation=1.0, dt=dt, weight=np.array([0.0, 1.0, 0.0])
                )
                for v, f in fv4
            ],
        ),
    }
    exp = Experiment(
        "tetanic",
        SOURCES["fig_ScottBrownLoeb1996_fig3"] + " and 4A (fitted); Brown, Scott & Loeb 1996 "
        "Figs. 3, 7-9 and Brown, Cheng & Loeb 1998 Fig. 2 (held out)",
    )
    short = lambda stem: re.sub(r", [^,]*\d+:\d+-\d+", "", SOURCES[stem])  # noqa: E731 (no journal)

    def compare(key, stem, data, **predicted):
        """Rows of each point and the RMSE, per curve set (``preset=``, ``fitted=``); the RMSEs."""
        errors = {}
        for label, values in predicted.items():
            for (x, y), v in zip(data, values):
                exp.rows.append((exp.name, label, f"{key} {stem} x={x:.4f}", y, float(v), float(v - y)))
            errors[label] = _rmse(values, data[:, 1])
            exp.rows.append((exp.name, label, f"{key} rmse {stem}", "", errors[label], ""))
        return errors

    lines = [
        "Tetanic curves (REAL data, cat soleus): RMSE in F0 of the cat-soleus preset's curves (as the millard model "
        "uses them), of the same curves REFITTED to Scott, Brown & Loeb 1996, and of VEXAT's curves (the reference's, "
        "not fitted here: its steady forces); the other rows are held out of the fit\n",
        "| curve | data | points | RMSE preset | RMSE fitted | RMSE vexat | fitted parameters (± SE) | on a bound |",
        "|---|---|---|---|---|---|---|---|",
    ]
    results = {}
    for key, (label, curve_name, evaluate, trials) in cases.items():
        curve = lambda p, x, name=curve_name, evaluate=evaluate: evaluate(getattr(p, name), x)  # noqa: E731
        res = fitting.fit("millard-rigid", trials, TETANIC_FREE[key], params=unit, restarts=1, max_iterations=25)
        tick(f"tetanic: {key}")
        results[key] = (label, curve, res)
        sources = [("fig_ScottBrownLoeb1996", "Scott, Brown & Loeb 1996 (fitted)", fitted_on[key])]
        sources += [(stem, f"{short(stem)} (held out)", data) for stem, data in held_out[key]]
        for stem, source, data in sources:
            x = data[:, 0]
            err = compare(
                key, stem, data, preset=curve(in_use, x), fitted=curve(res.params, x), vexat=curve(vexat_curves, x)
            )
            fit_cells = "|"
            if source.endswith("(fitted)"):
                for q, v in res.values.items():
                    name = q.split(".")[1]
                    was = getattr(getattr(in_use, curve_name), fitting.CURVE_ALIASES.get(name, name))
                    exp.rows.append((exp.name, "fitted", f"{q} (se {res.standard_errors[q]:.3g})", was, v, v - was))
                fit_cells = (
                    ", ".join(
                        f"{q.split('.')[1]} {v:.3g} ± {res.standard_errors[q]:.2g}" for q, v in res.values.items()
                    )
                    + f" | {', '.join(q.split('.')[1] for q in res.on_bound) or '-'}"
                )
            lines.append(
                f"| {label} | {source} | {len(data)} | {err['preset']:.3f} | {err['fitted']:.3f} | {err['vexat']:.3f} "
                f"| {fit_cells} |"
            )

    tendon_data = load_digitized("fig_BrownScottLoeb1996_fig3")["fpe"]

    def tendon(p, x):
        curve = p.tendon_force_length
        return curve.exact(x * (1.0 + curve.strain_at_one_norm_force))[0].numpy()

    x = tendon_data[:, 0]
    err = compare(
        "tendon", "fig_BrownScottLoeb1996_fig3", tendon_data, preset=tendon(in_use, x), vexat=tendon(vexat_curves, x)
    )
    lines.append(
        f"| tendon force-length (F0 vs L_T/L_T0) | {short('fig_BrownScottLoeb1996_fig3')} (held out) | "
        f"{len(tendon_data)} | {err['preset']:.3f} | not refitted | {err['vexat']:.3f} | | |"
    )
    exp.tables.append("\n".join(lines))

    # The refitted curves on the preset's muscle: MuscleParams.cat_soleus_scott1996() ships this file.
    refit = preset.replace(
        **{cases[key][1]: getattr(res.params, cases[key][1]) for key, (_, _, res) in results.items()}
    )
    refit.save(out / PRESET_FILE)
    exp.figures.append(PRESET_FILE)

    plt = _pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.4))
    markers = ("^", "s", "v")
    for ax, (key, (label, curve, res)) in zip(axes, results.items()):
        everything = np.concatenate([fitted_on[key]] + [d for _, d in held_out[key]])
        lo, hi = everything[:, 0].min(), everything[:, 0].max()
        x = np.linspace(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), 300)
        ax.plot(fitted_on[key][:, 0], fitted_on[key][:, 1], "k.", ms=4, label="Scott et al. 1996 (fitted)")
        for (stem, data), m in zip(held_out[key], markers):
            ax.plot(data[:, 0], data[:, 1], m, mfc="none", ms=4, color="0.45", label=short(stem))
        ax.plot(x, curve(in_use, x), "C0", label="cat-soleus preset")
        ax.plot(x, curve(res.params, x), "C3--", label="refitted")
        ax.plot(x, curve(vexat_curves, x), "C2:", label="vexat")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("L0/s" if key == "velocity" else "fascicle length (L0)", fontsize=8)
        ax.legend(fontsize=6)
    x = np.linspace(tendon_data[:, 0].min() - 0.01, 1.01, 200)
    axes[3].plot(
        tendon_data[:, 0],
        tendon_data[:, 1],
        "^",
        mfc="none",
        ms=4,
        color="0.45",
        label=short("fig_BrownScottLoeb1996_fig3"),
    )
    axes[3].plot(x, tendon(in_use, x), "C0", label="cat-soleus preset")
    axes[3].plot(x, tendon(vexat_curves, x), "C2:", label="vexat")
    axes[3].set_title("series elastic (tendon), held out", fontsize=9)
    axes[3].set_xlabel("SE length / SE length at F0", fontsize=8)
    axes[3].legend(fontsize=6)
    axes[0].set_ylabel("force (F0)")
    _save(
        fig,
        exp,
        out / "tetanic.png",
        "REAL data (cat soleus): Scott, Brown & Loeb 1996 (fitted) and Brown et al. 1996, 1998 "
        "(held out) against the preset's curves and VEXAT's",
    )
    return exp


#: VEXAT (:mod:`aflc_gym.vexat`) as the experiments run it: with its crossbridge and titin
#: parameters the reference's defaults before its fits, and with them fitted through
#: simulation to Kirsch et al. 1994 and Herzog & Leonard 2002 (``aflc-gym fit-vexat``).
VEXAT_VARIANTS = {"vexat": {}, "vexat-fitted": vexat.PRESETS["fitted"]}
#: Models driven with Herzog & Leonard's measured lengths, at their default coefficients:
#: the Hill models and the VEXAT variants.
HL_MODELS = ("millard", "aflc1", "aflc2", *VEXAT_VARIANTS)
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


def _model_and_muscle(label: str) -> tuple[str, MuscleParams | vexat.VexatParams]:
    """The core's model and muscle for an experiment's row: a VEXAT variant
    (:data:`VEXAT_VARIANTS`) is the ``vexat`` model on its preset, a Hill
    model itself on the cat-soleus preset."""
    if label in VEXAT_VARIANTS:
        return "vexat", vexat.VexatParams.cat_soleus(**VEXAT_VARIANTS[label])
    return label, MuscleParams.cat_soleus()


def herzog_leonard(out: Path, progress=None) -> Experiment:
    """History dependence after isokinetic ramps: Herzog & Leonard 1997, Fig. 1A.

    The ten traces (c01-c05: shortening from +4 mm, c06-c10: stretching from
    −4 mm, to 0 mm at several speeds, then held) are put on a 1 ms grid
    (:func:`_on_grid`); the length traces are the digitized corner points,
    joined by straight lines as in the figure. 0 mm is taken as each muscle's
    reference MT length plus an offset, and activation 1 (tetanic nerve
    stimulation) at the holds; f_o and the offset are fitted to the three
    isometric forces at −4, 0 (the dashed line, c11) and +4 mm. Then, as the
    AFLC paper's protocol does, each trace's activation is inverted from its
    own isometric hold just before the ramp (mean force over 1.3-1.5 s), and
    each model is driven from 1.0 s with the measured length, VEXAT on its
    own muscle (:func:`_model_and_muscle`; its crossbridge and titin
    parameters are its presets', not fitted to any of these data), through
    the same calls. Reported: RMSE
    during the ramp and during the hold after it, and the force left at the
    end relative to the isometric force at 0 mm (force depression after
    shortening, enhancement after stretching), measured beside predicted.
    """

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
    # The three isometric forces: each hold's mean at +-4 mm, the dashed line at 0 mm.
    iso = [(4e-3, force[hold][:, :5].mean()), (-4e-3, force[hold][:, 5:].mean()), (0.0, iso_force)]
    exp = Experiment("herzog-leonard", SOURCES["fig_HerzogLeonard1997Fig1A_forces"])
    predicted = {}
    for model in HL_MODELS:
        name, muscle = _model_and_muscle(model)
        l_ref = muscle.reference_mt_length()
        static = fitting.fit(
            name,
            [fitting.Trial(l_ref + np.array([d for d, _ in iso]), np.array([f for _, f in iso]), activation=1.0)],
            {"max_isometric_force": (5.0, 200.0, 40.0), "length_offset": (-0.02, 0.02, 0.0)},
            params=muscle,
        )
        p, offset = static.params, static.values["length_offset"]
        lmt = l_ref + offset + disp
        act = inverse_activation(name, force[hold].mean(0), lmt[hold].mean(0), p).numpy().clip(0, 1)
        sim = simulate(name, lmt, np.tile(act, (len(t), 1)), dt=HL_DT, params=p).force.detach().numpy()
        iso_model = equilibrium(name, l_ref + offset, act, params=p).force.numpy()
        fitted = (static.values["max_isometric_force"], offset, static.rmse)
        predicted[model] = (sim, iso_model, fitted, act)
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
            e_ramp = _rmse(sim[ramp, j], force[ramp, j])
            e_after = _rmse(sim[after, j], force[after, j])
            left_model = float(sim[end, j].mean() - iso_model[j])
            cells.append((model, e_ramp, e_after, left_model))
            exp.rows += [
                (exp.name, model, f"rmse N during ramp, {n}", "", e_ramp, ""),
                (exp.name, model, f"rmse N during hold after ramp, {n}", "", e_after, ""),
                (exp.name, model, f"force left vs isometric N, {n}", left, left_model, left_model - left),
            ]
        rows.append((n, kind, speed, left, cells))

    lines = [
        "Herzog & Leonard 1997 Fig. 1A (REAL data, cat soleus): each model driven with the measured length, "
        "activation inverted from each trace's isometric hold; RMSE (N) during the ramp / the hold after it, and "
        f"the force left at {HL_END - 0.05:.2f}-{HL_END:.2f} s minus the isometric force at 0 mm ({iso_force:.1f} N "
        "measured; each model's own)\n",
        "| trace | ramp | speed (mm/s) | force left, measured (N) | "
        + " | ".join(f"{m}: RMSE ramp / hold, left (N)" for m in HL_MODELS)
        + " |",
        "|---|---|---|---|" + "---|" * len(HL_MODELS),
    ]
    for n, kind, speed, left, cells in rows:
        lines.append(
            f"| {n} | {kind} | {speed:.1f} | {left:+.1f} | "
            + " | ".join(f"{a:.1f} / {b:.1f}, {c:+.1f}" for _, a, b, c in cells)
            + " |"
        )
    lines.append(
        "\nFitted to the three isometric forces (activation 1): "
        + "; ".join(
            f"{m}: f_o {fo:.1f} N, offset {1e3 * offset:.1f} mm, "
            f"RMSE {rmse:.2f} N, activations inverted from the holds {a.min():.3f}-{a.max():.3f}"
            for m, (_, _, (fo, offset, rmse), a) in predicted.items()
        )
        + ". vexat's crossbridge and titin parameters are the reference's defaults before its fits; "
        "vexat-fitted's are fitted to Kirsch et al. 1994 and Herzog & Leonard 2002 (aflc-gym fit-vexat)."
    )
    exp.tables.append("\n".join(lines))

    fig, axes = _trace_panels(
        t,
        force,
        {model: sim for model, (sim, *_) in predicted.items()},
        lambda j: "C0" if j < 5 else "C3",
        "(blue: shortening, red: stretching; black: measured)",
    )
    for ax in axes:
        ax.axhline(iso_force, color="k", ls="--", lw=0.6)
    _save(
        fig,
        exp,
        out / "herzog_leonard.png",
        "REAL data: Herzog & Leonard 1997 Fig. 1A (cat soleus) and models driven by its lengths",
    )
    return exp


#: Herzog & Leonard 2002, Fig. 7B: the recording, its trials (force column, stretch in mm; 0: the
#: isometric references at the short and the long length, None: the passive stretch), the models,
#: the time step of the simulations, and the deactivation time the windows count back from
#: (VEXAT-NOTES §4.2).
HL2_FILE = "dataHerzogLeonard2002Figure7B"
HL2_TRIALS = {"F51": 0, "F52": 0, "F53": 3, "F55": 6, "F57": 9, "F58": None}
HL2_MODELS = HL_MODELS
#: 2 ms: at 1 ms the table is the same to its printed digits, in twice the time.
HL2_DT = 2e-3
HL2_DEACTIVATION = 8.60
#: The reference's fibre length at 0 mm, at rest and unstimulated (l_opt).
HL2_FIBER_AT_ZERO = 0.9607
#: First-order activation time constants (s) of the reference's cat soleus.
HL2_TAU = (0.113, 0.142)


def _hl2_ramps(t: np.ndarray, t_data: np.ndarray, columns: dict) -> dict[str, np.ndarray]:
    """Each trial's length (mm) on ``t`` as a clean ramp, from the recorded lengths
    (sampled at ``t_data``): the held lengths before and after (means over 0-2 s
    and 4-8 s), joined at the measured speed (between 5 % and 95 % of the
    change); the isometric trials held at 0 and 9 mm."""
    lengths = {"F51": np.zeros_like(t), "F52": np.full_like(t, 9.0)}
    for name in ("F53", "F55", "F57", "F58"):
        length = columns["L" + name[1:]]
        before, after = length[t_data < 2.0].mean(), length[(t_data > 4.0) & (t_data < 8.0)].mean()
        change = after - before
        t5 = t_data[np.argmax(length > before + 0.05 * change)]
        t95 = t_data[np.argmax(length > before + 0.95 * change)]
        speed = 0.9 * change / (t95 - t5)
        start = t5 - 0.05 * change / speed
        # Held lengths as the trial's nominal ones (0, 3 or 6 mm, then 9 mm), at the measured times.
        low, high = 9.0 - round(change), 9.0
        lengths[name] = low + np.clip((t - start) * speed, 0.0, high - low)
    return lengths


def _hl2_drive(t: np.ndarray, isometric_long: np.ndarray) -> np.ndarray:
    """Activation on ``t``: the excitation is 1 between the stimulation's start and end,
    taken from the isometric trace at the long length (its force 5 % of the way up from
    rest, and 5 % of the way down from its plateau), through first-order activation
    dynamics with :data:`HL2_TAU` (OpenSim's form, as the reference's)."""
    rest, plateau = isometric_long[t < 0.9].mean(), isometric_long[(t > 2.0) & (t < 8.0)].mean()
    on = t[np.argmax(isometric_long > rest + 0.05 * (plateau - rest))]
    off = t[np.argmax((t > 4.0) & (isometric_long < plateau - 0.05 * (plateau - rest)))]
    excitation = torch.as_tensor(((t >= on) & (t < off)).astype(np.float64))[:, None]
    p = MuscleParams.cat_soleus(
        activation_time_constant=HL2_TAU[0], deactivation_time_constant=HL2_TAU[1], minimum_activation=1e-4
    )
    m = muscle_tensors(p, get_model("millard"), torch.float64, "cpu")
    return activation_of(excitation, float(t[1] - t[0]), m)[:, 0].numpy()


def _hl2_path(p, displacement: np.ndarray) -> torch.Tensor:
    """Path lengths (m) of a model's parameters ``p`` for displacements (m) from 0 mm, where
    the fibre is at :data:`HL2_FIBER_AT_ZERO` and the tendon slack (no passive force there)."""
    along = np.sqrt(HL2_FIBER_AT_ZERO**2 - np.sin(p.pennation_angle) ** 2)
    return torch.as_tensor(p.optimal_fiber_length * along + p.tendon_slack_length + displacement)


def herzog_leonard_2002(out: Path, progress=None) -> Experiment:
    """Force enhancement after active stretch: Herzog & Leonard 2002, Fig. 7B (recordings).

    Three active stretches at 9 mm/s, of 3, 6 and 9 mm, all ending at +9 mm,
    against the isometric force at +9 mm; and a passive stretch. Each model,
    with its default parameters (no fit: VEXAT's crossbridge and titin
    parameters are the reference's defaults before its fits; but
    ``vexat-fitted``, whose titin-actin bond is fitted to the 9 mm stretch
    and its crossbridges to Kirsch et al. 1994,
    :mod:`~aflc_gym.harness.vexat_fit`), starts at
    rest and unstimulated with its fibre at 0.9607 l_opt at 0 mm (the
    reference's choice), is driven by the trials' lengths as clean ramps
    (:func:`_hl2_ramps`) and by one activation from the recorded
    stimulation times (:func:`_hl2_drive`). Reported as in VEXAT-NOTES §4.2:
    residual force enhancement (mean force 0.75-0.25 s before deactivation,
    8.60 s, minus the isometric trial's), passive force enhancement (mean
    over the last second, minus the isometric trial's) and peak force;
    measured beside predicted.
    """
    tick = progress or (lambda label: None)
    t_data, columns = load_recording(HL2_FILE)
    t = np.arange(round(t_data[-1] / HL2_DT) + 1) * HL2_DT
    force = {name: np.interp(t, t_data, columns[name]) for name in HL2_TRIALS}
    lengths = _hl2_ramps(t, t_data, columns)
    act = _hl2_drive(t, force["F52"])
    names = list(HL2_TRIALS)
    drive = np.stack([np.zeros_like(t) if HL2_TRIALS[n] is None else act for n in names], 1)
    disp = np.stack([lengths[n] for n in names], 1) * 1e-3  # m
    rfe_window = (t >= HL2_DEACTIVATION - 0.75) & (t <= HL2_DEACTIVATION - 0.25)
    pfe_window = t >= t[-1] - 1.0

    def measures(traces: dict) -> dict:
        iso = traces["F52"]
        return {
            n: (
                float(traces[n][rfe_window].mean() - iso[rfe_window].mean()),
                float(traces[n][pfe_window].mean() - iso[pfe_window].mean()),
                float(traces[n].max()),
            )
            for n in ("F53", "F55", "F57")
        }

    measured = measures(force)
    exp = Experiment("herzog-leonard-2002", SOURCES[HL2_FILE])
    predicted = {}
    for model in HL2_MODELS:
        name, muscle = _model_and_muscle(model)
        sim = simulate(name, _hl2_path(muscle, disp), torch.as_tensor(drive), dt=HL2_DT, params=muscle)
        traces = dict(zip(names, sim.force.detach().numpy().T))
        predicted[model] = (traces, measures(traces))
        tick(f"herzog-leonard-2002: {model}")

    for n, mm in ((n, HL2_TRIALS[n]) for n in ("F53", "F55", "F57")):
        for model, (_, values) in predicted.items():
            for quantity, m_value, p_value in zip(
                ("residual force enhancement N", "passive force enhancement N", "peak force N"), measured[n], values[n]
            ):
                exp.rows.append((exp.name, model, f"{quantity}, {mm} mm stretch", m_value, p_value, p_value - m_value))
    lines = [
        "Herzog & Leonard 2002 Fig. 7B (REAL recordings, cat soleus): active stretches at 9 mm/s ending at +9 mm; "
        "residual force enhancement (RFE: force 0.75-0.25 s before deactivation minus the isometric trial's at "
        "+9 mm), passive force enhancement (PFE: the last second, minus the isometric trial's) and peak force, N. "
        "Every model with its default parameters, not fitted to these data (vexat's crossbridge and titin "
        "parameters are the reference's defaults before its fits), but vexat-fitted: its titin-actin bond is "
        "FITTED to the 9 mm stretch (and its crossbridges to Kirsch et al. 1994; aflc-gym fit-vexat), so its "
        "9 mm row is a fit\n",
        "| stretch | measured: RFE / PFE / peak | " + " | ".join(f"{m}: RFE / PFE / peak" for m in HL2_MODELS) + " |",
        "|---|---|" + "---|" * len(HL2_MODELS),
    ]
    for n in ("F53", "F55", "F57"):
        cells = [measured[n]] + [predicted[m][1][n] for m in HL2_MODELS]
        lines.append(
            f"| {HL2_TRIALS[n]} mm | " + " | ".join(f"{a:+.2f} / {b:+.2f} / {c:.1f}" for a, b, c in cells) + " |"
        )
    exp.tables.append("\n".join(lines))

    fig, _ = _trace_panels(
        t,
        np.stack([force[n] for n in names], 1),
        {model: np.stack([traces[n] for n in names], 1) for model, (traces, _) in predicted.items()},
        lambda j: f"C{j}",
        "(colours) and measured (black)",
    )
    _save(
        fig,
        exp,
        out / "herzog_leonard_2002.png",
        "REAL recordings: Herzog & Leonard 2002 Fig. 7B (cat soleus) and models with default parameters",
    )
    return exp


#: Kirsch, Boskov & Rymer 1994: perturbation amplitude (m), bandwidths (Hz), trial and analysis.
KBR_AMPLITUDE = 1.6e-3
KBR_BANDWIDTHS = (15.0, 90.0)
KBR_DT = 1e-3  # s
KBR_SECONDS = 4.0
KBR_SKIP = 0.5  # s of start transient left out of the spectra
KBR_SEGMENT = 512  # samples per Welch segment (1.95 Hz resolution)
KBR_FIT_FROM = 3.0  # Hz: the paper's lower frequency limit for its fits (Fig. 3, dashed line)
#: Tonic forces (N) of the simulated trials, covering Fig. 12's soleus range.
KBR_TONIC_N = (1.0, 2.5, 4.0, 5.5, 7.0, 8.5, 10.0, 11.5)
KBR_MODELS = HL_MODELS


def _band_limited(rng, n: int, cutoff_hz: float, dt: float) -> np.ndarray:
    """Gaussian noise low-passed at ``cutoff_hz`` (zeroed FFT bins), scaled to a peak of 1."""
    spectrum = np.fft.rfft(rng.standard_normal(n))
    spectrum[np.fft.rfftfreq(n, dt) > cutoff_hz] = 0.0
    x = np.fft.irfft(spectrum, n)
    return x / np.abs(x).max()


def _welch(x: np.ndarray, y: np.ndarray, dt: float, segment: int):
    """Frequencies (Hz), H = S_xy / S_xx and coherence² of columns of x -> y
    (Hann-windowed segments, 50 % overlap, means removed)."""
    window = np.hanning(segment)[:, None]
    starts = range(0, len(x) - segment + 1, segment // 2)
    sxx: np.ndarray | float = 0.0
    syy: np.ndarray | float = 0.0
    sxy: np.ndarray | float = 0.0
    for s0 in starts:
        xs, ys = x[s0 : s0 + segment], y[s0 : s0 + segment]
        fx = np.fft.rfft((xs - xs.mean(0)) * window, axis=0)
        fy = np.fft.rfft((ys - ys.mean(0)) * window, axis=0)
        sxx, syy, sxy = sxx + np.abs(fx) ** 2, syy + np.abs(fy) ** 2, sxy + np.conj(fx) * fy
    return np.fft.rfftfreq(segment, dt), sxy / sxx, np.abs(sxy) ** 2 / (sxx * syy)


def _kirsch_shapes(n: int) -> dict[float, np.ndarray]:
    """The perturbations' shapes (peak 1) of ``n`` samples, per bandwidth (fixed seed)."""
    rng = np.random.default_rng(1994)
    return {bw: _band_limited(rng, n, bw, KBR_DT) for bw in KBR_BANDWIDTHS}


def _spring_damper(freq: np.ndarray, H: np.ndarray, bandwidth: float) -> tuple[float, float]:
    """K (N/mm) and B (N s/mm) of K + jωB fitted by least squares to the response ``H``
    (N/mm, at ``freq``, Hz) from :data:`KBR_FIT_FROM` to ``bandwidth``."""
    band = (freq >= KBR_FIT_FROM) & (freq <= bandwidth)
    w = 2 * np.pi * freq[band]
    return float(H[band].real.mean()), float((w * H[band].imag).sum() / (w * w).sum())


def kirsch(out: Path, progress=None) -> Experiment:
    """Stiffness and damping under stochastic length perturbations: Kirsch, Boskov & Rymer 1994, Figs. 3 and 12.

    As in the paper, the MT length is perturbed by band-limited random
    displacements of ±1.6 mm peak with 15 Hz and 90 Hz bandwidth (Gaussian
    noise, FFT low-passed, scaled to the peak; fixed seeds) around the preset's
    reference length. The activation of each trial is constant, inverted (static
    equilibrium) so that the tonic force takes the values of
    :data:`KBR_TONIC_N`, which span Fig. 12's soleus range; all tonic levels and
    both bandwidths run as one batch per model (preset muscle, f_o = 22 N).
    The frequency response force/length (N/mm), its phase and coherence² come
    from Welch cross- and auto-spectra; a spring-damper K + jωB is fitted by
    linear least squares to the complex response from 3 Hz (the paper's lower
    limit) to the bandwidth. Compared: gain and phase with Fig. 3 (the paper's
    trial's tonic force is not given, so each model is shown at the level whose
    gain matches Fig. 3 best, a choice among the simulated levels), and K and B
    against tonic force with Fig. 12's soleus points (the 90 Hz trials).
    VEXAT (:data:`KBR_MODELS`) runs the same perturbations around its own
    muscle's reference length (the fibre at l_opt, the tendon at 1.03 l_s),
    its activations inverted the same way, through the same calls (:func:`_model_and_muscle`).
    """

    tick = progress or (lambda label: None)
    gain = load_digitized("fig_KirschBoskovRymer1994_Fig3_gain")
    phase = load_digitized("fig_KirschBoskovRymer1994_Fig3_phase")
    coherence = load_digitized("fig_KirschBoskovRymer1994_Fig3_coherence")
    # Curve1 runs to 98 Hz (the 90 Hz bandwidth), Curve2 to 22 Hz (15 Hz); in
    # Fig. 12 Curve1 reaches 11.5 N, the soleus (open squares), Curve2 is MG.
    measured = {
        90.0: (gain["Curve1"], phase["Curve1"], coherence["Curve1"]),
        15.0: (gain["Curve2"], phase["Curve2"], coherence["Curve2"]),
    }
    k12 = load_digitized("fig_KirschBoskovRymer1994_Fig12_K")["Curve1"]
    b12 = load_digitized("fig_KirschBoskovRymer1994_Fig12_D")["Curve1"]
    n = round(KBR_SECONDS / KBR_DT) + 1
    shapes = _kirsch_shapes(n)
    levels = np.array(KBR_TONIC_N)
    columns = [(bw, f) for bw in KBR_BANDWIDTHS for f in levels]
    disp = np.stack([KBR_AMPLITUDE * shapes[bw] for bw, _ in columns], 1)  # (T, C) m
    keep = slice(round(KBR_SKIP / KBR_DT), None)
    exp = Experiment("kirsch", SOURCES["fig_KirschBoskovRymer1994_Fig3_gain"] + " and Fig. 12")
    results = {}
    tonic = np.array([f for _, f in columns])
    for model in KBR_MODELS:
        name, muscle = _model_and_muscle(model)
        l_ref = muscle.reference_mt_length()
        act = inverse_activation(name, tonic, np.full(len(columns), l_ref), muscle).numpy()
        force = simulate(name, l_ref + disp, np.tile(act, (n, 1)), dt=KBR_DT, params=muscle).force.detach().numpy()
        freq, H, coh = _welch(1e3 * disp[keep], force[keep], KBR_DT, KBR_SEGMENT)  # H in N/mm
        fits = [_spring_damper(freq, H[:, c], bw) for c, (bw, _) in enumerate(columns)]
        results[model] = (freq, H, coh, fits, force[keep].mean(0))
        tick(f"kirsch: {model}")

    def fig3_error(freq, H, c, bw):
        g, p, _ = measured[bw]
        gm = np.interp(g[:, 0], freq, np.abs(H[:, c]))
        pm = np.interp(p[:, 0], freq, np.degrees(np.angle(H[:, c])))
        return _rmse(gm, g[:, 1]), _rmse(pm, p[:, 1])

    k12, b12 = k12[np.argsort(k12[:, 0])], b12[np.argsort(b12[:, 0])]
    lines = [
        "Kirsch, Boskov & Rymer 1994 (REAL data, cat soleus): ±1.6 mm stochastic length perturbations. Fig. 3: RMSE of "
        "gain (N/mm) and phase (deg) against the paper's curves, each model at its best-matching tonic level; Fig. 12: "
        "spring-damper K (N/mm) and B (N s/mm) fitted from 3 Hz to the bandwidth, 90 Hz trials, beside the soleus "
        "points (interpolated in force)\n",
        "| model | Fig. 3, 15 Hz: tonic N, gain RMSE, phase RMSE, mean coherence² (data) | Fig. 3, 90 Hz: same | "
        "K (data) at the lowest / middle / highest tonic force | B (data), same forces |",
        "|---|---|---|---|---|",
    ]
    for model, (freq, H, coh, fits, tonic) in results.items():
        cells = []
        for bw in KBR_BANDWIDTHS:
            cols = [c for c, (b, _) in enumerate(columns) if b == bw]
            errs = {c: fig3_error(freq, H, c, bw) for c in cols}
            best = min(errs, key=lambda c: errs[c][0])
            # Mean coherence² over the fit band, 3 Hz to the bandwidth, model beside Fig. 3.
            band = (freq >= KBR_FIT_FROM) & (freq <= bw)
            cd = measured[bw][2]
            coh_data = float(cd[(cd[:, 0] >= KBR_FIT_FROM) & (cd[:, 0] <= bw), 1].mean())
            coh_model = float(coh[band, best].mean())
            exp.rows.append(
                (
                    exp.name,
                    model,
                    f"fig3 {bw:g} Hz mean coherence2 3 Hz-bandwidth, tonic {tonic[best]:.2f} N",
                    coh_data,
                    coh_model,
                    coh_model - coh_data,
                )
            )
            cells.append(
                f"{tonic[best]:.1f}, {errs[best][0]:.2f}, {errs[best][1]:.1f}, {coh_model:.3f} ({coh_data:.3f})"
            )
            for c in cols:
                exp.rows.append(
                    (exp.name, model, f"fig3 {bw:g} Hz gain rmse N/mm, tonic {tonic[c]:.2f} N", "", errs[c][0], "")
                )
                exp.rows.append(
                    (exp.name, model, f"fig3 {bw:g} Hz phase rmse deg, tonic {tonic[c]:.2f} N", "", errs[c][1], "")
                )
        cols90 = [c for c, (b, _) in enumerate(columns) if b == 90.0]
        ks, bs = [], []
        for c in cols90:
            k_data = float(np.interp(tonic[c], k12[:, 0], k12[:, 1]))
            b_data = float(np.interp(tonic[c], b12[:, 0], b12[:, 1]))
            exp.rows.append(
                (exp.name, model, f"K N/mm at tonic {tonic[c]:.2f} N", k_data, fits[c][0], fits[c][0] - k_data)
            )
            exp.rows.append(
                (exp.name, model, f"B N s/mm at tonic {tonic[c]:.2f} N", b_data, fits[c][1], fits[c][1] - b_data)
            )
            ks.append(f"{tonic[c]:.1f} N: {fits[c][0]:.2f} ({k_data:.2f})")
            bs.append(f"{fits[c][1]:.4f} ({b_data:.4f})")
        pick = [0, len(cols90) // 2, len(cols90) - 1]
        lines.append(
            f"| {model} | {cells[0]} | {cells[1]} | "
            + " / ".join(ks[i] for i in pick)
            + " | "
            + " / ".join(bs[i] for i in pick)
            + " |"
        )
    peak = {bw: float(np.abs(np.diff(KBR_AMPLITUDE * x)).max() / KBR_DT) for bw, x in shapes.items()}
    preset = MuscleParams.cat_soleus()
    vmax = preset.max_contraction_velocity * preset.optimal_fiber_length
    lines.append(
        "\nThe tonic force is each trial's mean force under the perturbation (the activations were set for static "
        f"forces of {KBR_TONIC_N[0]:g}-{KBR_TONIC_N[-1]:g} N). Peak MT velocity of the perturbations: "
        + ", ".join(f"{bw:g} Hz: {1e3 * v:.0f} mm/s ({v / vmax:.1f} v_max l_opt)" for bw, v in peak.items())
    )
    exp.tables.append("\n".join(lines))

    plt = _pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.4))
    shown = next(iter(results))  # the gain and phase panels: the first model's
    freq, H, coh, fits, tonic = results[shown]
    for bw, style in ((15.0, "C1"), (90.0, "C0")):
        g, p, _ = measured[bw]
        axes[0].plot(g[:, 0], g[:, 1], "k.", ms=3)
        axes[1].plot(p[:, 0], p[:, 1], "k.", ms=3)
        for c, (b, _) in enumerate(columns):
            if b == bw:
                band = freq <= bw
                axes[0].plot(freq[band], np.abs(H[band, c]), style, lw=0.6, alpha=0.7)
                axes[1].plot(freq[band], np.degrees(np.angle(H[band, c])), style, lw=0.6, alpha=0.7)
    axes[0].set(title=f"gain ({shown}; black: Fig. 3)", xlabel="Hz", ylabel="N/mm")
    axes[1].set(title="phase (orange 15 Hz, blue 90 Hz)", xlabel="Hz", ylabel="deg")
    axes[2].plot(k12[:, 0], k12[:, 1], "ks", ms=3, mfc="none", label="soleus (Fig. 12)")
    axes[3].plot(b12[:, 0], b12[:, 1], "ks", ms=3, mfc="none")
    for model, (_, _, _, fits, tonic) in results.items():
        cols90 = [c for c, (b, _) in enumerate(columns) if b == 90.0]
        axes[2].plot(tonic[cols90], [fits[c][0] for c in cols90], "o-", ms=3, label=model)
        axes[3].plot(tonic[cols90], [fits[c][1] for c in cols90], "o-", ms=3)
    axes[2].set(title="stiffness K", xlabel="tonic force (N)", ylabel="N/mm")
    axes[3].set(title="damping B", xlabel="tonic force (N)", ylabel="N s/mm")
    axes[2].legend(fontsize=7)
    _save(
        fig,
        exp,
        out / "kirsch.png",
        "REAL data: Kirsch, Boskov & Rymer 1994 Figs. 3, 12 (cat soleus) and models under the same perturbations",
    )
    return exp


EXPERIMENTS = {
    "rack-westbury": rack_westbury,
    "tetanic": tetanic,
    "herzog-leonard": herzog_leonard,
    "kirsch": kirsch,
    "herzog-leonard-2002": herzog_leonard_2002,
}
#: Fits each experiment runs (for the progress bar).
FITS = {
    "rack-westbury": len(RW_MODELS),
    "tetanic": len(TETANIC_FREE),
    "herzog-leonard": len(HL_MODELS),
    "kirsch": len(KBR_MODELS),
    "herzog-leonard-2002": len(HL2_MODELS),
}


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="aflc-gym validate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("results/validate"),
        help="folder for validate.csv and the figures (default: results/validate)",
    )
    ap.add_argument(
        "--experiments",
        nargs="+",
        choices=list(EXPERIMENTS),
        default=list(EXPERIMENTS),
        help="experiments to run (default: all)",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="keep the experiments an earlier run in --out finished (experiments/NAME.json), run the rest",
    )
    args = ap.parse_args(argv)
    out = writable_dir(args.out)
    start = time.perf_counter()
    kept = out / "experiments"
    results = {}
    if args.resume:
        for name in args.experiments:
            if (kept / f"{name}.json").is_file():
                results[name] = Experiment(**json.loads((kept / f"{name}.json").read_text()))
        if results:
            print(f"--resume: kept {', '.join(results)} from {kept}")
    todo = [name for name in args.experiments if name not in results]
    with tqdm(total=sum(FITS[name] for name in todo), desc="validate", unit="fit") as bar:

        def done(label):
            bar.set_postfix_str(label)
            bar.update(1)

        for name in todo:
            try:
                results[name] = EXPERIMENTS[name](out, progress=done)
            except KeyboardInterrupt:
                raise SystemExit(
                    f"\ninterrupted: {len(results)} finished experiment(s) kept in {kept}; "
                    f"run again with --resume to run the rest"
                ) from None
            # Each finished experiment is kept, so an interrupted run loses only the one it was in.
            with written_beside(kept / f"{name}.json") as tmp:
                Path(tmp).write_text(json.dumps(dataclasses.asdict(results[name]), default=float))
    results = [results[name] for name in args.experiments]
    with written_beside(out / "validate.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["experiment", "model", "quantity", "measured", "predicted", "error"])
        for exp in results:
            w.writerows(
                [(e, m, q, *(f"{v:.6g}" if isinstance(v, float) else v for v in rest)) for e, m, q, *rest in exp.rows]
            )
    print("\nREAL data: digitized from published figures (data/real/PROVENANCE.md). Values are fits to these data.\n")
    for exp in results:
        print(f"## {exp.name}: {exp.source}\n")
        for table in exp.tables:
            print(table + "\n")
    tables = {
        exp.name if i == 0 else f"{exp.name}-{i + 1}": table for exp in results for i, table in enumerate(exp.tables)
    }
    write_run(out, "aflc-gym validate", argv, tables)
    figures = ", ".join(f for exp in results for f in exp.figures)
    print(f"wrote validate.csv, {figures}, tables/*.md and run.json to {out} in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
