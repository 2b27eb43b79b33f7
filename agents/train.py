"""Train a stimulation policy for the force-tracking task with stable-baselines3.

    python agents/train.py                      # PPO, the shipped checkpoint's settings
    python agents/train.py --algo sac --out runs/sac
    python agents/train.py --out runs/ppo --resume   # continue an interrupted run

Every hyperparameter is a field of ``Args`` and a flag of the same name.
Observations are normalised by a running ``VecNormalize``; every
``checkpoint_every`` steps the model (weights, optimiser, step count), the
normaliser and, for SAC, the replay buffer are written atomically (temporary
file, then rename) under ``--out``. ``--resume`` reloads all of them and
continues to ``total_timesteps``. Logs: TensorBoard and CSV under
``OUT/logs``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import aflc_gym  # noqa: E402
from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.logger import configure  # noqa: E402
from stable_baselines3.common.vec_env import VecNormalize  # noqa: E402


@dataclass
class Args:
    algo: str = "ppo"  # "ppo" or "sac"
    total_timesteps: int = 10_000_000
    num_envs: int = 256
    seed: int = 0
    device: str = "cpu"  # where the policy trains
    env_device: str = "cpu"  # where the muscles are simulated
    physics_backend: str = "compile"  # "eager" or "compile" (compiles once, ~20 s)
    model: str = "aflc1"  # the task's muscle model
    displacements_mm: tuple = (0.0, 1.0, 8.0)  # each episode draws one
    learning_rate: float = 3e-4
    gamma: float = 0.98  # discount; 0.98 at 100 Hz looks ~0.5 s ahead
    net_arch: tuple = (128, 128)
    # PPO
    n_steps: int = 64  # rollout length per environment
    batch_size: int = 4096
    n_epochs: int = 5
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    # SAC
    buffer_size: int = 300_000
    sac_batch_size: int = 1024
    train_freq: int = 1
    gradient_steps: int = 8
    learning_starts: int = 10_000
    # run
    checkpoint_every: int = 1_000_000
    out: str = "runs/ppo"
    resume: bool = False


def parse(argv=None) -> Args:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        if f.type == "bool":
            ap.add_argument(f"--{f.name}", action="store_true")
        elif f.type == "tuple":
            ap.add_argument(f"--{f.name}", nargs="+", type=float if f.name.endswith("_mm") else int, default=f.default)
        else:
            ap.add_argument(f"--{f.name}", type={"int": int, "float": float, "str": str}[f.type], default=f.default)
    ns = ap.parse_args(argv)
    args = Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in vars(ns).items()})
    if args.algo not in ("ppo", "sac"):
        ap.error("--algo must be ppo or sac")
    return args


def _atomic(path: Path, write) -> None:
    """``write(tmp)`` then rename onto ``path``: a checkpoint is whole or absent.
    The temporary name keeps the suffix, which SB3's savers insist on."""
    tmp = path.with_name(".tmp-" + path.name)
    write(tmp)
    os.replace(tmp, path)


class Progress(BaseCallback):
    def __init__(self, bar):
        super().__init__()
        self.bar = bar

    def _on_step(self) -> bool:
        self.bar.n = self.model.num_timesteps
        self.bar.refresh() if self.n_calls % 20 == 0 else None
        return True


def make_env(args: Args, training: bool = True):
    venv = aflc_gym.make_sb3_vec_env(args.num_envs, model=args.model, displacement_mm=args.displacements_mm,
                                     backend=args.physics_backend)
    venv.seed(args.seed)
    return VecNormalize(venv, training=training, norm_obs=True, norm_reward=True, gamma=args.gamma)


def new_model(args: Args, env):
    policy_kwargs = {"net_arch": list(args.net_arch)}
    if args.algo == "ppo":
        return PPO("MlpPolicy", env, learning_rate=args.learning_rate, n_steps=args.n_steps, batch_size=args.batch_size,
                   n_epochs=args.n_epochs, gamma=args.gamma, gae_lambda=args.gae_lambda, clip_range=args.clip_range,
                   ent_coef=args.ent_coef, policy_kwargs=policy_kwargs, seed=args.seed, device=args.device)
    return SAC("MlpPolicy", env, learning_rate=args.learning_rate, buffer_size=args.buffer_size, batch_size=args.sac_batch_size,
               train_freq=args.train_freq, gradient_steps=args.gradient_steps, learning_starts=args.learning_starts,
               gamma=args.gamma, policy_kwargs=policy_kwargs, seed=args.seed, device=args.device)


def save_checkpoint(model, env, out: Path) -> None:
    _atomic(out / "model.zip", model.save)
    _atomic(out / "vecnormalize.pkl", lambda p: p.write_bytes(pickle.dumps(env)))
    if isinstance(model, SAC):
        _atomic(out / "replay_buffer.pkl", model.save_replay_buffer)


def load_checkpoint(args: Args, out: Path):
    env = make_env(args)
    saved = pickle.loads((out / "vecnormalize.pkl").read_bytes())
    env.obs_rms, env.ret_rms = saved.obs_rms, saved.ret_rms
    cls = PPO if args.algo == "ppo" else SAC
    model = cls.load(out / "model.zip", env=env, device=args.device)
    if args.algo == "sac":
        model.load_replay_buffer(out / "replay_buffer.pkl")
    return model, env


def main(argv=None) -> Path:
    args = parse(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.resume:
        if not (out / "model.zip").exists():
            raise SystemExit(f"--resume: no checkpoint in {out}")
        model, env = load_checkpoint(args, out)
    else:
        env = make_env(args)
        model = new_model(args, env)
        _atomic(out / "args.json", lambda p: p.write_text(json.dumps(dataclasses.asdict(args), indent=2)))
    model.set_logger(configure(str(out / "logs"), ["csv", "tensorboard"]))

    start, t0 = model.num_timesteps, time.perf_counter()
    with tqdm(total=args.total_timesteps, initial=start, desc=f"{args.algo} training", unit="step") as bar:
        while model.num_timesteps < args.total_timesteps:
            chunk = min(args.checkpoint_every, args.total_timesteps - model.num_timesteps)
            model.learn(chunk, reset_num_timesteps=False, callback=Progress(bar))
            save_checkpoint(model, env, out)
    seconds = time.perf_counter() - t0
    _atomic(out / "train_time.json", lambda p: p.write_text(json.dumps(
        {"seconds": seconds, "timesteps": model.num_timesteps, "resumed_from": start, "threads": torch.get_num_threads()})))
    print(f"trained {model.num_timesteps - start} steps in {seconds:.0f} s; checkpoint in {out}")
    return out


if __name__ == "__main__":
    main()
