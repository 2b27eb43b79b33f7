"""The tracking tasks as pure batched functions: ``reset`` and ``step``.

One musculotendon unit per environment must produce a target tendon force.
Two tasks share this core and differ only in their :class:`Drive`, how an
action reaches the muscle model (a row of :data:`DRIVES`):

- ``ForceTracking-v0`` (:class:`TaskConfig`, drive ``"excitation"``): the
  agent sets the excitation u in [0, 1] every control step; first-order
  activation dynamics and the muscle model run at the physics step between.
- ``StimulationTracking-v0`` (:class:`StimulationConfig`, drive
  ``"stimulation"``): the agent sets a pulse rate and the fraction of motor
  units a pulse recruits, as a functional electrical stimulator does; pulses
  release calcium, Hatze's length-dependent calcium sensitivity turns it into
  force, and recruited fibers fatigue (see :class:`StimulationConfig`).

Everything is a tensor of leading dimension N (environments) on one device;
the Gymnasium shells in :mod:`aflc_gym.envs.force_tracking` only convert.

Observation (float32, 4 + preview_steps + action size values, normalised):

====================  =====================================================
force / f_o           the measured tendon force: what a force sensor gives
target / f_o          the target now: the task
preview / f_o         the target at the next ``preview_steps`` control steps:
                      force lags the command by tens of ms, so a controller
                      needs to see where the target goes
(lmt - l_ref) / 1 cm  MT length: sets the force the muscle can make
lmt velocity / v_max  MT velocity, in l_opt v_max: moves force at fixed u
previous action       the action sent last step (1 or 2 values): with the
                      force, what the controller knows of the muscle's state
====================  =====================================================

Reward per control step: −|f − f*| / f_o − ``effort_weight`` · effort, the
tracking error in units of f_o and a small cost of the command: u² for
excitation, the delivered charge (rate / max rate × recruitment) for
stimulation.

Targets are profiles p(t) in [0.05, 0.8] (steps, ramps, sines, smooth
random) times the force the nominal muscle makes at full drive (u = 1, or
the maximum rate at full recruitment, fresh) at rest at the current MT
length, so every target is reachable by a fresh muscle.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Callable, ClassVar, NamedTuple

import torch

from ..drives import DRIVES, FATIGUE_RATE, RECOVERY_RATE, Drive, PulseParams, PulseState, Stimulator
from ..curves import CurveBank
from ..models import _SHARED_FIELDS, MuscleState, MuscleTensors, newton_step
from ..params import MuscleParams
from ..simulation import as_seconds, compile_supported
from ..vexat import VexatParams
from .plants import family

TARGET_KINDS = ("step", "ramp", "sine", "smooth")
#: Range of the target profile, as a fraction of the reachable force.
PROFILE_RANGE = (0.05, 0.8)
#: Normalisation of the MT length deviation, m.
LENGTH_SCALE = 0.01


@dataclass(frozen=True)
class Plant:
    """The muscle that produces the force (default: the task's own model).

    Set it to another model, other parameters or coefficients to test a
    controller on a plant it was not trained on; targets and observation
    scales keep coming from the task's nominal model. A VEXAT plant
    (``"vexat"``, ``"vexat-rigid"``) takes a :class:`~aflc_gym.vexat.VexatParams`
    and no coefficients.
    """

    model: str
    params: MuscleParams | VexatParams
    coefficients: dict = field(default_factory=dict)

    def __post_init__(self):
        kind = family(self.model)
        if not isinstance(self.params, kind.params_type):
            raise TypeError(
                f"Plant params for {self.model!r} must be a {kind.params_type.__name__}, "
                f"got {type(self.params).__name__}"
            )
        object.__setattr__(self, "coefficients", dict(self.coefficients))  # the caller's dict may change
        kind.coefficients(self.model, self.params.batch_size(), torch.float64, "cpu", **self.coefficients)


def _check_number(name, v, lo, hi):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not (lo <= v <= hi):
        raise ValueError(f"{name} must be a finite number in [{lo}, {hi}], got {v!r}")


@dataclass(frozen=True)
class TaskConfig:
    """Constants of the force-tracking task; every field is documented in the Gymnasium env.

    Frozen (and its dicts copied): the compiled single env's code holds their
    values, and what is derived from them is cached by value
    (:func:`_derived`); ``dataclasses.replace`` makes another.
    """

    drive_name: ClassVar[str] = "excitation"
    model: str = "aflc1"
    #: Default: the model's cat soleus (:meth:`MuscleParams.cat_soleus`, or
    #: :meth:`VexatParams.cat_soleus <aflc_gym.vexat.VexatParams.cat_soleus>`
    #: for a VEXAT model).
    params: MuscleParams | VexatParams = None  # type: ignore[assignment]  # None: set when the config is made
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
    #: The plant that produces the force: ``plant``, or the task's own model
    #: (derived from the fields above when the config is made).
    plant_spec: Plant = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "coefficients", dict(self.coefficients))
        if self.plant is not None and not isinstance(self.plant, Plant):
            raise ValueError("plant must be an aflc_gym.envs.Plant")
        kind = family(self.model)
        if self.params is None:
            object.__setattr__(self, "params", kind.default_params(self.model))
        if not isinstance(self.params, kind.params_type) or self.params.batch_size() is not None:
            raise ValueError(
                f"params of {self.model!r} must be a single-muscle {kind.params_type.__name__} (floats, not tensors)"
            )
        object.__setattr__(self, "plant_spec", self.plant or Plant(self.model, self.params, self.coefficients))
        for role, name in (("model", self.model), ("plant model", self.plant_spec.model)):
            if name not in self.drive.models:
                raise ValueError(f"{role} must be one of {', '.join(self.drive.models)} for this task, got {name!r}")
        for name in ("control_dt", "physics_dt"):
            object.__setattr__(self, name, as_seconds(name, getattr(self, name)))
        ratio = self.control_dt / self.physics_dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"control_dt ({self.control_dt}) must be a whole multiple of physics_dt ({self.physics_dt})"
            )
        for name in ("episode_steps", "preview_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < (1 if name == "episode_steps" else 0):
                raise ValueError(
                    f"{name} must be a {'positive' if name == 'episode_steps' else 'non-negative'} integer, got {v!r}"
                )
        # A single kind given as a string is one kind, not its letters.
        object.__setattr__(self, "targets", (self.targets,) if isinstance(self.targets, str) else tuple(self.targets))
        bad = [t for t in self.targets if t not in TARGET_KINDS]
        if not self.targets or bad:
            raise ValueError(f"targets must be a non-empty subset of {TARGET_KINDS}, got {self.targets!r}")
        displacements = (
            self.displacement_mm if isinstance(self.displacement_mm, (tuple, list)) else (self.displacement_mm,)
        )
        if not displacements or not all(isinstance(d, (int, float)) and 0 <= d <= 20 for d in displacements):
            raise ValueError(
                f"displacement_mm must be in [0, 20] mm, or a tuple of such values, got {self.displacement_mm!r}"
            )
        object.__setattr__(
            self,
            "displacement_mm",
            tuple(float(d) for d in displacements)
            if isinstance(self.displacement_mm, (tuple, list))
            else float(self.displacement_mm),
        )
        for name, hi in (
            ("effort_weight", math.inf),
            ("randomize", 0.5),
            ("randomize_coefficients", 1.0),
            ("length_change_hz", 50.0),
        ):
            _check_number(name, getattr(self, name), 0, hi)
        if self.backend not in STEPS:
            raise ValueError(f"backend must be one of {', '.join(STEPS)}, got {self.backend!r}")
        runs_on = family(self.plant_spec.model).backends
        if self.backend not in runs_on:
            raise ValueError(
                f"backend {self.backend!r} does not run {self.plant_spec.model!r}; it runs on {', '.join(runs_on)}"
            )
        for model, coefficients in {
            self.model: self.coefficients,
            self.plant_spec.model: self.plant_spec.coefficients,
        }.items():
            taken = sorted(set(coefficients) & set(self.drive.sets))
            if taken:
                raise ValueError(f"coefficients {taken} are set by the task's drive every step")
            family(model).coefficients(model, None, torch.float64, "cpu", **coefficients)

    @property
    def drive(self) -> "Drive":
        return DRIVES[self.drive_name]

    @property
    def substeps(self) -> int:
        return round(self.control_dt / self.physics_dt)

    @property
    def observation_size(self) -> int:
        return 4 + self.preview_steps + len(self.drive.action_names)

    @property
    def observation_layout(self) -> dict[str, int | slice]:
        """Where each quantity sits in an observation (:func:`observe`):
        ``force`` (/ f_o), ``target`` (/ f_o, now; the previewed ones follow
        it: ``targets``), ``mt_length`` ((MT length − reference) / 1 cm),
        ``mt_velocity`` (/ (v_max l_opt)), ``previous_action``. A column is an
        index, a group of columns a slice: ``obs[:, layout["force"]]`` is (N,)."""
        p, a = self.preview_steps, len(self.drive.action_names)
        return {
            "force": 0,
            "target": 1,
            "targets": slice(1, 2 + p),
            "mt_length": 2 + p,
            "mt_velocity": 3 + p,
            "previous_action": slice(4 + p, 4 + p + a),
        }

    @property
    def reference_length(self) -> float:
        """The MT length the episode moves around, m (:meth:`MuscleParams.reference_mt_length`)."""
        return self.params.reference_mt_length()

    @property
    def full_drive(self) -> float:
        """The model's activation input at full drive: u = 1."""
        return 1.0

    def drive_params(self, spread, n: int, device, dtype):
        """Constants of the drive (none for excitation); ``spread()`` draws
        one relative spread per environment for randomised ones."""
        return None


@dataclass(frozen=True)
class StimulationConfig(TaskConfig):
    """Constants of the stimulation task; every field is documented in the Gymnasium env.

    The plant, per environment and physics step:

    1. **Pulses.** A phase accumulator advances by rate × dt; a pulse falls
       where it crosses 1, at its exact time within the step, so any rate is
       honoured exactly (N pulses in N / rate seconds, never rounded to the
       physics step). The first pulse of a train falls at its onset.
    2. **Recruitment.** The fibers are ``RECRUITMENT_BINS`` equal bins of
       motor units in a fixed order, as a fixed electrode recruits them: a
       pulse of recruitment r excites the first r · BINS bins (a fraction of
       the last). The stimulator's charge-to-recruitment curve (a sigmoid in
       practice) is taken as calibrated, so the action is the fraction.
    3. **Calcium.** Each pulse releases calcium in the fibers it excites for
       ``release_s`` (σ = 1); free calcium follows dγ/dt = m (σ − γ), m =
       ``calcium_rate``, per bin, solved exactly for σ piecewise constant
       within the step (the benchmark's virtual soleus: Hatze 1977;
       Rockenfeller et al. 2015). A bin left out of the train keeps making
       force while its calcium decays; a bin taken in makes force once its
       first pulse has released calcium.
    4. **Fatigue.** Each bin's fibers are fresh or fatigued: the
       three-compartment flows of Xia & Frey-Law (2008), dμ/dt = −F x μ +
       R (1 − μ) for the fresh fraction μ of a bin driven at activity x (its
       excited fraction × rate / ``max_rate_hz``: fatigue builds with the
       pulses delivered and recovers at rest). F = ``fatigue_rate``, R =
       ``recovery_rate``: by default the ``"evoked"`` preset of
       :data:`~aflc_gym.drives.FATIGUE_PRESETS`, R = 1/τ_fat of Ding, Wexler
       & Binder-Macleod (2003)'s force-fatigue model of stimulated human
       quadriceps and F fitted to that model's force under a constant 50 Hz
       train (``aflc-gym fit-fatigue``); ``"voluntary"`` holds Frey-Law,
       Looft & Heitsman (2012)'s ankle values, fitted to voluntary endurance
       times, which are mild for evoked contractions. Solved exactly per
       control step (the command is constant over it); forces within a step
       use the fitness at its start (it changes by under 1e-3 per step).
    5. **Force.** Hatze's length-dependent active state q(γ_k, l̃) of each
       bin (model ``"hatze"``), weighted by the bin's excited, fresh share of
       the fibers, in the damped elastic-tendon contraction of the other
       models.

    Xia, T. & Frey Law, L. A. (2008). A theoretical approach for modeling
    peripheral muscle fatigue and recovery. J. Biomech. 41, 3046-3052.
    Ding, J., Wexler, A. S. & Binder-Macleod, S. A. (2003). Mathematical
    models for fatigue minimization during functional electrical stimulation.
    J. Electromyogr. Kinesiol. 13, 575-588.
    Frey-Law, L. A., Looft, J. M. & Heitsman, J. (2012). A three-compartment
    muscle fatigue model accurately predicts joint-specific maximum endurance
    times for sustained isometric tasks. J. Biomech. 45, 1803-1808.
    """

    drive_name: ClassVar[str] = "stimulation"
    model: str = "hatze"
    control_dt: float = 0.02
    physics_dt: float = 0.0025
    episode_steps: int = 3000
    effort_weight: float = 0.01
    max_rate_hz: float = Stimulator.max_rate_hz
    release_s: float = Stimulator.release_s
    calcium_rate: float = Stimulator.calcium_rate
    fatigue_rate: float = FATIGUE_RATE
    recovery_rate: float = RECOVERY_RATE

    def __post_init__(self):
        super().__post_init__()
        for name in ("fatigue_rate", "recovery_rate"):
            _check_number(name, getattr(self, name), 0.0, 1.0)  # one value: the task randomises it per env
        self.stimulator().check_step(self.physics_dt)

    def stimulator(self, **per_env) -> Stimulator:
        """The drive's constants, ``per_env`` replacing some by (N,) tensors."""
        names = ("max_rate_hz", "release_s", "calcium_rate", "fatigue_rate", "recovery_rate")
        return Stimulator(**{name: per_env.get(name, getattr(self, name)) for name in names})

    @property
    def full_drive(self) -> float:
        """The model's activation input at full drive: the mean calcium at the maximum rate."""
        return min(1.0, self.max_rate_hz * self.release_s)

    def drive_params(self, spread, n: int, device, dtype) -> "PulseParams":
        if self.randomize == 0:
            return self.stimulator().pulse_params(n, device, dtype)
        rates = {name: getattr(self, name) * spread() for name in ("fatigue_rate", "recovery_rate")}
        return self.stimulator(**rates).pulse_params(n, device, dtype)


class TaskState(NamedTuple):
    """Batched state of N environments."""

    muscle: tuple  # a MuscleState, or a VEXAT plant's VexatMuscle (:mod:`~aflc_gym.envs.plants`)
    drive: torch.Tensor | PulseState  # the activation (N,), or the stimulated muscle's PulseState
    force: torch.Tensor  # (N,) N, measured at the last control step
    previous_action: torch.Tensor  # (N, action size)
    step: torch.Tensor  # (N,) int64, control steps taken this episode
    target: torch.Tensor  # (N, episode_steps + preview_steps + 1) N
    mt_length: torch.Tensor  # (N, episode_steps + 1) m, at control instants
    plant: tuple  # (MuscleTensors, coefficients, drive params) of the plant, batched when randomised


@functools.lru_cache(maxsize=32)
def _by_repr(text: str) -> dict:
    return {}


def _derived(cfg: TaskConfig) -> dict:
    """A cache of what is solved once per config, shared by equal configs:
    a config's repr holds every field's value (floats exactly)."""
    return _by_repr(repr(cfg))


def _reachable_force(cfg: TaskConfig, lmt: torch.Tensor, kept: dict) -> torch.Tensor:
    """Force (N) of the nominal muscle at full drive, at rest, at ``lmt``.

    It depends on the MT length alone, so it is solved once per config on a
    grid spanning every length an episode can reach (static equilibrium,
    float64), kept in ``kept`` (the config's :func:`_derived`), and
    interpolated linearly; the grid spacing is 0.05 mm, so the interpolation
    error is far below the target profiles' resolution.
    """
    if "reachable" not in kept:
        kind = family(cfg.model)
        m = kind.tensors(cfg.params, cfg.model, torch.float64, "cpu")
        coeffs = kind.coefficients(cfg.model, None, torch.float64, "cpu", **cfg.coefficients)
        d = max(cfg.displacement_mm) if isinstance(cfg.displacement_mm, tuple) else cfg.displacement_mm
        span = 1e-3 * d + 1e-3
        grid = torch.linspace(
            cfg.reference_length - span,
            cfg.reference_length + span,
            max(3, round(2 * span / 5e-5) + 1),
            dtype=torch.float64,
        )
        full = cfg.full_drive * torch.ones_like(grid)
        _, force = kind.at_rest(grid, full, m, cfg.model, coeffs)
        kept["reachable"] = (float(grid[0]), float(grid[1] - grid[0]), force)
    start, step, force = kept["reachable"]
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
    """The plant's tensors, coefficients and drive constants; with
    randomisation, each environment its own muscle."""
    plant = cfg.plant_spec
    params, coeffs = plant.params, dict(plant.coefficients)
    spread = lambda width=cfg.randomize: 1.0 + width * (2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1)  # noqa: E731
    if cfg.randomize > 0:
        params = params.replace(
            **{
                name: float(getattr(params, name)) * spread()
                for name in (
                    "max_isometric_force",
                    "optimal_fiber_length",
                    "tendon_slack_length",
                    "max_contraction_velocity",
                )
            }
        )
    kind = family(plant.model)
    if cfg.randomize_coefficients > 0:
        for name, (default, (lo, hi), _) in kind.coefficient_ranges(plant.model).items():
            if name in cfg.drive.sets:
                continue
            coeffs[name] = (float(coeffs.get(name, default)) * spread(cfg.randomize_coefficients)).clamp(lo, hi)
    m = kind.tensors(params, plant.model, dtype, device)
    coeffs = kind.coefficients(plant.model, n, dtype, device, **coeffs)
    return m, coeffs, cfg.drive_params(spread, n, device, dtype)


def _start(cfg: TaskConfig, mt_length: torch.Tensor, activation: torch.Tensor, m, coeffs, kept: dict) -> tuple:
    """The muscle state and tendon force (N) at rest at an episode's first
    MT length (m) and undriven activation input (the plant family's ``at_rest``).

    Without randomisation every episode starts from the same plant at the
    reference length, so the solve is kept per batch size, device and
    dtype, and served while the MT lengths and activations are equal to its
    own (in ``kept``, the config's :func:`_derived`): it was ~15 ms of one
    env's ~17 ms reset, as long as ~150 of its compiled steps (an episode is
    200).
    """
    fixed = cfg.randomize == 0 and cfg.randomize_coefficients == 0
    key = (mt_length.shape[0], mt_length.device, mt_length.dtype)
    starts = kept.setdefault("starts", {})
    start = starts.get(key)
    if not (fixed and start is not None and torch.equal(start[0], mt_length) and torch.equal(start[1], activation)):
        name = cfg.plant_spec.model
        muscle, force = family(name).at_rest(mt_length, activation, m, name, coeffs)
        start = (mt_length.clone(), activation.clone(), muscle, force)
        if fixed:
            starts[key] = start
    # Copies: a caller may change its state in place, and the next episode must not see it.
    return type(start[2])(*(x.clone() for x in start[2])), start[3].clone()


@torch.no_grad()
def reset(cfg: TaskConfig, gen: torch.Generator, n: int, device, dtype=torch.float32) -> TaskState:
    """N fresh episodes drawn from ``gen``: the muscle at rest, undriven and fresh."""
    t = torch.arange(cfg.episode_steps + cfg.preview_steps + 1, device=device, dtype=dtype) * cfg.control_dt
    choices = torch.tensor(
        cfg.displacement_mm if isinstance(cfg.displacement_mm, tuple) else (cfg.displacement_mm,), dtype=dtype
    )
    displacement = choices[torch.randint(len(choices), (n,), generator=gen)].to(device)[:, None] * 1e-3
    lmt_all = cfg.reference_length + displacement * _smooth(gen, n, t, cfg.length_change_hz, device, dtype)
    kept = _derived(cfg)  # once: the config's repr is most of its cost
    target = _profiles(gen, n, t, cfg, device, dtype) * _reachable_force(cfg, lmt_all, kept)
    lmt = lmt_all[:, : cfg.episode_steps + 1]
    plant_m, plant_c, plant_d = _plant(cfg, gen, n, device, dtype)
    action = torch.zeros(n, len(cfg.drive.action_names), device=device, dtype=dtype)
    drive, rest_coeffs, rest = cfg.drive.at_rest(plant_m, n, plant_c, plant_d, device, dtype)
    muscle, force = _start(cfg, lmt[:, 0], rest, plant_m, rest_coeffs, kept)
    return TaskState(
        muscle,
        drive,
        force,
        action,
        torch.zeros(n, dtype=torch.long, device=device),
        target,
        lmt,
        (plant_m, plant_c, plant_d),
    )


def observe(cfg: TaskConfig, s: TaskState) -> torch.Tensor:
    """(N, observation_size) float32 observations, laid out as
    :attr:`TaskConfig.observation_layout` says."""
    p = cfg.params
    fo = p.max_isometric_force
    rows = torch.arange(s.target.shape[0], device=s.target.device)[:, None]
    cols = s.step[:, None] + torch.arange(cfg.preview_steps + 1, device=s.target.device)
    targets = s.target[rows, cols] / fo
    i = s.step.clamp(max=cfg.episode_steps - 1)
    here = s.mt_length.gather(1, s.step[:, None])[:, 0]
    velocity = (
        s.mt_length.gather(1, (i + 1)[:, None])[:, 0] - s.mt_length.gather(1, i[:, None])[:, 0]
    ) / cfg.control_dt
    obs = torch.cat(
        [
            (s.force / fo)[:, None],
            targets,
            ((here - cfg.reference_length) / LENGTH_SCALE)[:, None],
            (velocity / (p.max_contraction_velocity * p.optimal_fiber_length))[:, None],
            s.previous_action,
        ],
        dim=1,
    )
    return obs.float()


def _loop(body, carry, xs):
    """:func:`~torch._higher_order_ops.scan.scan` as a Python loop over a
    list of tensors ``xs`` (compiled, the steps unroll)."""
    ys = []
    for x in zip(*(t.unbind(0) for t in xs)):
        carry, y = body(carry, x)
        ys.append(y)
    return carry, [torch.stack(column) for column in zip(*ys)]


def _same(t):
    return t


def _bins_major(t):
    """``t``, if an (N, G) tensor, stored as (G, N) (same shape and values):
    a sum over a batch's G bins then runs across environments in vector lanes."""
    return t.T.contiguous().T if isinstance(t, torch.Tensor) and t.dim() == 2 else t


def _stepped_muscle(loop: Callable, layout: Callable = _same):
    """The muscle over a control step's physics steps, each a
    :func:`~aflc_gym.models.newton_step` (no branch on the data), looped by
    ``loop`` (``scan``'s contract), the coefficients in ``layout``; also
    returns which environments were unconverged in a step."""

    def muscle_over(muscle: MuscleState, inputs, dt, m, model, coeffs, iterations):
        lengths, activations, velocity = inputs
        velocity = velocity if model.tendon == "rigid" else None
        coeffs = {key: layout(value) for key, value in coeffs.items()}

        def body(carry, x):
            new, out = newton_step(MuscleState(*carry), x[0], velocity, x[1], dt, m, model, coeffs, iterations)
            return list(new), (out.force, out.unconverged)

        # the state keeps one layout, so that a compiled step is not compiled again for another
        carry, (force, unconverged) = loop(body, list(muscle), [lengths, activations])
        return MuscleState(*(t.contiguous() for t in carry)), force[-1], unconverged.any(0)

    return muscle_over


def _control_step(
    muscle: tuple,
    drive_state,
    action,
    l0,
    l1,
    m,
    coeffs,
    drive_params,
    model,
    drive: Drive,
    substeps: int,
    dt: float,
    muscle_over: Callable,
):
    """One control step of physics: ``substeps`` physics steps of ``dt`` s
    with the action (N, action size) held and the MT length (m) moving
    linearly from ``l0`` to ``l1``. The drive does not depend on the muscle,
    so its steps run first and the muscle's by ``muscle_over`` (a plant
    family's, or :func:`_stepped_muscle`). Returns the muscle
    state, the drive state, the tendon force (N) and which environments
    were unconverged in a step."""
    drive_state, coeffs = drive.control(drive_state, action, coeffs, drive_params, substeps * dt)
    lengths = l0 + (l1 - l0) * (torch.arange(1, substeps + 1, device=l0.device, dtype=l0.dtype)[:, None] / substeps)
    drive_state, activations = drive.steps(drive_state, action, dt, m, drive_params, substeps)
    inputs = (lengths, activations, (l1 - l0) / (substeps * dt))
    muscle, force, unconverged = muscle_over(muscle, inputs, dt, m, model, coeffs, drive.newton_iterations)
    return muscle, drive_state, force, unconverged


def _scan(body, carry, xs):
    """``scan``, with the carry copied: it may not alias its input."""
    from torch._higher_order_ops.scan import scan

    def fresh(carry, x):
        carry, y = body(carry, x)
        return [t.clone() for t in carry], y

    return scan(fresh, carry, xs)


def _step(cfg: TaskConfig, model, s: TaskState, action: torch.Tensor, muscle_over: Callable):
    """:func:`step` with the muscle of :func:`_control_step` by
    ``muscle_over``; also returns which environments were unconverged in a
    physics step."""
    action = action.clamp(0.0, 1.0)
    m, coeffs, drive_params = s.plant
    # A state past its episode (the envs reset theirs) repeats its last
    # step: the compiled kernel's gathers are not bounds-checked.
    i = s.step.clamp(0, cfg.episode_steps - 1)
    l0 = s.mt_length.gather(1, i[:, None])[:, 0]
    l1 = s.mt_length.gather(1, (i + 1)[:, None])[:, 0]
    muscle, drive_state, force, unconverged = _control_step(
        s.muscle,
        s.drive,
        action,
        l0,
        l1,
        m,
        coeffs,
        drive_params,
        model,
        cfg.drive,
        cfg.substeps,
        cfg.physics_dt,
        muscle_over,
    )
    target = s.target.gather(1, (i + 1)[:, None])[:, 0]
    error = (force - target).abs() / cfg.params.max_isometric_force
    reward = -error - cfg.effort_weight * cfg.drive.effort(action)
    new = s._replace(muscle=muscle, drive=drive_state, force=force, previous_action=action, step=i + 1)
    return new, observe(cfg, new), reward, new.step >= cfg.episode_steps, unconverged


def _eager_step(cfg: TaskConfig, model, s: TaskState, action: torch.Tensor):
    """:func:`_step` as eager operations, the muscle by its family's ``muscle_over``."""
    return _step(cfg, model, s, action, family(cfg.plant_spec.model).muscle_over)[:4]


#: The compiled control step. One environment's physics steps are unrolled
#: into one kernel: an iteration of a scan costs more than a step's own
#: arithmetic for one muscle (its tensor handles and buffers), at the price
#: of a longer compile. On CPU it is compiled ahead of time
#: (:class:`~aflc_gym.exported.Exported`, kept on disk): a torch.compile
#: call's guards and wrappers cost more than the step. A batch's physics
#: steps stay a scan: unrolled, its vectorised kernel compiles for too long
#: for what it gains. A batch's scan carries the stimulation drive's bins
#: bin-major (:func:`_bins_major`), so that a sum over bins runs across
#: environments in vector lanes; one env's unrolled steps keep the rows, as
#: they ran slower so (``aflc-gym env-speed`` measures both).
@functools.cache
def _compiled_step():
    from ..compiled import compiled

    return compiled(
        partial(_step, muscle_over=_stepped_muscle(_scan, _bins_major)),
        lambda cfg, model, s, action: (action, action.shape[0]),
        one=partial(_step, muscle_over=_stepped_muscle(_loop)),
    )


def _fused_step(cfg: TaskConfig, model, s: TaskState, action: torch.Tensor):
    """:func:`_step` as one compiled call (``_compiled_step``): its physics
    steps are :func:`~aflc_gym.models.newton_step`, which runs the drive's
    ``newton_iterations`` Newton iterations and nothing else;
    environments where a physics step did not converge take the control
    step again eagerly. On a torch it was not tested with
    (:func:`~aflc_gym.simulation.compile_supported`), the eager step."""
    if not compile_supported():
        return _eager_step(cfg, model, s, action)
    *result, unconverged = _compiled_step()(cfg, model, s, action)
    # One env's flag is read as it is: any() is an operation (~5 µs).
    if not bool(unconverged if unconverged.numel() == 1 else unconverged.any()):
        return tuple(result)
    index = unconverged.nonzero()[:, 0]
    n = action.shape[0]
    redone = _eager_step(cfg, model, take(s, index), action[index])
    return _map(lambda full, part: full.index_put((index,), part), n, tuple(result), redone)


#: Backends of the task's step. "compile" makes a control step one call (its
#: physics, reward and observation), not hundreds of small operations
#: (``aflc-gym env-speed`` measures both); its first call compiles, once for
#: one environment and once for any other number of them (seconds once
#: torch's disk cache holds it).
STEPS = {"eager": _eager_step, "compile": _fused_step}


def step(
    cfg: TaskConfig, s: TaskState, action: torch.Tensor
) -> tuple[TaskState, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Apply ``action`` (N, action size), clipped to [0, 1], for one control step.

    Returns the new state, its observation (N, observation_size), the
    reward (N,) and ``truncated`` (N,) bool. A state at the end of its
    episode (``step == cfg.episode_steps``; the envs reset it first) repeats
    its last control step. The task is not differentiable: it runs without autograd.
    """
    name = cfg.plant_spec.model
    with torch.no_grad():
        return STEPS[cfg.backend](cfg, family(name).model(name), s, action)


def nominal_plant(cfg: TaskConfig, n: int, device, dtype=torch.float32) -> tuple:
    """The task's own muscle (``cfg.model``, ``cfg.params``, ``cfg.coefficients``,
    the drive's constants, none randomised) as a :class:`TaskState`'s
    ``plant`` for ``n`` environments: the model a controller may know."""
    nominal = replace(cfg, plant=None, randomize=0.0, randomize_coefficients=0.0)
    return _plant(nominal, None, n, device, dtype)


def at_rest_state(cfg: TaskConfig, model: str, plant: tuple, mt_length: torch.Tensor) -> tuple:
    """The undriven muscle ``plant`` (of ``model``) at rest at ``mt_length``
    (N,) m, as an episode starts: its muscle state, drive state and tendon force (N,), N."""
    m, coeffs, drive_params = plant
    n = mt_length.shape[0]
    drive, rest_coeffs, rest = cfg.drive.at_rest(m, n, coeffs, drive_params, mt_length.device, mt_length.dtype)
    muscle, force = family(model).at_rest(mt_length, rest, m, model, rest_coeffs)
    return muscle, drive, force


def predict(
    cfg: TaskConfig, model: str, muscle: MuscleState, drive_state, actions: torch.Tensor, mt_length, plant: tuple
):
    """The task's physics alone over H control steps from ``muscle`` and
    ``drive_state``: what a model-predictive controller shoots through.

    ``actions`` (H, N, action size), clipped to [0, 1] as :func:`step`
    clips them; ``mt_length`` (H + 1, N) m at the control instants (the
    length moves linearly between them); ``plant`` a :class:`TaskState`'s
    plant (tensors, coefficients, drive constants, e.g.
    :func:`nominal_plant`) of the muscle model named ``model``. Returns the
    muscle and drive states after the last step and the tendon force (H, N),
    N, at the end of each step. Differentiable in the actions, MT lengths
    and plant where grad mode is on, as ``simulate`` is (each physics step's
    solution carries the implicit function theorem's gradient)."""
    m, coeffs, drive_params = plant
    kind = family(model)
    muscle_model = kind.model(model)
    forces = []
    for k in range(actions.shape[0]):
        muscle, drive_state, force, _ = _control_step(
            muscle,
            drive_state,
            actions[k].clamp(0.0, 1.0),
            mt_length[k],
            mt_length[k + 1],
            m,
            coeffs,
            drive_params,
            muscle_model,
            cfg.drive,
            cfg.substeps,
            cfg.physics_dt,
            kind.muscle_over,
        )
        forces.append(force)
    return muscle, drive_state, torch.stack(forces)


def _map(fn, n: int, *states):
    """``fn`` over the batched (leading dimension ``n``) tensors of states of
    the same structure; everything else is taken from the first."""
    a = states[0]
    if isinstance(a, torch.Tensor):
        return fn(*states) if a.dim() and a.shape[0] == n else a
    if isinstance(a, CurveBank):  # a batch's curve tables, whatever their shape
        return a
    if isinstance(a, MuscleTensors):  # its curve tables are the batch's
        return a._replace(
            **{f: _map(fn, n, *(getattr(s, f) for s in states)) for f in a._fields if f not in _SHARED_FIELDS}
        )
    if isinstance(a, VexatParams):
        return a.replace(**{f: _map(fn, n, *(getattr(s, f) for s in states)) for f in a.numeric_fields()})
    if isinstance(a, dict):
        return {key: _map(fn, n, *(s[key] for s in states)) for key in a}
    if isinstance(a, tuple):
        items = [_map(fn, n, *parts) for parts in zip(*states)]
        return type(a)(*items) if hasattr(a, "_fields") else tuple(items)
    return a


def merge(mask: torch.Tensor, fresh: TaskState, old: TaskState) -> TaskState:
    """Take ``fresh`` where ``mask`` (N,) is true, ``old`` elsewhere."""
    return _map(lambda a, b: torch.where(mask.reshape(-1, *([1] * (a.dim() - 1))), a, b), mask.shape[0], fresh, old)


def concat(states) -> TaskState:
    """Batches of one config, each of N environments, as one batch in order:
    e.g. episodes drawn under other seeds, displacements or targets (which
    only a reset reads), stepped together. Unbatched parts (a plant that is
    not randomised) are the first batch's."""
    n = states[0].step.shape[0]
    if any(s.step.shape[0] != n for s in states):
        raise ValueError(f"concat takes batches of one size, got {[s.step.shape[0] for s in states]}")
    return _map(lambda *parts: torch.cat(parts), n, *states)


def take(s: TaskState, index: torch.Tensor) -> TaskState:
    """Environments ``index`` (M,) of the batch, as a batch of M: e.g. the
    same episodes repeated, so that controllers are compared on equal terms."""
    return _map(lambda a: a[index], s.step.shape[0], s)
