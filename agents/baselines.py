"""Classical controllers for both tracking tasks, batched over environments.

Each controller reads the same observation as the learned policy, where
the env's ``config.observation_layout`` says its quantities are (given at
``reset(n, config, episodes)``, before each batch of episodes; ``episodes``,
the batch's :class:`~aflc_gym.envs.task.TaskState` at its start, is read by
the oracle alone). For
``ForceTracking-v0`` they return excitations of shape (N, 1):

- ``zero``: no stimulation.
- ``constant``: one excitation for every step (tuned).
- ``pid``: PID on the normalised force error e = target − force, with
  conditional integration (no wind-up while the excitation saturates).
- ``feedforward-pi``: the nominal model inverted for the previewed target at
  the current MT length (static equilibrium, activation ≈ excitation), plus
  PI feedback on the force error.
- ``mpc``: model-predictive control through the differentiable core: the
  excitations of the next steps planned by gradient steps through the
  nominal model's physics (:func:`~aflc_gym.envs.task.predict`), with the
  measured force as feedback.
- ``oracle-mpc``: the same on the true plant, knowing its state and the
  MT lengths and targets ahead: an error that can be achieved in each
  condition, to compare every controller with.

For ``StimulationTracking-v0`` they return (rate / max rate, recruitment),
shape (N, 2):

- ``stim-constant``: one rate and recruitment for every step (tuned).
- ``stim-pid``: the PID above on the rate, at a fixed recruitment (tuned).
- ``stim-recruitment-pid``: the PID above on the recruitment, at a fixed rate
  high enough that twitches fuse (tuned).
- ``stim-feedforward-pi``: the AFLC 1 static model inverted for the previewed
  target at the current MT length gives an activation; a rate-to-activation
  map, fitted to the plant's fresh steady state at the reference length
  (``rate_activation_map``), turns it into a rate; PI feedback on the force
  error adds to it; recruitment fixed (tuned). The map is fitted once, on the
  fresh muscle, as a clinician would calibrate a stimulator, so fatigue is
  left to the feedback.
- ``stim-mpc``: ``mpc`` planning (rate, recruitment) through the nominal
  model's drive (pulse train, calcium, fatigue) and muscle; its fatigue is
  its model's prediction under the stimulation the env applied.
- ``stim-oracle-mpc``: the same on the true plant, knowing its state (its
  fatigue included), MT lengths and targets ahead.

Gains are tuned by grid search on the training distribution (seeds disjoint
from the evaluation seeds): every grid point runs in its own environment of
one batched vector env, so a whole grid is one rollout (``tune``).

Run ``python agents/baselines.py`` (``--env stimulation``) to re-tune; the
defaults below are its output, printed in the README: force: constant 0.4;
PID kp 4, ki 320, kd 0.01; feedforward-PI kp 4, ki 20, lead 2 (tuned before
grid points shared their episodes); stimulation, under the evoked fatigue
preset (``--env stimulation --episodes 8 --backend eager``): constant rate
0.4, recruitment 0.8; PID kp 2, ki 0.5, kd 0.02, recruitment 1.0;
recruitment PID kp 4, ki 128, kd 0, rate 0.6 (30 Hz); feedforward-PI kp 2,
ki 0, lead 2, recruitment 1.0.
"""

from __future__ import annotations

import argparse
import functools
import itertools
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

import aflc_gym
from aflc_gym.simulation import inverse_activation
from aflc_gym.envs.force_tracking import VECTOR_ENVS
from aflc_gym.envs import task
from aflc_gym.envs.task import LENGTH_SCALE, StimulationConfig

TRAIN_SEEDS = (1, 2, 3)


@dataclass
class Zero:
    name = "zero"

    def reset(self, n, config, episodes=None):
        pass

    def __call__(self, obs):
        return np.zeros((len(obs), 1), np.float32)


@dataclass
class Constant:
    level: float = 0.4
    name = "constant"

    def reset(self, n, config, episodes=None):
        pass

    def __call__(self, obs):
        return (np.ones(len(obs)) * self.level).astype(np.float32)[:, None]


@dataclass
class PID:
    """u = kp e + ki ∫e dt + kd de/dt, e in units of f_o, dt = control step.

    Gains may be arrays of shape (N,) (one per environment) for tuning."""

    kp: float | np.ndarray = 4.0
    ki: float | np.ndarray = 320.0
    kd: float | np.ndarray = 0.01
    dt: float = 0.01
    name = "pid"

    def reset(self, n, config, episodes=None):
        self._integral = np.zeros(n)
        self._last = None
        self._at = config.observation_layout
        self._lref = config.reference_length  # m: the observed MT length is relative to it

    def _error(self, obs):
        return obs[:, self._at["target"]] - obs[:, self._at["force"]]

    def _preview(self, obs, k):
        """Target (/ f_o) k control steps ahead; k may be an (N,) array."""
        return obs[np.arange(len(obs)), self._at["target"] + np.asarray(k, dtype=int)]

    def _mt_length(self, obs):
        """MT length, m."""
        return self._lref + obs[:, self._at["mt_length"]] * LENGTH_SCALE

    def restart(self, done):
        """The episodes where ``done`` ((N,) bool) start again: their integral and last error are cleared."""
        self._integral = np.where(done, 0.0, self._integral)
        if self._last is not None:
            self._last = np.where(done, np.nan, self._last)

    def _feedback(self, error, base):
        # A NaN last error: the episode has just started again (restart), so no derivative yet.
        derivative = np.zeros_like(error) if self._last is None else np.nan_to_num((error - self._last) / self.dt)
        self._last = error
        u = base + self.kp * error + self.ki * self._integral + self.kd * derivative
        # Integrate only while the output is not saturated against the error.
        free = ~(((u >= 1) & (error > 0)) | ((u <= 0) & (error < 0)))
        self._integral = self._integral + np.where(free, error * self.dt, 0.0)
        return np.clip(u, 0, 1).astype(np.float32)[:, None]

    def __call__(self, obs):
        return self._feedback(self._error(obs), 0.0)


@dataclass
class FeedforwardPI(PID):
    """Inverse nominal model for the target ``lead`` control steps ahead
    (activation lags excitation), plus PI feedback."""

    kp: float | np.ndarray = 4.0
    ki: float | np.ndarray = 20.0
    lead: int = 2
    model: str = "aflc1"
    params: aflc_gym.MuscleParams | None = None
    name = "feedforward-pi"

    def __post_init__(self):
        self.params = self.params or aflc_gym.MuscleParams.cat_soleus()

    def __call__(self, obs):
        fo = self.params.max_isometric_force
        target = self._preview(obs, self.lead) * fo
        ff = inverse_activation(self.model, target, self._mt_length(obs), self.params).numpy()
        return self._feedback(self._error(obs), ff)


@dataclass
class StimConstant:
    rate: float | np.ndarray = 0.4
    recruitment: float | np.ndarray = 0.8
    name = "stim-constant"

    def reset(self, n, config, episodes=None):
        pass

    def __call__(self, obs):
        n = len(obs)
        return np.stack([np.broadcast_to(self.rate, n), np.broadcast_to(self.recruitment, n)], 1).astype(np.float32)


@dataclass
class StimPID(PID):
    """PID on the rate (fraction of the maximum) at a fixed recruitment."""

    kp: float | np.ndarray = 2.0
    ki: float | np.ndarray = 0.5
    kd: float | np.ndarray = 0.02
    recruitment: float | np.ndarray = 1.0
    dt: float = StimulationConfig.control_dt
    name = "stim-pid"

    def __call__(self, obs):
        rate = super().__call__(obs)[:, 0]
        return np.stack([rate, np.broadcast_to(self.recruitment, rate.shape)], 1).astype(np.float32)


@dataclass
class StimRecruitmentPID(PID):
    """PID on the recruitment at a fixed rate, fast enough that twitches fuse:
    the force is then nearly proportional to the recruited fraction."""

    kp: float | np.ndarray = 4.0
    ki: float | np.ndarray = 128.0
    kd: float | np.ndarray = 0.0
    rate: float | np.ndarray = 0.6
    dt: float = StimulationConfig.control_dt
    name = "stim-recruitment-pid"

    def __call__(self, obs):
        recruitment = super().__call__(obs)[:, 0]
        return np.stack([np.broadcast_to(self.rate, recruitment.shape), recruitment], 1).astype(np.float32)


def rate_activation_map(recruitment: float, rates=np.linspace(0.0, 1.0, 41), seconds=1.5):
    """(rates, activations): the AFLC 1 activation that explains the fresh
    plant's mean steady force at each rate (a fraction of the maximum), at
    the reference MT length and the given recruitment. Measured on the task's
    own plant, as a stimulator is calibrated on a patient."""
    dt = StimulationConfig.physics_dt  # force at every physics step: a control step of one
    steps = round(seconds / dt)
    env = aflc_gym.StimulationTrackingVectorEnv(
        len(rates), output="torch", control_dt=dt, physics_dt=dt, episode_steps=steps + 1
    )
    cfg = env.config
    env.reset(seed=0)
    action = torch.tensor(np.stack([rates, np.full_like(rates, recruitment)], 1), dtype=torch.float32)
    force = []
    for k in range(steps):
        env.step(action)
        if k >= steps // 2:
            force.append(env.state.force.double())
    force = torch.stack(force).mean(0)
    lref = torch.full_like(force, cfg.reference_length)
    activation = inverse_activation("aflc1", force, lref, cfg.params).numpy()
    return rates, np.maximum.accumulate(activation)


@functools.cache
def calibrated_map(recruitment: float):
    """:func:`rate_activation_map` at ``recruitment`` on its default rates,
    measured once per process (the controllers that use it share it)."""
    return rate_activation_map(recruitment)


@dataclass
class StimFeedforwardPI(StimPID):
    """AFLC 1 inverted for the target ``lead`` steps ahead, through the
    fitted rate-to-activation map, plus PI feedback on the rate."""

    kp: float | np.ndarray = 2.0
    ki: float | np.ndarray = 0.0
    kd: float | np.ndarray = 0.0
    lead: int = 2
    recruitment: float | np.ndarray = 1.0
    name = "stim-feedforward-pi"

    def __post_init__(self):
        self.params = StimulationConfig().params

    def __call__(self, obs):
        fo = self.params.max_isometric_force
        activation = inverse_activation(
            "aflc1", self._preview(obs, self.lead) * fo, self._mt_length(obs), self.params
        ).numpy()
        recruitment = np.broadcast_to(self.recruitment, activation.shape)
        ff = np.empty_like(activation)
        for r in np.unique(recruitment):
            rates, acts = calibrated_map(float(r))
            here = recruitment == r
            ff[here] = np.interp(activation[here], acts, rates)
        rate = self._feedback(self._error(obs), ff)[:, 0]
        return np.stack([rate, recruitment], 1).astype(np.float32)


def per_env_jacobian(output: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
    """d output[k, n] / d inputs[:, n, :] of every environment n, (N, K,
    steps × size), for ``output`` (K, N) computed from ``inputs`` (steps, N,
    size) with each environment's outputs depending on its own inputs
    alone: one backward pass per output row, not one per environment."""
    rows = [
        torch.autograd.grad(output[k].sum(), inputs, retain_graph=k + 1 < len(output))[0] for k in range(len(output))
    ]
    steps, n, size = inputs.shape
    return torch.stack(rows).permute(2, 0, 1, 3).reshape(n, len(output), steps * size)


@dataclass
class MPC:
    """Model-predictive control through the differentiable core.

    Every control step, the excitations of the next ``horizon`` steps are
    planned to minimise the squared error of the predicted force to the
    previewed targets: ``iterations`` projected Gauss-Newton steps
    (Levenberg-Marquardt, damped by ``damping``) through
    :func:`~aflc_gym.envs.task.predict` on the nominal model (the task's own
    muscle), from the last plan shifted by one step (its new last step, and
    the first plan, from the static inverse of the model). The first is sent.

    - State: the model's own prediction under the excitations the env
      applied (the observation's previous action) and the observed MT
      lengths, from rest at the episode's first length.
    - Feedback: the measured minus the predicted force, held over the
      horizon (an output disturbance), so that a plant other than the model
      is tracked without offset.
    - MT length: the observation's velocity gives the next control
      instant's; beyond it, extrapolated at that velocity.
    - Each Gauss-Newton step is one forward pass of the horizon's physics
      and one backward pass per planned step (the rows of each
      environment's Jacobian).

    On 64 envs of training seed 1, one step damped by 1e-2 tracked closer
    than three gradient steps (with Barzilai-Borwein step sizes: this
    class's earlier planner) at 0, 1 and 8 mm, for half their cost at 768
    envs; damping of 1e-5, 1e-3 and 3e-2 did worse, and two steps (damped
    by 1e-4) better at 8 mm (5.1 against 5.5 % f_o) for the gradient
    planner's cost. Horizons up to 8 did no better than 2 in a first look
    with the gradient planner.
    """

    horizon: int = 2
    iterations: int = 1
    damping: float = 1e-2
    name = "mpc"

    def reset(self, n, config, episodes=None):
        self._cfg, self._at, self._t = config, config.observation_layout, 0
        self._model, self._known, self._plant = self._planned_muscle(n, config, episodes)
        # Excitation below the minimum activation acts as the minimum, and has no gradient.
        self._low = float(self._plant[0].minimum_activation)

    def _planned_muscle(self, n, config, episodes):
        """The muscle planned on: its model's name, its (params, coefficients) and its plant
        (:func:`~aflc_gym.envs.task.predict`'s); here the task's own."""
        return config.model, (config.params, config.coefficients), task.nominal_plant(config, n, "cpu")

    def _feedforward(self, targets, lengths):
        """(steps, N, 1) excitations that hold ``targets`` (steps, N) N at ``lengths`` (steps, N) m
        in static equilibrium: the plan's first guess, away from where the force does not
        move with the excitation (a slack tendon)."""
        params, coefficients = self._known
        a = inverse_activation(self._model, targets.flatten(), lengths.flatten(), params, **coefficients)
        return a.reshape(targets.shape).float()[..., None].clamp(self._low, 1.0)

    def _start(self, mt_length):
        """The model's muscle state, drive state and force (N,) N at the episode's first MT length (N,) m."""
        return task.at_rest_state(self._cfg, self._model, self._plant, mt_length)

    def _ahead(self, obs):
        """MT length (horizon + 1, N) m and targets (horizon, N) N over the plan."""
        cfg, at = self._cfg, self._at
        p = cfg.params
        here = cfg.reference_length + obs[:, at["mt_length"]].double() * LENGTH_SCALE
        velocity = obs[:, at["mt_velocity"]].double() * p.max_contraction_velocity * p.optimal_fiber_length
        k = torch.arange(self.horizon + 1, dtype=torch.float64)[:, None]
        lengths = here + velocity * cfg.control_dt * k
        previews = min(self.horizon, cfg.preview_steps)
        seen = obs[:, at["target"] : at["target"] + 1 + previews].T * p.max_isometric_force  # now, and previewed
        # Past the preview, the last target seen is held.
        targets = torch.cat([seen[1:], seen[-1:].expand(self.horizon - previews, -1)])
        return lengths.float(), targets

    def __call__(self, obs):
        obs = torch.as_tensor(obs)
        cfg = self._cfg
        lengths, targets = self._ahead(obs)
        with torch.no_grad():
            if self._t == 0:
                self._muscle, self._drive, force = self._start(lengths[0])
            else:
                self._muscle, self._drive, force = task.predict(
                    cfg,
                    self._model,
                    self._muscle,
                    self._drive,
                    obs[:, self._at["previous_action"]][None],
                    torch.stack([self._length, lengths[0]]),
                    self._plant,
                )
                force = force[-1]
        disturbance = obs[:, self._at["force"]] * cfg.params.max_isometric_force - force
        if self._t == 0:
            plan = self._feedforward(targets, lengths[1:])
        else:  # the last plan, one step on, and a first guess for its new last step
            plan = torch.cat([self._plan, self._feedforward(targets[-1:], lengths[-1:])])
        plan = self._optimise(plan, lengths, targets, disturbance)
        self._plan, self._length, self._t = plan[1:], lengths[0], self._t + 1
        return plan[0].numpy()

    def _optimise(self, plan, lengths, targets, disturbance):
        """``plan`` (horizon, N, planned values) after the Gauss-Newton steps, within its bounds."""
        fo = self._cfg.params.max_isometric_force
        horizon, n, size = plan.shape
        for _ in range(self.iterations):
            plan = plan.detach().requires_grad_()
            *_, force = task.predict(self._cfg, self._model, self._muscle, self._drive, plan, lengths, self._plant)
            residual = ((force + disturbance - targets) / fo).detach().T  # (N, horizon)
            jacobian = per_env_jacobian(force / fo, plan)
            # Levenberg-Marquardt in its dual form, so that a step with more planned values
            # than residuals (rate and recruitment per step) is the least change that cancels them.
            gram = jacobian @ jacobian.transpose(1, 2) + self.damping * torch.eye(horizon)
            step = jacobian.transpose(1, 2) @ torch.linalg.solve(gram, residual[..., None])
            with torch.no_grad():
                plan = (plan - step.reshape(n, horizon, size).transpose(0, 1)).clamp(self._low, 1.0)
        return plan.detach()


@dataclass
class OracleMPC(MPC):
    """:class:`MPC` on the true plant, knowing everything the episodes hold:
    the plant's own muscle and its exact state, the MT length and the
    targets ahead. Not a controller one could build: its error is one that
    can be achieved in each condition, and so a bound on how far any
    controller is from the best possible. It is not the least possible
    error: a short horizon and few gradient steps are a local optimiser."""

    name = "oracle-mpc"

    def reset(self, n, config, episodes=None):
        if episodes is None:
            raise ValueError("OracleMPC needs the episodes it controls: reset(n, config, episodes)")
        self._episodes = episodes
        super().reset(n, config, episodes)

    def _planned_muscle(self, n, config, episodes):
        plant = config.plant_spec
        return plant.model, (plant.params, plant.coefficients), episodes.plant

    def _start(self, mt_length):
        e = self._episodes
        return e.muscle, e.drive, e.force

    def _ahead(self, obs):
        e, k = self._episodes, self._t + torch.arange(self.horizon + 1)
        # Past the episode's end, its last length and target are held.
        lengths = e.mt_length[:, k.clamp(max=e.mt_length.shape[1] - 1)].T
        targets = e.target[:, k[1:].clamp(max=e.target.shape[1] - 1)].T
        return lengths, targets


@dataclass
class StimMPC(MPC):
    """:class:`MPC` on the stimulation task: each planned step is a (rate /
    max rate, recruitment) pair, and the nominal model's drive (pulse train,
    calcium, fatigue) is planned through with the muscle. The model's fatigue
    is its own prediction under the stimulation the env applied: the hidden
    state a model-based controller estimates, where a PID only reacts to the
    force it costs. A new step's first guess: the static inverse activation
    at the MT length (AFLC 1, as ``stim-feedforward-pi``'s), as a recruitment
    at ``rate`` (fused twitches: force nearly proportional to the recruited
    fraction), scaled by the fresh muscle's activation at ``rate`` and full
    recruitment (:func:`calibrated_map`).

    One step ahead, for cost: a planned control step (8 physics steps of
    drive and muscle, forward and backward) costs about 30 ms of eager
    operations on 2 cores, nearly the same for 16 envs as for 384, and an
    episode has 3000 of them. With two planned values and one residual per
    step, each Gauss-Newton step is the least change of the pair that
    cancels the damped residual. On 16 envs of training seed 1 at 1 mm,
    over their 60 s episodes: two steps damped by 1e-3 tracked 16 %
    closer than two gradient steps (this class's earlier planner) for the
    same cost (1e-4: the same as 1e-3), and one step 26-31 % less close,
    for half the cost. Not tuned further."""

    horizon: int = 1
    iterations: int = 2
    damping: float = 1e-3
    rate: float = StimRecruitmentPID.rate
    name = "stim-mpc"

    def reset(self, n, config, episodes=None):
        super().reset(n, config, episodes)
        self._low = 0.0  # no floor: a rate or recruitment of 0 is no stimulation
        self._full = float(np.interp(self.rate, *calibrated_map(1.0)))

    def _feedforward(self, targets, lengths):
        a = inverse_activation("aflc1", targets.flatten(), lengths.flatten(), self._cfg.params)
        recruitment = (a.reshape(targets.shape).float() / self._full).clamp(0.0, 1.0)
        return torch.stack([torch.full_like(recruitment, self.rate), recruitment], -1)


@dataclass
class StimOracleMPC(StimMPC, OracleMPC):
    """:class:`OracleMPC` on the stimulation task: :class:`StimMPC` on the
    true plant, knowing its state (its fatigue among it), MT lengths and
    targets ahead. A bound on how far a controller is from the best
    possible, not the least possible error. On a plant that is the task's
    own model (no ``randomize``), :class:`StimMPC` predicts the same fatigue,
    so the oracle knows only the lengths and targets ahead besides."""

    name = "stim-oracle-mpc"


def episodes(env: str, seed: int, n: int, **env_kwargs) -> task.TaskState:
    """The state of ``n`` batched envs of task ``env`` just reset with ``seed``:
    the episodes :func:`rollout` runs with that seed."""
    venv = VECTOR_ENVS[env](n, **env_kwargs)
    venv.reset(seed=seed)
    return venv.state


def rollout(controller, seed, episodes, env="force", repeat: int | None = None, bar=None, **env_kwargs):
    """One episode in each of ``episodes`` batched envs of task ``env``:
    force and target (N) and the action's effort (u², or the delivered
    charge), each of shape (steps, episodes). ``repeat``: the first
    ``repeat`` episodes, repeated to fill the batch; ``bar``: a progress
    bar, advanced once per control step."""
    venv = VECTOR_ENVS[env](episodes, **env_kwargs)
    obs, _ = venv.reset(seed=seed)
    if repeat is not None:
        venv.state = task.take(venv.state, torch.arange(episodes) % repeat)
        obs = task.observe(venv.config, venv.state).numpy()
    controller.reset(episodes, venv.config, venv.state)
    fo = venv.config.params.max_isometric_force
    at = venv.config.observation_layout
    force, target, effort = [], [], []
    for _ in range(venv.config.episode_steps):
        action = controller(obs)
        obs, _, _, _, info = venv.step(action)
        last = info.get("final_obs", obs)
        force.append(last[:, at["force"]] * fo)
        target.append(last[:, at["target"]] * fo)
        sent = np.clip(np.asarray(action, dtype=np.float32).reshape(episodes, -1), 0, 1)
        effort.append(venv.config.drive.effort(torch.from_numpy(sent)).numpy())
        if bar is not None:
            bar.update()
    return np.array(force), np.array(target), np.array(effort)


def mean_error(controller, env_kwargs, seeds, n_per_seed, env="force", repeat=None, bar=None):
    """Mean |force − target| / f_o per environment over one episode per seed."""
    fo = aflc_gym.MuscleParams.cat_soleus().max_isometric_force
    errors = [
        np.abs(f - t).mean(0) / fo
        for f, t, _ in (rollout(controller, s, n_per_seed, env, repeat, bar, **env_kwargs) for s in seeds)
    ]
    return np.mean(errors, axis=0)


def tune(make, grid: dict, env_kwargs, episodes=16, env="force"):
    """Grid search: each grid point × ``episodes`` environments in one batch,
    every point on the same ``episodes`` episodes per seed."""
    points = list(itertools.product(*grid.values()))
    n = len(points) * episodes
    gains = {k: np.repeat([p[i] for p in points], episodes) for i, k in enumerate(grid)}
    steps = VECTOR_ENVS[env].config_class(**env_kwargs).episode_steps
    with tqdm(total=len(TRAIN_SEEDS) * steps, desc=f"{len(points)} grid points", unit="step", leave=False) as bar:
        err = mean_error(make(**gains), env_kwargs, TRAIN_SEEDS, n, env, episodes, bar)
    err = err.reshape(len(points), episodes).mean(1)
    best = int(np.argmin(err))
    return dict(zip(grid, points[best])), float(err[best])


GRIDS = {
    "force": [
        ("constant", lambda level: Constant(level), {"level": np.round(np.arange(0.05, 0.8, 0.05), 2)}),
        ("pid", PID, {"kp": [1, 2, 4, 8, 16, 32], "ki": [40, 80, 160, 320, 640, 1280], "kd": [0.0, 0.01, 0.03, 0.1]}),
        ("feedforward-pi", FeedforwardPI, {"kp": [2, 4, 8, 16, 32], "ki": [0, 20, 80, 320, 1280], "lead": [1, 2, 3]}),
    ],
    "stimulation": [
        (
            "stim-constant",
            StimConstant,
            {"rate": np.round(np.arange(0.1, 1.01, 0.1), 2), "recruitment": [0.2, 0.4, 0.6, 0.8, 1.0]},
        ),
        (
            "stim-pid",
            StimPID,
            {"kp": [2, 4, 8, 16, 32], "ki": [0, 0.5, 1, 2, 5], "kd": [0.0, 0.02], "recruitment": [0.6, 0.8, 1.0]},
        ),
        (
            "stim-recruitment-pid",
            StimRecruitmentPID,
            {"kp": [2, 4, 8], "ki": [16, 32, 64, 128, 256], "kd": [0.0], "rate": [0.5, 0.6, 0.8]},
        ),
        (
            "stim-feedforward-pi",
            StimFeedforwardPI,
            {"kp": [1, 2, 4], "ki": [0, 0.5, 1, 2], "lead": [0, 1, 2], "recruitment": [0.6, 0.8, 1.0]},
        ),
    ],
}


def add_threads_argument(ap) -> None:
    """The scripts' ``--threads`` option (:func:`use_threads`)."""
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: torch's own, one per core; 1 where other work shares the cores)",
    )


def use_threads(ap, threads: int | None) -> None:
    """Set torch's threads to ``--threads`` if given (one-line error below 1); else leave torch's own."""
    if threads is None:
        return
    if threads < 1:
        ap.error(f"--threads must be a positive integer, got {threads}")
    torch.set_num_threads(threads)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_threads_argument(ap)
    ap.add_argument("--episodes", type=int, default=16, help="episodes per grid point and training seed (default: 16)")
    ap.add_argument(
        "--displacements",
        nargs="+",
        type=float,
        default=[0.0, 1.0, 8.0],
        help="MT length displacements the episodes draw from, mm (default: 0 1 8)",
    )
    ap.add_argument("--env", choices=list(VECTOR_ENVS), default="force", help="the task (default: force)")
    ap.add_argument(
        "--controllers",
        nargs="+",
        default=None,
        metavar="NAME",
        help="the controllers to tune (default: every one of the task's: "
        + "; ".join(f"{env}: {' '.join(name for name, *_ in grids)}" for env, grids in GRIDS.items())
        + ")",
    )
    ap.add_argument(
        "--backend",
        choices=list(aflc_gym.BACKENDS),
        default="compile",
        help="physics backend (default: compile; compiles once per process, ~1 min)",
    )
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be positive")
    use_threads(ap, args.threads)
    env_kwargs = {"displacement_mm": tuple(args.displacements), "backend": args.backend}
    print("tuning on training seeds", TRAIN_SEEDS, "with", env_kwargs, "on", args.env)
    grids = GRIDS[args.env]
    names = [name for name, *_ in grids]
    unknown = sorted(set(args.controllers or ()) - set(names))
    if unknown:
        ap.error(f"--controllers: {', '.join(unknown)}: not a controller of --env {args.env} ({', '.join(names)})")
    grids = [g for g in grids if args.controllers is None or g[0] in args.controllers]
    for name, make, grid in tqdm(grids, desc="tuning", unit="controller"):
        gains, err = tune(make, grid, env_kwargs, args.episodes, args.env)
        tqdm.write(f"{name}: {gains}  mean error {err:.4f} f_o")


if __name__ == "__main__":
    main()
