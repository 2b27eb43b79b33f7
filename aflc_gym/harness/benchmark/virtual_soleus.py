"""The virtual cat soleus: the synthetic source of the shipped benchmark data.

The recorded cat data (Perreault et al. 2003) are not available to this
project, so the measured forces in ``data/`` come from this model, which is
none of the three being compared:

1. **Pulses to calcium.** Each stimulus pulse releases calcium for
   ``RELEASE_S`` (σ = 1 then, else 0); free calcium follows
   dγ/dt = m (σ − γ), m = 11.25 s⁻¹ (Hatze 1977; Rockenfeller et al. 2015).
   Hatze normalises stimulation by a maximal rate; a 10 ms release per pulse
   is that normalisation for ν_max = 100 Hz (chosen), and makes 10 Hz an
   unfused and 30 Hz a nearly fused tetanus, as the paper describes.
2. **Length-dependent calcium sensitivity.** The active state
   q(γ, l̃) of Hatze (1977) as written by Rockenfeller et al. (2015), model
   ``"hatze"`` of :data:`aflc_gym.MODELS`: at low γ the force-length optimum
   moves to longer lengths. This is where the activation-force-length
   coupling comes from; no AFLC formula is used.
3. **Contraction.** Damped elastic-tendon dynamics with curves that differ
   from the compared models' OpenSim defaults (``VIRTUAL_SOLEUS``: narrower
   active force-length curve, stiffer passive fiber, chosen), so model error
   includes curve shape, as with a real muscle.
4. **Fatigue.** Calcium release per pulse falls by ``FATIGUE_PER_TRIAL``
   linearly over each trial, from a level that rises by
   ``FATIGUE_PER_GROUP`` from group to group (the trials are taken in
   group order); reduced calcium release is a main mechanism of fatigue
   (Allen, Lamb & Westerblad 2008). Rates chosen.
5. **Sensor noise.** Gaussian, ``NOISE_FO`` × f_o, seeded per trial.
"""

from __future__ import annotations

import numpy as np
import torch

from ...curves import ActiveForceLengthCurve, FiberForceLengthCurve
from ...drives import CALCIUM_RATE, RELEASE_S
from ...params import MuscleParams
from ...simulation import simulate
from .protocol import DISPLACEMENTS_MM, DT, Trial

# 2: the implicit step solves every step to its tolerance (version 1's two
# fixed Newton iterations left force errors of up to 0.7 f_o in some steps
# of the 8 mm trials, where pulses change calcium abruptly).
GENERATOR_VERSION = "2"
FATIGUE_PER_GROUP = 0.03
FATIGUE_PER_TRIAL = 0.05
NOISE_FO = 0.002

VIRTUAL_SOLEUS = MuscleParams.cat_soleus(
    active_force_length=ActiveForceLengthCurve(
        min_active_norm_fiber_length=0.5, transition_norm_fiber_length=0.75, max_active_norm_fiber_length=1.7
    ),
    passive_force_length=FiberForceLengthCurve(strain_at_one_norm_force=0.6, stiffness_at_one_norm_force=2.0 / 0.6),
)


def free_calcium(trial: Trial) -> np.ndarray:
    """γ(t) in [0, 1], with fatigue, exact for σ piecewise constant per sample."""
    pulses = trial.pulses()
    release = round(RELEASE_S / DT)
    sigma = np.convolve(pulses, np.ones(release), mode="full")[: len(pulses)].clip(0, 1)
    t = trial.times()
    fatigue = FATIGUE_PER_GROUP * DISPLACEMENTS_MM.index(trial.displacement_mm) + FATIGUE_PER_TRIAL * t / t[-1]
    sigma = sigma * (1.0 - fatigue)
    decay = np.exp(-CALCIUM_RATE * DT)
    gamma = np.empty(len(t))
    g = 0.0
    for i, s in enumerate(sigma):
        gamma[i] = g
        g = s + (g - s) * decay
    return gamma


def measured_force(trials: list[Trial]) -> np.ndarray:
    """(T, len(trials)) measured tendon force, N, all trials in one batch."""
    lmt = np.stack([tr.mt_length() for tr in trials], 1)
    gamma = np.stack([free_calcium(tr) for tr in trials], 1)
    with torch.no_grad():
        force = simulate("hatze", lmt, gamma, dt=DT, params=VIRTUAL_SOLEUS).force.numpy()
    noise = np.stack([np.random.default_rng(tr.length_seed + 7).normal(0.0, NOISE_FO, len(lmt)) for tr in trials], 1)
    return force + noise * VIRTUAL_SOLEUS.max_isometric_force
