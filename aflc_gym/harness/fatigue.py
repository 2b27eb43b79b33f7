"""The stimulation task's evoked-fatigue preset, fitted to Ding et al. (2003)'s force-fatigue model.

``aflc-gym fit-fatigue`` stimulates the task's muscle at a constant 50 Hz
(``max_rate_hz``) with full recruitment, held isometric at the task's
reference length for one 60 s episode, and fits the fatigue rate F of the
task's fresh-fraction flow, dμ/dt = −F x μ + R (1 − μ), so that its force,
as a fraction of its peak, follows the force that Ding, Wexler &
Binder-Macleod (2003)'s model of electrically stimulated human quadriceps
predicts for the same train (:func:`ding_force`). The recovery rate is that
model's: R = 1 / τ_fat. Every candidate F is one muscle of one batched
:func:`~aflc_gym.simulate` call; the fit is the grid point of least RMS
difference after the first second (the twitches' summation, which the two
models do not share, is over by then).

This is a fit to a model, not to measurements: Ding's parameters were
identified on intermittent trains in human quadriceps, and continuous
stimulation, as here, fatigues faster than those trains. Their fatigue
builds with the force made; the task's with the pulses delivered.

Ding, J., Wexler, A. S. & Binder-Macleod, S. A. (2003). Mathematical models
for fatigue minimization during functional electrical stimulation. J.
Electromyogr. Kinesiol. 13, 575-588. The parameter values are those tabled
as Ding et al. (2003)'s in Bioelectron. Med. 9:3 (2023), Table 2
(doi:10.1186/s42234-023-00107-4). pyomeca/cocofest's defaults, citing the
same paper, agree on each of them but τ2 (cocofest: 60 ms, "close to"
Ding's; the table: 100 ms), so the fit is run against both; and α_Km, which
the table gives as 1.9e−5 in ms⁻¹ N⁻¹ and cocofest as 1.9e−5 s⁻¹ N⁻¹ (1.9e−8
ms⁻¹ N⁻¹), taken here: in the table's unit, Km would rise by ~6 per second of tetanus.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..drives import FATIGUE_PRESETS
from ..results import Report, writable_dir, write_run
from ..simulation import simulate

#: Candidate fatigue rates F, 1/s: the fit's resolution is their spacing.
GRID = np.round(np.arange(0.020, 0.0805, 0.001), 4)
#: The fit compares the curves from this time on, s.
SKIP_S = 1.0
EPISODE_S = 60.0
#: Ding's model's RK4 step, s: it divides the pulse interval and the task's physics step.
DING_DT = 5e-4


@dataclass(frozen=True)
class DingParams:
    """Ding et al. (2003)'s force model with fatigue, in seconds and newtons.

    CN, the Ca²⁺-troponin complex, follows dCN/dt = (Σᵢ Rᵢ e^(−(t − tᵢ)/τc) − CN)/τc
    over the pulses tᵢ, Rᵢ = 1 + (R0 − 1) e^(−(tᵢ − tᵢ₋₁)/τc), R0 = Km + 1.04;
    the force dF/dt = A CN/(Km + CN) − F/(τ1 + τ2 CN/(Km + CN)); and each of
    A, τ1, Km relaxes to its rested value with τ_fat while the force drives it
    (dA/dt = −(A − A_rest)/τ_fat + α_A F, and so for τ1, Km).
    """

    tau_c_s: float = 0.020
    a_rest_n_per_s: float = 3009.0
    tau1_rest_s: float = 0.050957
    tau2_s: float = 0.100
    km_rest: float = 0.103
    r0_above_km: float = 1.04
    alpha_a_per_s2: float = -0.4  # −4.0e−7 ms⁻²
    alpha_tau1_per_n: float = 2.1e-5
    alpha_km_per_s_n: float = 1.9e-5  # 1.9e−8 ms⁻¹ N⁻¹
    tau_fat_s: float = 127.0


def ding_force(rate_hz: float, seconds: float, dt: float = DING_DT, p: DingParams = DingParams()) -> np.ndarray:
    """Force, N, every ``dt`` s from 0 to ``seconds``, of Ding's model under a
    constant pulse train at ``rate_hz``, the first pulse at t = 0: classical RK4,
    with the pulse sum integrated exactly (it decays with τc between pulses)."""
    every = round(1.0 / (rate_hz * dt))
    if abs(every * dt * rate_hz - 1.0) > 1e-9:
        raise ValueError(f"dt={dt} must divide the pulse interval 1/{rate_hz} s")
    n = round(seconds / dt)
    half = math.exp(-dt / (2 * p.tau_c_s))
    carry = math.exp(-every * dt / p.tau_c_s)

    # Python floats, not numpy arrays of five: the same arithmetic bit for bit, ~2x faster.
    def rates(y, pulse_sum):
        cn, force, a, tau1, km = y
        bound = cn / (km + cn)
        return (
            (pulse_sum - cn) / p.tau_c_s,
            a * bound - force / (tau1 + p.tau2_s * bound),
            -(a - p.a_rest_n_per_s) / p.tau_fat_s + p.alpha_a_per_s2 * force,
            -(tau1 - p.tau1_rest_s) / p.tau_fat_s + p.alpha_tau1_per_n * force,
            -(km - p.km_rest) / p.tau_fat_s + p.alpha_km_per_s_n * force,
        )

    def moved(y, h, k):
        return tuple(yi + h * ki for yi, ki in zip(y, k))

    y = (0.0, 0.0, p.a_rest_n_per_s, p.tau1_rest_s, p.km_rest)
    pulse_sum = 0.0
    force = np.zeros(n + 1)
    for k in range(n):
        if k % every == 0:
            pulse_sum += 1.0 if k == 0 else 1.0 + (y[4] + p.r0_above_km - 1.0) * carry
        k1 = rates(y, pulse_sum)
        k2 = rates(moved(y, dt / 2, k1), pulse_sum * half)
        k3 = rates(moved(y, dt / 2, k2), pulse_sum * half)
        k4 = rates(moved(y, dt, k3), pulse_sum * half * half)
        y = tuple(yi + dt / 6 * (a + 2 * b + 2 * c + d) for yi, a, b, c, d in zip(y, k1, k2, k3, k4))
        pulse_sum *= half * half
        force[k + 1] = y[1]
    return force


def plant_force(fatigue_rates, recovery_rates, seconds: float = EPISODE_S, config=None) -> np.ndarray:
    """(T, N) force, N, of the stimulation task's muscle, isometric at its
    reference length, at the maximum rate and full recruitment, sampled every
    physics step; one muscle per (fatigue, recovery) pair of rates, 1/s."""
    from ..envs.task import StimulationConfig

    cfg = StimulationConfig() if config is None else config
    f = torch.as_tensor(np.asarray(fatigue_rates, float), dtype=torch.float32)
    r = torch.as_tensor(np.asarray(recovery_rates, float), dtype=torch.float32)
    shape = (round(seconds / cfg.physics_dt) + 1, f.shape[0])
    traj = simulate(
        cfg.model,
        torch.full(shape, cfg.reference_length),
        stimulation=(torch.full(shape, cfg.max_rate_hz), torch.ones(shape)),
        dt=cfg.physics_dt,
        stimulator=replace(cfg.stimulator(), fatigue_rate=f, recovery_rate=r),
        params=cfg.params,
    )
    return traj.force.numpy().astype(np.float64)


def fit(reference: np.ndarray, forces: np.ndarray, t: np.ndarray) -> tuple[int, np.ndarray]:
    """Index of the column of ``forces`` (T, N) nearest ``reference`` (T,), both
    as fractions of their peaks, by RMS after ``SKIP_S``; and every column's RMS."""
    after = t >= SKIP_S
    ours = forces / forces.max(0)
    theirs = reference / reference.max()
    rms = np.sqrt(np.mean((ours[after] - theirs[after, None]) ** 2, 0))
    return int(np.argmin(rms)), rms


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="aflc-gym fit-fatigue", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("results/fatigue"),
        help="folder for the table (tables/fatigue.md), the figure (fatigue.png) and run.json",
    )
    args = ap.parse_args(argv)
    out = writable_dir(args.out)
    from ..envs.task import StimulationConfig

    cfg = StimulationConfig()
    rate = cfg.max_rate_hz
    dt = cfg.physics_dt
    ding = {tau2: ding_force(rate, EPISODE_S, p=DingParams(tau2_s=tau2)) for tau2 in (0.100, 0.060)}
    stride = round(dt / DING_DT)
    ding = {tau2: f[::stride] for tau2, f in ding.items()}
    recovery = 1.0 / DingParams().tau_fat_s
    voluntary = FATIGUE_PRESETS["voluntary"]
    rates = [*GRID, voluntary["fatigue_rate"]]
    recoveries = [recovery] * len(GRID) + [voluntary["recovery_rate"]]
    print(
        f"simulating {len(rates)} muscles for {EPISODE_S:g} s at {rate:g} Hz, full recruitment, "
        f"{dt * 1e3:g} ms steps (about 15 s on 2 cores) ..."
    )
    forces = plant_force(rates, recoveries, EPISODE_S, cfg)
    t = np.arange(forces.shape[0]) * dt

    def left(f, at):
        return 100 * f[round(at / dt)] / f.max()

    report = Report()
    report.say(
        "fatigue",
        f"Constant {rate:g} Hz, full recruitment, isometric at the reference length, for {EPISODE_S:g} s. "
        f"Force left, in % of its peak. RMS of force / peak after {SKIP_S:g} s, against the Ding curve each row was fitted to (the voluntary preset: against τ2 = 100 ms).\n",
    )
    report.say("fatigue", "| force | F, 1/s | R, 1/s | left at 30 s, % | left at 60 s, % | RMS vs Ding, % |")
    report.say("fatigue", "|---|---|---|---|---|---|")
    for tau2, f in ding.items():
        report.say(
            "fatigue", f"| Ding et al. 2003, τ2 = {tau2 * 1e3:g} ms | | | {left(f, 30):.1f} | {left(f, 60):.1f} | |"
        )
    best = {tau2: fit(f, forces[:, : len(GRID)], t) for tau2, f in ding.items()}
    for tau2, (i, rms) in best.items():
        report.say(
            "fatigue",
            f"| task, fitted to τ2 = {tau2 * 1e3:g} ms | {GRID[i]:.3f} | {recovery:.5f} | "
            f"{left(forces[:, i], 30):.1f} | {left(forces[:, i], 60):.1f} | {100 * rms[i]:.1f} |",
        )
    _, rms = fit(ding[0.100], forces[:, -1:], t)
    report.say(
        "fatigue",
        f"| task, voluntary preset | {voluntary['fatigue_rate']:g} | {voluntary['recovery_rate']:g} | "
        f"{left(forces[:, -1], 30):.1f} | {left(forces[:, -1], 60):.1f} | {100 * rms[0]:.1f} |",
    )
    i = best[0.100][0]
    print(f"\nevoked preset: fatigue_rate={GRID[i]:.3f}, recovery_rate=1/{DingParams().tau_fat_s:g} s")
    _figure(out / "fatigue.png", t, ding, forces, best, rate)
    write_run(out, "aflc-gym fit-fatigue", argv, report)
    return 0


def _figure(path: Path, t, ding, forces, best, rate):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for (tau2, f), style in zip(ding.items(), ("-", "--")):
        ax.plot(t, f / f.max(), "k" + style, lw=1.2, label=f"Ding et al. 2003 model, τ2 = {tau2 * 1e3:g} ms")
    for (tau2, (i, _)), color in zip(best.items(), ("C0", "C2")):
        f = forces[:, i]
        ax.plot(t, f / f.max(), color=color, lw=1.2, label=f"task, F = {GRID[i]:.3f}/s (fit to τ2 = {tau2 * 1e3:g} ms)")
    f = forces[:, -1]
    ax.plot(t, f / f.max(), color="C3", lw=1.2, label="task, voluntary preset")
    ax.set(xlabel="time, s", ylabel="force / peak", ylim=(0, 1.05), title=f"Constant {rate:g} Hz, full recruitment")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
