"""The benchmark pipeline: activation from the isometric trials, batched forward runs, RMSE, γ sweep.

As in the paper, activation is computed from each isometric trial with the
static (ṽ = 0) equilibrium of the ``millard`` model, then drives ``millard``,
``aflc1`` and ``aflc2`` on the moving trials with the same stimulation. As a
second variant, which answers the paper's own stated limitation, each model's
activation is inverted with that model itself ("own").

RMSE is in percent of f_o (the paper's normalisation did not survive
extraction; f_o is this project's choice) and, for comparison, in percent of
the trial's peak measured force.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from ...params import MuscleParams
from ...simulation import inverse_activation, simulate
from .dataset import DataError, Recording

MODELS = ("millard", "aflc1", "aflc2")
GAMMAS = np.round(np.arange(0.0, 0.5001, 0.01), 2)
#: Paper's bounds on RMSE (%), by displacement (Sect. 3).
PAPER_BOUNDS = {
    1.0: {"millard": 3.35, "aflc1": 2.47, "aflc2": 2.82},
    8.0: {"millard": 16.59, "aflc1": 13.98, "aflc2": 13.81},
}
PAPER_AFLC2_OVER_AFLC1 = 17.0


def rmse_percent(simulated, measured, scale) -> np.ndarray:
    """100 · sqrt(mean((simulated − measured)²)) / scale over time (axis 0)."""
    return 100.0 * np.sqrt(np.mean((np.asarray(simulated) - np.asarray(measured)) ** 2, axis=0)) / scale


@dataclass
class Results:
    rmse: list  # rows: displacement_mm, stimulation, rate_hz, model, activation_from, rmse_percent, rmse_percent_peak
    timing: list  # rows: model, seconds, trials
    gamma_sweep: list  # rows: gamma, model, mean_rmse_percent
    traces: dict  # (activation_from, model) -> (T, trials) simulated force
    moving: list  # the moving recordings, in column order
    activation: dict  # activation_from model -> (T, trials)


def pair_trials(recordings: list[Recording]) -> tuple[list[Recording], list[Recording]]:
    """(isometric, moving): each moving trial with the isometric trial of its stimulation."""
    iso = {(r.stimulation, r.rate_hz): r for r in recordings if r.displacement_mm == 0}
    moving = [r for r in recordings if r.displacement_mm != 0]
    if not moving:
        raise DataError("the data set has no moving (displacement > 0) trials")
    pairs = []
    for r in moving:
        key = (r.stimulation, r.rate_hz)
        if key not in iso:
            raise DataError(
                f"{r.name}: no isometric (0 mm) trial with {r.stimulation} stimulation at {r.rate_hz:g} Hz to invert"
            )
        i = iso[key]
        if len(i.time) != len(r.time) or abs(i.dt - r.dt) > 1e-9:
            raise DataError(
                f"{r.name}: {len(r.time)} samples every {r.dt:g} s, but its isometric trial {i.name} has "
                f"{len(i.time)} every {i.dt:g} s; they must match sample for sample"
            )
        pairs.append(i)
    return pairs, moving


def run(recordings: list[Recording], params: MuscleParams, progress=None) -> Results:
    """The whole benchmark on loaded recordings. ``progress(label)`` is called per stage."""
    tick = progress or (lambda label: None)
    iso, moving = pair_trials(recordings)
    dt = moving[0].dt
    lmt = np.stack([r.mt_length for r in moving], 1)
    measured = np.stack([r.force for r in moving], 1)
    iso_force = np.stack([r.force for r in iso], 1)
    iso_lmt = np.stack([r.mt_length for r in iso], 1)
    fo = float(params.max_isometric_force)
    peak = measured.max(0)

    tick("inverse activation")
    activation = {m: inverse_activation(m, iso_force, iso_lmt, params).numpy() for m in MODELS}

    for model in MODELS:  # build curve tables outside the timed runs
        simulate(model, lmt[:2], activation["millard"][:2], dt=dt, params=params)
    rmse: list = []
    timing: list = []
    traces: dict = {}
    for source in ("millard", "own"):
        for model in MODELS:
            if source == "own" and model == "millard":
                traces[(source, model)] = traces[("millard", model)]
            else:
                tick(f"forward {model}, activation from {'millard' if source == 'millard' else model}")
                act = activation["millard" if source == "millard" else model]
                with torch.no_grad():
                    start = time.perf_counter()
                    force = simulate(model, lmt, act, dt=dt, params=params).force.numpy()
                    seconds = time.perf_counter() - start
                traces[(source, model)] = force
                if source == "millard":
                    timing.append((model, seconds, len(moving)))
            errors = rmse_percent(traces[(source, model)], measured, fo)
            errors_peak = rmse_percent(traces[(source, model)], measured, peak)
            for r, e, ep in zip(moving, errors, errors_peak):
                rmse.append(
                    (
                        r.displacement_mm,
                        r.stimulation,
                        r.rate_hz,
                        model,
                        source if source == "millard" else "own",
                        e,
                        ep,
                    )
                )

    sweep = []
    n, g = len(moving), len(GAMMAS)
    tiled_lmt, tiled_act = np.tile(lmt, (1, g)), np.tile(activation["millard"], (1, g))
    gammas = torch.tensor(np.repeat(GAMMAS, n), dtype=torch.float64)
    for model in ("aflc1", "aflc2"):
        tick(f"gamma sweep {model} ({g} values x {n} trials in one batch)")
        with torch.no_grad():
            force = simulate(model, tiled_lmt, tiled_act, dt=dt, params=params, gamma=gammas).force.numpy()
        errors = rmse_percent(force, np.tile(measured, (1, g)), fo).reshape(g, n).mean(1)
        sweep += [(float(gv), model, float(e)) for gv, e in zip(GAMMAS, errors)]
    return Results(rmse, timing, sweep, traces, moving, activation)
