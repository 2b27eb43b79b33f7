"""Gymnasium shells over :mod:`aflc_gym.envs.task`: one env, a batched vector env, an SB3 adapter,
for each of the two tasks (``ForceTracking-v0`` and ``StimulationTracking-v0``).

Constructor keywords of ``ForceTracking`` (both envs; units in brackets):

- ``model``: "aflc1" (default), "millard" or "aflc2": the nominal muscle
  model; or "vexat" / "vexat-rigid", the three-filament model
  (:mod:`aflc_gym.vexat`: crossbridge and titin elasticity, force after a
  stretch), eager only and slower per step (``aflc-gym env-speed``'s
  ``vexat:`` rows); its
  excitation reaching activation through its own τ_act 0.113 s and
  τ_deact 0.142 s (the reference's cat soleus), so it is slower to drive.
- ``params``: a single-muscle :class:`~aflc_gym.MuscleParams` (default cat
  soleus), or for a VEXAT model a :class:`~aflc_gym.vexat.VexatParams`.
- ``coefficients``: coupling coefficients of ``model``, e.g. ``{"gamma": 0.2}``
  (VEXAT takes none).
- ``control_dt`` [s]: 0.01. The agent acts at 100 Hz.
- ``physics_dt`` [s]: 0.001. Muscle and activation steps per control step:
  control_dt / physics_dt (10), the benchmark's 1 kHz sampling.
- ``episode_steps``: 200 control steps (2 s), then ``truncated``.
- ``preview_steps``: 5: future target samples in the observation (50 ms).
- ``targets``: subset of ("step", "ramp", "sine", "smooth"); each episode draws one.
- ``displacement_mm`` [mm]: 0 (MT held still); 1 or 8 move it like the benchmark;
  a tuple such as (0, 1, 8) lets each episode draw one.
- ``length_change_hz`` [Hz]: 4: upper band edge of the random length changes.
- ``effort_weight``: 0.01: weight of u² in the reward.
- ``randomize``: 0: relative spread (uniform ±) of f_o, l_opt, l_s and v_max
  per episode; ``randomize_coefficients``: the same for the coupling coefficients.
- ``plant``: an :class:`~aflc_gym.envs.task.Plant` to produce the force
  instead of the nominal model (sim-to-real gap studies).
- ``backend``: "eager" or "compile": a control step (its ten physics
  sub-steps, reward and observation) as one compiled call, much faster
  at every num_envs; the first step compiles, on 2 cores for ~1 min for one
  env (its physics steps unrolled into one kernel, compiled ahead of time
  on CPU and kept in ``$AFLC_GYM_CACHE``, default ``~/.cache/aflc_gym``;
  ~3.5 min for the stimulation task's) and ~1 min for any larger num_envs
  (torch.compile). Later processes load them in seconds.
  ``aflc-gym env-speed`` measures both.

``StimulationTracking`` takes the same keywords, with other defaults, and
these (:class:`~aflc_gym.envs.task.StimulationConfig` describes the plant):

- action: (rate / ``max_rate_hz``, recruitment), both in [0, 1]: the pulse
  rate and the fraction of motor units a pulse excites.
- ``model``: "hatze" (the only one: its activation input is calcium).
- ``control_dt`` [s]: 0.02 (at most one pulse per step at 50 Hz);
  ``physics_dt`` [s]: 0.0025, 8 sub-steps (pulse times and calcium are exact
  at any step; the contraction's force stays within 3e-3 f_o RMS of 0.5 ms
  steps under random actions at a still length, tested); ``episode_steps``: 3000
  (60 s, long enough for fatigue to show); ``preview_steps``: 5 (100 ms).
- ``effort_weight``: 0.01: weight of the delivered charge, rate / max rate ×
  recruitment, in the reward.
- ``max_rate_hz`` [Hz]: 50; ``release_s`` [s]: 0.010, calcium release per
  pulse; ``calcium_rate`` [1/s]: 11.25.
- ``fatigue_rate``, ``recovery_rate`` [1/s]: 0.046 and 1/127, the evoked
  preset (``aflc_gym.drives.FATIGUE_PRESETS``: fitted to Ding et al. 2003's
  model of stimulated quadriceps; at 50 Hz and full recruitment the force
  falls to ~20 % of its peak in an episode); ``**FATIGUE_PRESETS["voluntary"]``
  gives Frey-Law et al. (2012)'s mild ankle rates; ``randomize`` spreads them too.

Fatigue is hidden: the observation shows only its effect on force.

Actions outside [0, 1] are clipped; a NaN or infinite action raises
``ValueError`` and leaves the state as it was. ``device`` is checked when the
env is made (a CUDA device without CUDA raises ``ValueError`` there).
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import math
from typing import TYPE_CHECKING

import numpy as np
import torch
import gymnasium as gym
from gymnasium.vector import AutoresetMode, VectorEnv

from . import task
from .task import StimulationConfig, TaskConfig

if TYPE_CHECKING:
    from .sb3 import SB3VecEnv

_OUTPUTS = {"numpy": lambda t: t.detach().cpu().numpy(), "torch": lambda t: t}


def _spaces(cfg: TaskConfig):
    obs = gym.spaces.Box(-np.inf, np.inf, (cfg.observation_size,), np.float32)
    act = gym.spaces.Box(0.0, 1.0, (len(cfg.drive.action_names),), np.float32)
    return obs, act


def _actions(action, shapes: tuple, size: int, device) -> torch.Tensor:
    """(n, size) float32 actions from an array or tensor of one of ``shapes``, checked
    (the task's step clips them)."""
    if isinstance(action, torch.Tensor):
        if action.shape not in shapes:
            raise ValueError(f"action must have shape {shapes[0]}, got {tuple(action.shape)}")
        if not bool(torch.isfinite(action).all()):
            raise ValueError("action contains NaN or inf; the environment state was left unchanged")
        return action.to(device=device, dtype=torch.float32).reshape(-1, size)
    # An array is checked and shaped in numpy: for one env, a torch
    # operation costs more than the check, and for a few values a numpy
    # ufunc more than math.isfinite (~10 against ~2 µs of a ~110 µs step).
    a = np.asarray(action, dtype=np.float32)
    if a.shape not in shapes:
        raise ValueError(f"action must have shape {shapes[0]}, got {tuple(a.shape)}")
    if not (all(map(math.isfinite, a.flat)) if a.size <= 16 else np.isfinite(a).all()):
        raise ValueError("action contains NaN or inf; the environment state was left unchanged")
    return torch.from_numpy(a.reshape(-1, size)).to(device)


def _check_keywords(env: str, config_class, task_kwargs: dict) -> None:
    """Refuse a keyword ``config_class`` does not take, naming the closest valid one."""
    valid = [f.name for f in dataclasses.fields(config_class) if f.init]
    for key in task_kwargs:
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise TypeError(f"{env}: unknown keyword {key!r}; {hint}valid keywords: {', '.join(valid)}")


def _device(device) -> torch.device:
    """The env's torch device, checked now rather than at the first reset."""
    try:
        d = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device {device!r} is not a torch device (e.g. 'cpu', 'cuda', 'cuda:1')") from None
    if d.type not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r}: the environments run on 'cpu' or 'cuda' (e.g. 'cuda:1'), not {d.type}")
    if d.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"device {device!r}: CUDA is not available (torch {torch.__version__} "
            f"{'has no CUDA support' if torch.version.cuda is None else 'finds no GPU'})"
        )
    if d.type == "cuda" and d.index is not None and d.index >= torch.cuda.device_count():
        raise ValueError(f"device {device!r}: only {torch.cuda.device_count()} CUDA device(s) present")
    return d


#: What a rendered episode shows under the force, per drive: (label, upper
#: limit, the value for environment i of a TaskState).
TRACES = {
    "excitation": (("activation", 1.0, lambda cfg, s, i: float(s.drive[i])),),
    "stimulation": (
        ("rate (Hz)", None, lambda cfg, s, i: float(s.previous_action[i, 0]) * cfg.max_rate_hz),
        ("recruitment", 1.0, lambda cfg, s, i: float(s.previous_action[i, 1])),
        ("fatigued fraction", None, lambda cfg, s, i: 1.0 - float(s.drive.fitness[i].mean())),
    ),
}


def _render(history, cfg: TaskConfig) -> np.ndarray:
    """An RGB frame of target, force and the drive over the episode so far."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, target, force, *drive = (np.array(x) for x in zip(*history))
    traces = TRACES[cfg.drive_name]
    fig, (ax, *axes) = plt.subplots(
        1 + len(traces), 1, figsize=(6, 3 + len(traces)), sharex=True, dpi=80, height_ratios=[3] + [1] * len(traces)
    )
    ax.plot(t, target, "k--", label="target")
    ax.plot(t, force, "C0", label="force")
    ax.set_ylabel("tendon force (N)")
    ax.legend(loc="upper right")
    for k, (axk, (label, top, _), values) in enumerate(zip(axes, traces, drive)):
        axk.plot(t, values, f"C{k + 1}")
        axk.set_ylabel(label)
        axk.set_ylim(0, top if top is not None else max(1e-3, 1.1 * float(np.max(values))))
    axes[-1].set_xlabel("time (s)")
    axes[-1].set_xlim(0, cfg.episode_steps * cfg.control_dt)
    fig.tight_layout()
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]  # the Agg canvas
    plt.close(fig)
    return image


def record(cfg: TaskConfig, s: task.TaskState, i: int = 0):
    """(time s, target N, force N, *TRACES values) of environment ``i`` now:
    one frame of what ``render`` plots."""
    k = int(s.step[i])
    return (
        k * cfg.control_dt,
        float(s.target[i, k]),
        float(s.force[i]),
        *(f(cfg, s, i) for *_, f in TRACES[cfg.drive_name]),
    )


class ForceTrackingVectorEnv(VectorEnv):
    """N force-tracking environments stepped as batched tensor operations.

    Autoreset: ``SAME_STEP``. When an episode ends, ``step`` returns the first
    observation of the next episode, with the last one in
    ``infos["final_obs"]`` (an (N, obs) array, valid where ``infos["_final_obs"]``).
    ``output="torch"`` returns tensors on ``device`` instead of numpy arrays.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"], "render_fps": 10}
    config_class = TaskConfig

    def __init__(
        self,
        num_envs: int = 1,
        device: str | torch.device = "cpu",
        output: str = "numpy",
        render_mode: str | None = None,
        **task_kwargs,
    ):
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if output not in _OUTPUTS:
            raise ValueError(f"output must be one of {', '.join(_OUTPUTS)}, got {output!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        _check_keywords(type(self).__name__, self.config_class, task_kwargs)
        self.config = self.config_class(**task_kwargs)
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.device = _device(device)
        self._history: list = []
        self._out = _OUTPUTS[output]
        self.single_observation_space: gym.spaces.Box
        self.single_action_space: gym.spaces.Box
        self.single_observation_space, self.single_action_space = _spaces(self.config)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._gen = torch.Generator().manual_seed(int(np.random.SeedSequence().generate_state(1)[0]))
        self.state: task.TaskState | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray | torch.Tensor, dict]:
        if seed is not None:
            if not isinstance(seed, int):
                raise TypeError(f"seed must be an int (one seed for the whole batch), got {type(seed).__name__}")
            self._gen.manual_seed(seed)
            self.action_space.seed(seed)
        fresh = task.reset(self.config, self._gen, self.num_envs, self.device)
        mask = None if options is None else options.get("reset_mask")
        if mask is not None and self.state is not None:
            mask = torch.as_tensor(
                np.asarray(mask, dtype=bool) if not isinstance(mask, torch.Tensor) else mask, device=self.device
            )
            fresh = task.merge(mask, fresh, self.state)
        self.state = fresh
        if self.render_mode:
            self._history = [record(self.config, self.state)]
        return self._out(task.observe(self.config, self.state)), {}

    def step(self, actions) -> tuple:
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        n, size = self.num_envs, self.single_action_space.shape[0]
        a = _actions(actions, ((n, size), (n,)) if size == 1 else ((n, size),), size, self.device)
        state, obs, reward, truncated = task.step(self.config, self.state, a)
        infos = {}
        if self.render_mode:
            self._history.append(record(self.config, state))
        if bool(truncated.any()):
            infos = {"final_obs": self._out(obs), "_final_obs": self._out(truncated)}
            state = task.merge(truncated, task.reset(self.config, self._gen, self.num_envs, self.device), state)
            obs = task.observe(self.config, state)
            if self.render_mode and bool(truncated[0]):
                self._history = [record(self.config, state)]
        self.state = state
        terminated = torch.zeros_like(truncated)
        return self._out(obs), self._out(reward.float()), self._out(terminated), self._out(truncated), infos

    def render(self) -> tuple[np.ndarray] | None:
        """``rgb_array``: a frame of environment 0's episode so far (one
        frame, not one per environment: a batch may hold thousands)."""
        if self.render_mode != "rgb_array":
            return None
        if not self._history:
            raise RuntimeError("call reset() before render()")
        return (_render(self._history, self.config),)


class ForceTrackingEnv(gym.Env):
    """One force-tracking environment (the batched task with N = 1).

    ``render_mode="rgb_array"`` renders target and produced force and the
    activation over the episode so far.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    vector_class = ForceTrackingVectorEnv

    def __init__(self, render_mode: str | None = None, **task_kwargs):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        _check_keywords(type(self).__name__, self.vector_class.config_class, task_kwargs)
        self._vec = self.vector_class(1, **task_kwargs)
        self.config = self._vec.config
        self.observation_space = self._vec.single_observation_space
        self.action_space: gym.spaces.Box = self._vec.single_action_space
        self._history: list[tuple] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        obs, _ = self._vec.reset(seed=seed)
        self._history = [record(self.config, self._vec.state)]  # type: ignore[arg-type]  # reset set it
        return np.asarray(obs)[0], {}

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._vec.state is None:
            raise RuntimeError("call reset() before step()")
        # One env's tensors are read by .item() and through numpy: indexing
        # a tensor costs ~3-5 µs, about as much as the kernel's arithmetic.
        if self._vec.state.step.item() >= self.config.episode_steps:
            raise RuntimeError(f"the episode ended (truncated after {self.config.episode_steps} steps); call reset()")
        a = _actions(action, (self.action_space.shape,), self.action_space.shape[0], self._vec.device)
        state, obs, reward, truncated = task.step(self.config, self._vec.state, a)
        self._vec.state = state
        if self.render_mode:
            self._history.append(record(self.config, state))
        return obs.numpy()[0], float(reward.item()), False, bool(truncated.item()), {}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if not self._history:
            raise RuntimeError("call reset() before render()")
        return _render(self._history, self.config)


class StimulationTrackingVectorEnv(ForceTrackingVectorEnv):
    """N stimulation-tracking environments stepped as batched tensor
    operations: ``ForceTrackingVectorEnv`` with the stimulation drive (see
    :class:`~aflc_gym.envs.task.StimulationConfig`)."""

    config_class = StimulationConfig


class StimulationTrackingEnv(ForceTrackingEnv):
    """One stimulation-tracking environment (the batched task with N = 1).

    ``render_mode="rgb_array"`` renders target and produced force, and the
    pulse rate, recruitment and fatigued fraction over the episode so far.
    """

    vector_class = StimulationTrackingVectorEnv


def make_sb3_vec_env(num_envs: int, task: str = "force", **kwargs) -> "SB3VecEnv":
    """A stable-baselines3 ``VecEnv`` backed by one batched vector env of
    ``task``: "force" (ForceTracking) or "stimulation" (StimulationTracking)."""
    if task not in VECTOR_ENVS:
        raise ValueError(f"task must be one of {', '.join(VECTOR_ENVS)}, got {task!r}")
    try:
        from .sb3 import SB3VecEnv  # noqa: PLC0415 - optional extra
    except ModuleNotFoundError as e:
        if (e.name or "").partition(".")[0] != "stable_baselines3":
            raise
        raise ModuleNotFoundError(
            "make_sb3_vec_env needs stable-baselines3; install it with: "
            "pip install 'aflc-gym[rl]' (or pip install stable-baselines3)"
        ) from None
    return SB3VecEnv(VECTOR_ENVS[task](num_envs, output="numpy", **kwargs))


VECTOR_ENVS = {"force": ForceTrackingVectorEnv, "stimulation": StimulationTrackingVectorEnv}


def _default(f: dataclasses.Field):
    """A config field's default value (every field of the configs has one)."""
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()  # type: ignore[operator]  # a field without a default has a factory


def _keywords_in_signature(env_class, config_class) -> None:
    """Show ``config_class``'s fields as ``env_class``'s keywords in its
    signature (``help()``, ``inspect.signature``, IDEs), after its own arguments."""
    own = list(inspect.signature(env_class.__init__).parameters.values())[1:]
    task = [
        inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, annotation=f.type, default=_default(f))
        for f in dataclasses.fields(config_class)
        if f.init
    ]
    env_class.__signature__ = inspect.Signature([p for p in own if p.kind is not p.VAR_KEYWORD] + task)


for _env, _config in (
    (ForceTrackingVectorEnv, TaskConfig),
    (ForceTrackingEnv, TaskConfig),
    (StimulationTrackingVectorEnv, StimulationConfig),
    (StimulationTrackingEnv, StimulationConfig),
):
    _keywords_in_signature(_env, _config)
