"""The submaximal cat-soleus benchmark protocol (Millard et al. 2013, after Perreault et al. 2003).

Three groups of six trials: the musculotendon held at a reference length
(0 mm), or moved by random length changes of maximum displacement 1 mm and
8 mm; in each group the nerve is stimulated at constant 10, 20 and 30 Hz and
at random rates with those means. Every choice the papers leave open is a
named default here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...params import MuscleParams
from ...trials import smooth_random

#: Sampling interval of every trial, s (1 kHz).
DT = 1e-3
#: Trial duration, s. Chosen: long enough for several seconds of tetanus at
#: 30 Hz and for slow fatigue to show, short enough for the 60 s budget.
DURATION_S = 3.0
#: Stimulation starts after this much rest, s, so the trial starts at rest.
STIMULUS_ONSET_S = 0.1
DISPLACEMENTS_MM = (0.0, 1.0, 8.0)
RATES_HZ = (10.0, 20.0, 30.0)
PATTERNS = ("constant", "random")
#: Random trains: gamma-distributed inter-pulse intervals with this shape
#: (coefficient of variation 1/sqrt(4) = 0.5) and the train's mean rate; no
#: two pulses closer than the refractory interval. Chosen.
RANDOM_ISI_SHAPE = 4.0
REFRACTORY_S = 0.005
#: Upper band edge of the random length changes, Hz. Chosen: the length
#: changes are slow next to the twitch, as in Perreault et al. (2003).
LENGTH_CHANGE_HZ = 4.0


@dataclass(frozen=True)
class Trial:
    """One trial's definition; ``seed`` fixes its stimulus and length change."""

    displacement_mm: float
    pattern: str  # "constant" or "random"
    rate_hz: float

    @property
    def name(self) -> str:
        return f"d{self.displacement_mm:g}mm_{self.pattern}_{self.rate_hz:g}hz"

    @property
    def stimulus_seed(self) -> int:
        # The same train in every group, so activations inverted from the
        # isometric trial apply sample by sample to the moving ones.
        return 1000 + 10 * RATES_HZ.index(self.rate_hz) + PATTERNS.index(self.pattern)

    @property
    def length_seed(self) -> int:
        return 2000 + 100 * DISPLACEMENTS_MM.index(self.displacement_mm) + self.stimulus_seed % 100

    def times(self) -> np.ndarray:
        return np.arange(round(DURATION_S / DT) + 1) * DT

    def pulses(self) -> np.ndarray:
        """0/1 per sample: 1 where a stimulus pulse falls."""
        t = self.times()
        out = np.zeros(len(t), dtype=np.int8)
        if self.pattern == "constant":
            at = np.arange(STIMULUS_ONSET_S, t[-1], 1.0 / self.rate_hz)
        else:
            rng = np.random.default_rng(self.stimulus_seed)
            mean = 1.0 / self.rate_hz
            isi = rng.gamma(RANDOM_ISI_SHAPE, mean / RANDOM_ISI_SHAPE, size=int(4 * DURATION_S * self.rate_hz))
            at = STIMULUS_ONSET_S + np.cumsum(np.maximum(isi, REFRACTORY_S)) - isi[0]
            at = at[at < t[-1]]
        out[np.round(at / DT).astype(int)] = 1
        return out

    def mt_length(self, params: MuscleParams | None = None) -> np.ndarray:
        """MT length, m: the reference length plus the random length change."""
        t = self.times()
        change = smooth_random(np.random.default_rng(self.length_seed), len(t), DT, LENGTH_CHANGE_HZ)
        return (params or MuscleParams.cat_soleus()).reference_mt_length() + 1e-3 * self.displacement_mm * change


def trials() -> list[Trial]:
    """The 18 trials: displacement groups × patterns × rates."""
    return [Trial(d, p, r) for d in DISPLACEMENTS_MM for p in PATTERNS for r in RATES_HZ]
