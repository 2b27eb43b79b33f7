"""Classical controllers for the force-tracking task, batched over environments.

Each controller reads the same observation as the learned policy (see
``aflc_gym.envs.task``) and returns excitations of shape (N, 1):

- ``zero``: no stimulation.
- ``constant``: one excitation for every step (tuned).
- ``pid``: PID on the normalised force error e = target − force, with
  conditional integration (no wind-up while the excitation saturates).
- ``feedforward-pi``: the nominal model inverted for the previewed target at
  the current MT length (static equilibrium, activation ≈ excitation), plus
  PI feedback on the force error.

Gains are tuned by grid search on the training distribution (seeds disjoint
from the evaluation seeds): every grid point runs in its own environment of
one batched vector env, so a whole grid is one rollout (``tune``).

Run ``python agents/baselines.py`` to re-tune; the defaults below are its
output (constant 0.4; PID kp 4, ki 320, kd 0.01; feedforward-PI kp 4, ki 20,
lead 2), printed in the README.
"""
from __future__ import annotations

import argparse
import itertools
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import aflc_gym  # noqa: E402
from aflc_gym.benchmark.pipeline import inverse_activation  # noqa: E402
from aflc_gym.envs.task import LENGTH_SCALE  # noqa: E402

TRAIN_SEEDS = (1, 2, 3)
# Observation layout (aflc_gym.envs.task.observe).
FORCE, TARGET = 0, 1


def _preview(obs, k):
    """Target k control steps ahead; k may be an (N,) array."""
    return obs[np.arange(len(obs)), TARGET + np.asarray(k, dtype=int)]


@dataclass
class Zero:
    name = "zero"

    def reset(self, n):
        pass

    def __call__(self, obs):
        return np.zeros((len(obs), 1), np.float32)


@dataclass
class Constant:
    level: float = 0.4
    name = "constant"

    def reset(self, n):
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

    def reset(self, n):
        self._integral = np.zeros(n)
        self._last = None

    def _feedback(self, error, base):
        derivative = np.zeros_like(error) if self._last is None else (error - self._last) / self.dt
        self._last = error
        u = base + self.kp * error + self.ki * self._integral + self.kd * derivative
        # Integrate only while the output is not saturated against the error.
        free = ~(((u >= 1) & (error > 0)) | ((u <= 0) & (error < 0)))
        self._integral = self._integral + np.where(free, error * self.dt, 0.0)
        return np.clip(u, 0, 1).astype(np.float32)[:, None]

    def __call__(self, obs):
        return self._feedback(obs[:, TARGET] - obs[:, FORCE], 0.0)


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
        self._lref = self.params.reference_mt_length()

    def __call__(self, obs):
        fo = self.params.max_isometric_force
        lmt = self._lref + obs[:, -3] * LENGTH_SCALE
        target = _preview(obs, self.lead) * fo
        ff = inverse_activation(self.model, target, lmt, self.params).numpy()
        return self._feedback(obs[:, TARGET] - obs[:, FORCE], ff)


def rollout(controller, seed, episodes, **env_kwargs):
    """One episode in each of ``episodes`` batched envs: force and target (N)
    and the excitation, each of shape (steps, episodes)."""
    env = aflc_gym.ForceTrackingVectorEnv(episodes, **env_kwargs)
    obs, _ = env.reset(seed=seed)
    controller.reset(episodes)
    fo = env.config.params.max_isometric_force
    force, target, effort = [], [], []
    for _ in range(env.config.episode_steps):
        action = controller(obs)
        obs, _, _, _, info = env.step(action)
        last = info.get("final_obs", obs)
        force.append(last[:, FORCE] * fo)
        target.append(last[:, TARGET] * fo)
        effort.append(np.clip(np.asarray(action, dtype=float).reshape(-1), 0, 1))
    return np.array(force), np.array(target), np.array(effort)


def mean_error(controller, env_kwargs, seeds, n_per_seed):
    """Mean |force − target| / f_o per environment over one episode per seed."""
    fo = aflc_gym.MuscleParams.cat_soleus().max_isometric_force
    errors = [np.abs(f - t).mean(0) / fo for f, t, _ in (rollout(controller, s, n_per_seed, **env_kwargs) for s in seeds)]
    return np.mean(errors, axis=0)


def tune(make, grid: dict, env_kwargs, episodes=16):
    """Grid search: each grid point × ``episodes`` environments in one batch."""
    points = list(itertools.product(*grid.values()))
    n = len(points) * episodes
    gains = {k: np.repeat([p[i] for p in points], episodes) for i, k in enumerate(grid)}
    err = mean_error(make(**gains), env_kwargs, TRAIN_SEEDS, n).reshape(len(points), episodes).mean(1)
    best = int(np.argmin(err))
    return dict(zip(grid, points[best])), float(err[best])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=16, help="episodes per grid point and training seed (default: 16)")
    ap.add_argument("--displacements", nargs="+", type=float, default=[0.0, 1.0, 8.0],
                    help="MT length displacements the episodes draw from, mm (default: 0 1 8)")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be positive")
    torch.set_num_threads(2)
    env_kwargs = {"displacement_mm": tuple(args.displacements)}
    print("tuning on training seeds", TRAIN_SEEDS, "with", env_kwargs)
    grids = [
        ("constant", lambda level: Constant(level), {"level": np.round(np.arange(0.05, 0.8, 0.05), 2)}),
        ("pid", PID, {"kp": [1, 2, 4, 8, 16, 32], "ki": [40, 80, 160, 320, 640, 1280], "kd": [0.0, 0.01, 0.03, 0.1]}),
        ("feedforward-pi", FeedforwardPI, {"kp": [2, 4, 8, 16, 32], "ki": [0, 20, 80, 320, 1280], "lead": [1, 2, 3]}),
    ]
    for name, make, grid in tqdm(grids, desc="tuning", unit="controller"):
        gains, err = tune(make, grid, env_kwargs, args.episodes)
        tqdm.write(f"{name}: {gains}  mean error {err:.4f} f_o")


if __name__ == "__main__":
    main()
