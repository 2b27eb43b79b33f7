"""Drives: how an action reaches the muscle model, a row of :data:`DRIVES` each.

- ``excitation``: the action is the neural excitation; the activation follows
  it through the models' first-order dynamics (:func:`~aflc_gym.models.activation_steps`).
- ``stimulation``: the action is a pulse rate and a recruitment, as an
  electrical stimulator sets them. Pulses release calcium in the motor units
  they excite (Hatze 1977; Rockenfeller et al. 2015: a release of
  ``RELEASE_S`` per pulse, free calcium relaxing at ``CALCIUM_RATE``), and the
  units fatigue and recover (Xia & Frey-Law 2008; rates in :data:`FATIGUE_PRESETS`). The stimulation task's
  config (:class:`~aflc_gym.envs.task.StimulationConfig`) documents each stage.

Each drive is pure functions of (state, action, constants) over a batch of
muscles (the leading dimension), so the environments and their compiled step
share them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import torch

from .models import COMPILED_NEWTON_ITERATIONS, activation_steps

__all__ = [
    "DRIVES",
    "Drive",
    "PulseParams",
    "PulseState",
    "Stimulator",
    "RECRUITMENT_BINS",
    "RELEASE_S",
    "CALCIUM_RATE",
    "FATIGUE_PRESETS",
    "FATIGUE_RATE",
    "RECOVERY_RATE",
]

#: Motor units of the stimulation drive, in bins of equal size ordered by
#: threshold: a pulse of recruitment r excites the first r · BINS bins.
RECRUITMENT_BINS = 10
#: Calcium release per pulse, s: Hatze normalises stimulation by a maximal
#: rate, and a 10 ms release per pulse is that normalisation for 100 Hz.
RELEASE_S = 0.010
#: Rate m of free calcium, dγ/dt = m (σ − γ), 1/s (Hatze 1977).
CALCIUM_RATE = 11.25
#: Fatigue F and recovery R of the fresh fraction μ of the fibers, dμ/dt =
#: −F x μ + R (1 − μ), 1/s, by name:
#:
#: - ``"evoked"`` (the default): electrically evoked contractions. R = 1/127 s,
#:   the recovery time constant τ_fat of Ding, Wexler & Binder-Macleod (2003)'s
#:   force-fatigue model of stimulated human quadriceps; F fitted so that the
#:   stimulation task's muscle, held at 50 Hz and full recruitment, loses its
#:   force as that model's does (``aflc-gym fit-fatigue``: a fit to a model).
#:   Force falls to 18 % of its peak in 60 s.
#: - ``"voluntary"``: Frey-Law, Looft & Heitsman (2012)'s ankle values, fitted
#:   to voluntary endurance times; mild for evoked contractions (82 % left after 60 s).
FATIGUE_PRESETS = {
    "evoked": {"fatigue_rate": 0.046, "recovery_rate": 1 / 127},
    "voluntary": {"fatigue_rate": 0.00589, "recovery_rate": 0.0182},
}
FATIGUE_RATE = FATIGUE_PRESETS["evoked"]["fatigue_rate"]
RECOVERY_RATE = FATIGUE_PRESETS["evoked"]["recovery_rate"]


class PulseState(NamedTuple):
    """State of the stimulated muscle's drive: ``phase`` (N,), the rest (N, RECRUITMENT_BINS)."""

    phase: torch.Tensor  # fraction of the inter-pulse interval elapsed; 1: a pulse is due
    release_left: torch.Tensor  # s of calcium release left from each bin's last pulse
    calcium: torch.Tensor  # free calcium γ in each bin's excited fibers, in [0, 1]
    excited: torch.Tensor  # fraction of each bin that its last pulses excited
    targeted: torch.Tensor  # bool: the bins this control step's pulses excite
    fitness: torch.Tensor  # fresh fraction μ of each bin's fibers


class PulseParams(NamedTuple):
    """Constants of the stimulation drive ((N, 1) tensors where randomised)."""

    max_rate: float  # Hz
    release: float  # s
    calcium_rate: float  # 1/s
    fatigue_rate: torch.Tensor  # 1/s
    recovery_rate: torch.Tensor  # 1/s


@dataclass(frozen=True)
class Stimulator:
    """Constants of the stimulation drive (each stage is described in
    :class:`~aflc_gym.envs.task.StimulationConfig`).

    - ``max_rate_hz`` [Hz]: the highest pulse rate; a unit's fatigue
      activity is its excited fraction × rate / ``max_rate_hz``;
    - ``release_s`` [s]: calcium release per pulse;
    - ``calcium_rate`` [1/s]: rate m of free calcium, dγ/dt = m (σ − γ);
    - ``fatigue_rate``, ``recovery_rate`` [1/s]: the ``"evoked"`` preset of
      :data:`FATIGUE_PRESETS` by default (``Stimulator(**FATIGUE_PRESETS["voluntary"])``
      for the mild one); floats, or (N,) tensors, one per muscle.
    """

    max_rate_hz: float = 50.0
    release_s: float = RELEASE_S
    calcium_rate: float = CALCIUM_RATE
    fatigue_rate: float | torch.Tensor = FATIGUE_RATE
    recovery_rate: float | torch.Tensor = RECOVERY_RATE

    def __post_init__(self):
        for name, lo, hi in (
            ("max_rate_hz", 1.0, 200.0),
            ("release_s", 1e-4, 0.1),
            ("calcium_rate", 0.1, 1000.0),
            # Wider than the tasks' [0, 1]: a task randomises them per environment.
            ("fatigue_rate", 0.0, 10.0),
            ("recovery_rate", 0.0, 10.0),
        ):
            v = getattr(self, name)
            ok = isinstance(v, torch.Tensor) and v.dim() <= 1 and v.is_floating_point()
            if ok:
                v = v.detach()
                ok = bool((torch.isfinite(v) & (v >= lo) & (v <= hi)).all())
            elif not isinstance(v, bool) and isinstance(v, (int, float)):
                ok = math.isfinite(v) and lo <= v <= hi
            if not ok:
                per = " (or a float tensor of shape (N,))" if name.endswith("_rate") and name != "calcium_rate" else ""
                raise ValueError(f"{name} must be a finite number in [{lo}, {hi}]{per}, got {v!r}")

    def check_step(self, dt: float) -> None:
        """Refuse a physics step ``dt`` (s) that the pulse train cannot be solved at."""
        if self.max_rate_hz * dt > 1:
            raise ValueError(f"max_rate_hz ({self.max_rate_hz}) allows more than one pulse per physics step ({dt} s)")
        if self.release_s < dt:
            raise ValueError(f"release_s ({self.release_s}) must last at least one physics step ({dt} s)")

    def pulse_params(self, n: int, device, dtype) -> PulseParams:
        """The drive's constants for a batch of ``n`` muscles."""

        def per_muscle(value):
            return torch.as_tensor(value, dtype=torch.float64).expand(n).to(device=device, dtype=dtype)[:, None]

        return PulseParams(
            self.max_rate_hz,
            self.release_s,
            self.calcium_rate,
            per_muscle(self.fatigue_rate),
            per_muscle(self.recovery_rate),
        )


def _excitation_initial(m, n, device, dtype):
    return m.minimum_activation * torch.ones(n, device=device, dtype=dtype)


def _excitation_control(state, action, coeffs, p, control_dt):
    return state, coeffs


def _excitation_steps(activation, action, dt, m, p, substeps):
    a = activation_steps(activation, action[:, 0], dt, m, substeps)
    return a[-1], a


def _stimulation_initial(m, n, device, dtype):
    # Distinct tensors: the compiled step guards on aliasing, and a later step's state has none.
    zeros = lambda: torch.zeros(n, RECRUITMENT_BINS, device=device, dtype=dtype)  # noqa: E731
    return PulseState(torch.ones(n, device=device, dtype=dtype), zeros(), zeros(), zeros(), zeros() > 0, zeros() + 1.0)


def _excited(recruitment):
    """(N, BINS) fraction of each bin a pulse of recruitment r (N,) excites."""
    bins = torch.arange(RECRUITMENT_BINS, device=recruitment.device, dtype=recruitment.dtype)
    return (recruitment[:, None] * RECRUITMENT_BINS - bins).clamp(0.0, 1.0)


def _stimulation_control(state: PulseState, action, coeffs, p: PulseParams, control_dt):
    now = _excited(action[:, 1])
    # A bin left out of the train keeps its fibers' share while their calcium
    # decays; a bin taken in makes force once its first pulse releases calcium.
    excited = torch.where(now > 0, now, state.excited)
    coeffs = {**coeffs, "recruitment": excited * state.fitness / RECRUITMENT_BINS}
    # Fresh fraction of each bin: dμ/dt = −F x μ + R (1 − μ), exact for x constant over the step.
    rate = p.fatigue_rate * now * action[:, :1] + p.recovery_rate
    steady = p.recovery_rate / rate.clamp_min(1e-30)
    fitness = steady + (state.fitness - steady) * torch.exp(-rate * control_dt)
    return state._replace(excited=excited, targeted=now > 0, fitness=fitness), coeffs


def _stimulation_steps(state: PulseState, action, dt, m, p: PulseParams, substeps):
    """The pulse train over a control step: the state, and the calcium of each bin at the end
    of each physics step, (substeps, N, RECRUITMENT_BINS)."""
    calcium = []
    for _ in range(substeps):
        state = _stimulation_substep(state, action, dt, p)
        calcium.append(state.calcium)
    return state, torch.stack(calcium)


def _stimulation_substep(state: PulseState, action, dt, p: PulseParams) -> PulseState:
    rate = action[:, 0] * p.max_rate
    phase = state.phase + rate * dt
    pulse = (phase >= 1.0) & (rate > 0)
    # Time of the pulse within the step, s (dt: no pulse).
    at = torch.where(pulse, ((1.0 - state.phase) / rate.clamp_min(1e-30)).clamp(0.0, dt), torch.full_like(rate, dt))
    phase = torch.where(pulse, phase - 1.0, phase)
    hit = pulse[:, None] & state.targeted
    at = at[:, None]
    # Release is on over [0, on] (the last pulse's) and, in a bin this step's
    # pulse hits, [at, dt] (a release outlasts a step, release_s >= dt); each
    # on-interval [a, b] adds exp(−k (dt − b)) − exp(−k (dt − a)) to γ(dt).
    k = p.calcium_rate
    on = state.release_left.clamp(max=dt)
    decay = math.exp(-k * dt)
    g = state.calcium * decay + (torch.exp(-k * (dt - on)) - decay)
    g = torch.where(hit, g + 1.0 - torch.exp(-k * (dt - torch.maximum(on, at))), g)
    left = torch.where(hit, torch.maximum(state.release_left, at + p.release), state.release_left) - dt
    return state._replace(phase=phase, release_left=left.clamp_min(0.0), calcium=g)


@dataclass(frozen=True)
class Drive:
    """How an action reaches the muscle model: a row of :data:`DRIVES`.

    - ``initial(m, n, device, dtype)``: the drive's state at rest;
    - ``control(state, action, coeffs, drive_params, control_dt)``: once per
      control step, before the physics sub-steps: the state and the coupling
      coefficients the muscle uses over the step;
    - ``steps(state, action, dt, m, drive_params, substeps)``: the physics
      steps of a control step, which do not depend on the muscle: the state
      and the muscle model's activation input at the end of each, (substeps, N);
    - ``effort(action)``: (N,) cost of the action in the reward;
    - ``newton_iterations``: the Newton iterations of a compiled physics step
      (:func:`~aflc_gym.models.newton_step`); environments still unconverged
      after them take their control step again eagerly.
    """

    action_names: tuple
    models: tuple  # plant models whose activation input this drive makes
    sets: tuple  # coupling coefficients the drive sets every step
    initial: Callable
    control: Callable
    steps: Callable
    effort: Callable
    newton_iterations: int

    def at_rest(self, m, n: int, coeffs: dict, drive_params, device, dtype):
        """The undriven drive of ``n`` muscles: its initial state, and the
        coefficients and the model's activation input (N, ...) of a step of
        no length with no action, from which the muscle starts at rest."""
        state = self.initial(m, n, device, dtype)
        action = torch.zeros(n, len(self.action_names), device=device, dtype=dtype)
        _, rest_coeffs = self.control(state, action, coeffs, drive_params, 0.0)
        _, activation = self.steps(state, action, 0.0, m, drive_params, 1)
        return state, rest_coeffs, activation[0]


#: Newton iterations of the stimulation task's compiled physics step (see
#: ``DRIVES``): with 4, most control steps of a 32-env batch moved by 8 mm had
#: an environment to take again eagerly; with 6, about 1 %; more cost every
#: step more than they save.
STIMULATION_NEWTON_ITERATIONS = 6

DRIVES = {
    "excitation": Drive(
        ("excitation",),
        ("millard", "aflc1", "aflc2", "vexat", "vexat-rigid"),
        (),
        _excitation_initial,
        _excitation_control,
        _excitation_steps,
        lambda action: action[:, 0] * action[:, 0],
        COMPILED_NEWTON_ITERATIONS,
    ),
    # A pulse steps the activation input within a physics step, and with the
    # MT length moving the fiber crosses the force-velocity knee: from the
    # previous step's increment Newton needs more iterations there.
    "stimulation": Drive(
        ("rate / max_rate_hz", "recruitment"),
        ("hatze",),
        ("recruitment",),
        _stimulation_initial,
        _stimulation_control,
        _stimulation_steps,
        lambda action: action[:, 0] * action[:, 1],
        STIMULATION_NEWTON_ITERATIONS,
    ),
}
