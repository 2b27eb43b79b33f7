"""Smooth random signals for trials: MT length changes and activation profiles."""

from __future__ import annotations

import numpy as np

__all__ = ["smooth_random", "random_trial"]


def smooth_random(
    rng: np.random.Generator,
    steps: int,
    dt: float,
    max_frequency_hz: float = 4.0,
    components: int = 6,
    fade_in_s: float = 0.2,
) -> np.ndarray:
    """A band-limited random signal of ``steps`` samples with max |x| = 1.

    A sum of ``components`` sines with frequencies uniform in
    [max_frequency_hz / 8, max_frequency_hz] and random phases and amplitudes,
    shifted to start at 0 and faded in with a raised cosine over ``fade_in_s``
    so that it starts at rest (zero value and slope), as the static
    equilibrium at t = 0 assumes.
    """
    t = np.arange(steps) * dt
    x = np.zeros(steps)
    for _ in range(components):
        f = rng.uniform(max_frequency_hz / 8, max_frequency_hz)
        x += rng.normal() * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    fade = 0.5 - 0.5 * np.cos(np.pi * np.clip(t / fade_in_s, 0.0, 1.0))
    x = (x - x[0]) * fade
    peak = np.abs(x).max()
    return x / peak if peak > 0 else x


def random_trial(
    rng: np.random.Generator,
    steps: int,
    dt: float,
    reference_length: float,
    max_displacement: float,
    activation_range: tuple[float, float] = (0.02, 1.0),
):
    """MT length (m) and activation arrays for one random smooth trial.

    The length moves by at most ``max_displacement`` (m) around
    ``reference_length``; the activation spans ``activation_range`` exactly.
    """
    lmt = reference_length + max_displacement * smooth_random(rng, steps, dt)
    a = smooth_random(rng, steps, dt)
    lo, hi = activation_range
    span = a.max() - a.min()
    a = lo + (hi - lo) * (a - a.min()) / span if span > 0 else np.full(steps, lo)
    return lmt, a
