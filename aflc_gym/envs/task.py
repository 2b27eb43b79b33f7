"""The force-tracking task as pure batched functions: ``reset`` and ``step``.

One musculotendon unit per environment must produce a target tendon force.
The agent sets the excitation u in [0, 1] every control step; activation
dynamics and the muscle model run at the physics step in between.

Everything is a tensor of leading dimension N (environments) on one device;
the Gymnasium shells in :mod:`aflc_gym.envs.force_tracking` only convert.

Observation (float32, 5 + preview_steps values, all normalised):

====================  =====================================================
force / f_o           the measured tendon force: what a force sensor gives
target / f_o          the target now: the task
preview / f_o         the target at the next ``preview_steps`` control steps:
                      activation lags excitation by ~10-40 ms, so a
                      controller needs to see where the target goes
(lmt - l_ref) / 1 cm  MT length: sets the force the muscle can make
lmt velocity / v_max  MT velocity, in l_opt v_max: moves force at fixed u
previous action       the excitation sent last step: with the force, what
                      the controller knows of its activation
====================  =====================================================

Reward per control step: −|f − f*| / f_o − ``effort_weight`` · u², the
tracking error in units of f_o and a small penalty on the excitation.

Targets are profiles p(t) in [0.05, 0.8] (steps, ramps, sines, smooth
random) times the force the nominal muscle makes at full activation at rest
at the current MT length, so every target is reachable.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from ..models import MuscleState, activation_step, at_rest, get_model, muscle_step, muscle_tensors
from ..params import MuscleParams
from ..simulation import _compiled, as_seconds, coupling_coefficients

TARGET_KINDS = ("step", "ramp", "sine", "smooth")
#: Range of the target profile, as a fraction of the reachable force.
PROFILE_RANGE = (0.05, 0.8)
#: Normalisation of the MT length deviation, m.
LENGTH_SCALE = 0.01


@dataclass
class Plant:
    """The muscle that produces the force (default: the task's own model).

    Set it to another model, other parameters or coefficients to test a
    controller on a plant it was not trained on; targets and observation
    scales keep coming from the task's nominal model.
    """

    model: str
    params: MuscleParams
    coefficients: dict = field(default_factory=dict)


@dataclass
class TaskConfig:
    """Constants of the task; every field is documented in the Gymnasium env."""

    model: str = "aflc1"
    params: MuscleParams = field(default_factory=MuscleParams.cat_soleus)
    coefficients: dict = field(default_factory=dict)
    control_dt: float = 0.01
    physics_dt: float = 0.001
    episode_steps: int = 200
    preview_steps: int = 5
    targets: tuple = TARGET_KINDS
    displacement_mm: float | tuple = 0.0
    length_change_hz: float = 4.0
    effort_weight: float = 0.01
    randomize: float = 0.0
    randomize_coefficients: float = 0.0
    plant: Plant | None = None
    backend: str = "eager"
    _reachable: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        get_model(self.model)
        if self.model not in ("millard", "aflc1", "aflc2"):
            raise ValueError(f"model must be one of millard, aflc1, aflc2, got {self.model!r}")
        if not isinstance(self.params, MuscleParams) or self.params.batch_size() is not None:
            raise ValueError("params must be a single-muscle MuscleParams (floats, not tensors)")
        for name in ("control_dt", "physics_dt"):
            setattr(self, name, as_seconds(name, getattr(self, name)))
        ratio = self.control_dt / self.physics_dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"control_dt ({self.control_dt}) must be a whole multiple of physics_dt ({self.physics_dt})")
        for name in ("episode_steps", "preview_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < (1 if name == "episode_steps" else 0):
                raise ValueError(f"{name} must be a {'positive' if name == 'episode_steps' else 'non-negative'} integer, got {v!r}")
        # A single kind given as a string is one kind, not its letters.
        self.targets = (self.targets,) if isinstance(self.targets, str) else tuple(self.targets)
        bad = [t for t in self.targets if t not in TARGET_KINDS]
        if not self.targets or bad:
            raise ValueError(f"targets must be a non-empty subset of {TARGET_KINDS}, got {self.targets!r}")
        displacements = self.displacement_mm if isinstance(self.displacement_mm, (tuple, list)) else (self.displacement_mm,)
        if not displacements or not all(isinstance(d, (int, float)) and 0 <= d <= 20 for d in displacements):
            raise ValueError(f"displacement_mm must be in [0, 20] mm, or a tuple of such values, got {self.displacement_mm!r}")
        self.displacement_mm = tuple(float(d) for d in displacements) if isinstance(self.displacement_mm, (tuple, list)) else float(self.displacement_mm)
        for name, hi in (("effort_weight", math.inf), ("randomize", 0.5),
                         ("randomize_coefficients", 1.0), ("length_change_hz", 50.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not (0 <= v <= hi):
                raise ValueError(f"{name} must be a finite number in [0, {hi}], got {v!r}")
        if self.backend not in PHYSICS:
            raise ValueError(f"backend must be one of {', '.join(PHYSICS)}, got {self.backend!r}")
        if self.plant is not None and not isinstance(self.plant, Plant):
            raise ValueError("plant must be an aflc_gym.envs.Plant")
        coupling_coefficients(self.model, None, torch.float64, "cpu", **self.coefficients)

    @property
    def substeps(self) -> int:
        return round(self.control_dt / self.physics_dt)

    @property
    def observation_size(self) -> int:
        return 5 + self.preview_steps

    @property
    def plant_spec(self) -> Plant:
        """The plant that produces the force: ``plant``, or the task's own model."""
        return self.plant or Plant(self.model, self.params, self.coefficients)

    @property
    def reference_length(self) -> float:
        """The MT length the episode moves around, m (:meth:`MuscleParams.reference_mt_length`)."""
        return self.params.reference_mt_length()


class TaskState(NamedTuple):
    """Batched state of N environments."""

    muscle: MuscleState
    activation: torch.Tensor  # (N,)
    force: torch.Tensor  # (N,) N, measured at the last control step
    previous_action: torch.Tensor  # (N,)
    step: torch.Tensor  # (N,) int64, control steps taken this episode
    target: torch.Tensor  # (N, episode_steps + preview_steps + 1) N
    mt_length: torch.Tensor  # (N, episode_steps + 1) m, at control instants
    plant: tuple  # (MuscleTensors, coefficients) of the plant, batched when randomised


def _reachable_force(cfg: TaskConfig, lmt: torch.Tensor) -> torch.Tensor:
    """Force (N) of the nominal muscle at full activation, at rest, at ``lmt``.

    It depends on the MT length alone, so it is solved once per config on a
    grid spanning every length an episode can reach (static equilibrium,
    float64) and interpolated linearly; the grid spacing is 0.05 mm, so the
    interpolation error is far below the target profiles' resolution.
    """
    if cfg._reachable is None:
        model = get_model(cfg.model)
        m = muscle_tensors(cfg.params, model, torch.float64, "cpu")
        coeffs = coupling_coefficients(cfg.model, None, torch.float64, "cpu", **cfg.coefficients)
        d = max(cfg.displacement_mm) if isinstance(cfg.displacement_mm, tuple) else cfg.displacement_mm
        span = 1e-3 * d + 1e-3
        grid = torch.linspace(cfg.reference_length - span, cfg.reference_length + span, max(3, round(2 * span / 5e-5) + 1),
                              dtype=torch.float64)
        ones = torch.ones_like(grid)
        _, out = at_rest(grid, ones, m, model, coeffs)
        cfg._reachable = (float(grid[0]), float(grid[1] - grid[0]), out.force)
    start, step, force = cfg._reachable
    force = force.to(device=lmt.device, dtype=lmt.dtype)
    u = ((lmt - start) / step).clamp(0, len(force) - 1)
    i = u.floor().clamp(max=len(force) - 2)
    w = u - i
    i = i.long()
    return force[i] * (1 - w) + force[i + 1] * w


def _uniform(gen, n, lo, hi, device, dtype):
    return (lo + (hi - lo) * torch.rand(n, generator=gen, dtype=torch.float64)).to(device=device, dtype=dtype)


def _smooth(gen, n, t, max_hz, device, dtype, components=5):
    """(n, len(t)) band-limited random signals, each scaled to max |x| = 1, starting at 0."""
    f = _uniform(gen, (n, components, 1), max_hz / 8, max_hz, device, dtype)
    phase = _uniform(gen, (n, components, 1), 0, 2 * math.pi, device, dtype)
    amp = torch.randn((n, components, 1), generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)
    x = (amp * torch.sin(2 * math.pi * f * t + phase)).sum(1)
    x = x - x[:, :1]
    return x / x.abs().amax(1, keepdim=True).clamp_min(1e-12)


def _profiles(gen, n, t, cfg: TaskConfig, device, dtype):
    """(n, len(t)) target profiles in PROFILE_RANGE, one kind per environment."""
    lo, hi = PROFILE_RANGE
    duration = float(t[-1])
    u = lambda *shape: _uniform(gen, shape, 0.0, 1.0, device, dtype)  # noqa: E731
    # Steps: four levels, switching at sorted random times.
    levels = lo + (hi - lo) * u(n, 4)
    switch = torch.sort(u(n, 3) * duration, dim=1).values
    step = levels.gather(1, (t[None, :, None] > switch[:, None, :]).sum(-1))
    # Ramps: hold a, ramp linearly to b between two random times, hold b.
    a, b = lo + (hi - lo) * u(n, 1), lo + (hi - lo) * u(n, 1)
    t1 = u(n, 1) * 0.5 * duration
    t2 = t1 + (0.1 + 0.9 * u(n, 1)) * (duration - t1)
    ramp = a + (b - a) * ((t - t1) / (t2 - t1)).clamp(0.0, 1.0)
    # Sines: 0.3-2 Hz around the middle of the range.
    amp = 0.5 * (hi - lo) * (0.3 + 0.7 * u(n, 1))
    sine = 0.5 * (lo + hi) + amp * torch.sin(2 * math.pi * (0.3 + 1.7 * u(n, 1)) * t + 2 * math.pi * u(n, 1))
    # Smooth random: band-limited to 2 Hz, stretched over the whole range.
    s = _smooth(gen, n, t, 2.0, device, dtype)
    s_lo, s_hi = s.amin(1, keepdim=True), s.amax(1, keepdim=True)
    smooth = lo + (hi - lo) * (s - s_lo) / (s_hi - s_lo).clamp_min(1e-12)
    table = torch.stack([{"step": step, "ramp": ramp, "sine": sine, "smooth": smooth}[k] for k in cfg.targets])
    kind = torch.randint(len(cfg.targets), (n,), generator=gen).to(device)
    return table[kind, torch.arange(n, device=device)]


def _plant(cfg: TaskConfig, gen, n, device, dtype):
    """The plant's tensors; with randomisation, each environment its own muscle."""
    plant = cfg.plant_spec
    params, coeffs = plant.params, dict(plant.coefficients)
    if cfg.randomize > 0:
        spread = lambda: 1.0 + cfg.randomize * (2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1)  # noqa: E731
        params = params.replace(**{
            name: float(getattr(params, name)) * spread()
            for name in ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length", "max_contraction_velocity")
        })
    model = get_model(plant.model)
    if cfg.randomize_coefficients > 0 and model.coupling.coefficients:
        for name, (default, (lo, hi), _) in model.coupling.coefficients.items():
            base = float(coeffs.get(name, default))
            draw = base * (1.0 + cfg.randomize_coefficients * (2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1))
            coeffs[name] = draw.clamp(lo, hi)
    m = muscle_tensors(params, model, dtype, device)
    return m, coupling_coefficients(plant.model, n, dtype, device, **coeffs)


def reset(cfg: TaskConfig, gen: torch.Generator, n: int, device, dtype=torch.float32) -> TaskState:
    """N fresh episodes drawn from ``gen``."""
    t = torch.arange(cfg.episode_steps + cfg.preview_steps + 1, device=device, dtype=dtype) * cfg.control_dt
    choices = torch.tensor(cfg.displacement_mm if isinstance(cfg.displacement_mm, tuple) else (cfg.displacement_mm,), dtype=dtype)
    displacement = choices[torch.randint(len(choices), (n,), generator=gen)].to(device)[:, None] * 1e-3
    lmt_all = cfg.reference_length + displacement * _smooth(gen, n, t, cfg.length_change_hz, device, dtype)
    target = _profiles(gen, n, t, cfg, device, dtype) * _reachable_force(cfg, lmt_all)
    lmt = lmt_all[:, : cfg.episode_steps + 1]
    plant_m, plant_c = _plant(cfg, gen, n, device, dtype)
    a0 = plant_m.minimum_activation * torch.ones(n, device=device, dtype=dtype)
    model = get_model(cfg.plant_spec.model)
    muscle, out = at_rest(lmt[:, 0], a0, plant_m, model, plant_c)
    zeros = torch.zeros(n, device=device, dtype=dtype)
    return TaskState(muscle, a0, out.force, zeros, torch.zeros(n, dtype=torch.long, device=device), target, lmt, (plant_m, plant_c))


def observe(cfg: TaskConfig, s: TaskState) -> torch.Tensor:
    """(N, observation_size) float32 observations."""
    p = cfg.params
    fo = p.max_isometric_force
    rows = torch.arange(s.target.shape[0], device=s.target.device)[:, None]
    cols = s.step[:, None] + torch.arange(cfg.preview_steps + 1, device=s.target.device)
    targets = s.target[rows, cols] / fo
    i = s.step.clamp(max=cfg.episode_steps - 1)
    here = s.mt_length.gather(1, s.step[:, None])[:, 0]
    velocity = (s.mt_length.gather(1, (i + 1)[:, None])[:, 0] - s.mt_length.gather(1, i[:, None])[:, 0]) / cfg.control_dt
    obs = torch.cat(
        [
            (s.force / fo)[:, None],
            targets,
            ((here - cfg.reference_length) / LENGTH_SCALE)[:, None],
            (velocity / (p.max_contraction_velocity * p.optimal_fiber_length))[:, None],
            s.previous_action[:, None],
        ],
        dim=1,
    )
    return obs.float()


def physics(muscle: MuscleState, activation, excitation, l0, l1, m, coeffs, model, substeps: int, dt: float):
    """One control step of physics: ``substeps`` muscle steps of ``dt`` s with
    the excitation held and the MT length (m) moving linearly from ``l0`` to
    ``l1``. Returns the muscle state, the activation and the tendon force (N)."""
    velocity = (l1 - l0) / (substeps * dt)
    a = activation
    for j in range(1, substeps + 1):
        a = activation_step(a, excitation, dt, m)
        muscle, out = muscle_step(muscle, l0 + (l1 - l0) * (j / substeps), velocity, a, dt, m, model, coeffs)
    return muscle, a, out.force


#: Physics backends of the task. "compile" fuses a whole control step (all its
#: sub-steps) into one torch.compile call, so one env pays one call per step,
#: not hundreds of small operations (``aflc-gym env-speed`` measures both);
#: its first call compiles, for minutes per batch size on 2 cores (seconds
#: once torch's on-disk cache holds it).
PHYSICS = {"eager": physics, "compile": _compiled(physics)}


def step(cfg: TaskConfig, s: TaskState, action: torch.Tensor) -> tuple[TaskState, torch.Tensor, torch.Tensor]:
    """Apply excitation ``action`` (N,) in [0, 1] for one control step.

    Returns the new state, the reward (N,) and ``truncated`` (N,) bool.
    """
    m, coeffs = s.plant
    i = s.step
    l0 = s.mt_length.gather(1, i[:, None])[:, 0]
    l1 = s.mt_length.gather(1, (i + 1)[:, None])[:, 0]
    muscle, a, force = PHYSICS[cfg.backend](s.muscle, s.activation, action, l0, l1, m, coeffs,
                                            get_model(cfg.plant_spec.model), cfg.substeps, cfg.physics_dt)
    target = s.target.gather(1, (i + 1)[:, None])[:, 0]
    error = (force - target).abs() / cfg.params.max_isometric_force
    reward = -error - cfg.effort_weight * action * action
    new = s._replace(muscle=muscle, activation=a, force=force, previous_action=action, step=i + 1)
    return new, reward, new.step >= cfg.episode_steps


def merge(mask: torch.Tensor, fresh: TaskState, old: TaskState) -> TaskState:
    """Take ``fresh`` where ``mask`` (N,) is true, ``old`` elsewhere."""

    def pick(a, b):
        if isinstance(a, torch.Tensor):
            mk = mask.reshape(-1, *([1] * (a.dim() - 1))) if a.dim() and a.shape[0] == mask.shape[0] else None
            return torch.where(mk, a, b) if mk is not None else a
        if isinstance(a, dict):
            return {key: pick(a[key], b[key]) for key in a}
        if isinstance(a, tuple):
            return type(a)(*[pick(x, y) for x, y in zip(a, b)]) if hasattr(a, "_fields") else tuple(pick(x, y) for x, y in zip(a, b))
        return a

    return pick(fresh, old)
