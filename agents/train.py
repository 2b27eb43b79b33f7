"""Train a policy for a tracking task with stable-baselines3.

    python agents/train.py                      # PPO on ForceTracking-v0, the shipped checkpoint's settings
    python agents/train.py --env stimulation --out runs/stim   # PPO on StimulationTracking-v0
    python agents/train.py --algo sac --out runs/sac
    python agents/train.py --env stimulation --algo recurrent-ppo --out runs/stim-lstm   # an LSTM policy (sb3-contrib)
    python agents/train.py --env stimulation --residual stim-recruitment-pid --residual_scale 0 0.25 \
        --out runs/stim-residual   # corrects the PID's recruitment, at its rate
    python agents/train.py --out runs/ppo --resume   # continue an interrupted run

Every hyperparameter is a field of ``Args`` and a flag of the same name
(``--help`` lists them with their defaults). Observations are normalised by
a running ``VecNormalize`` over a ``VecMonitor`` (episode return and length
in the logs); with ``--frame_stack K`` the policy sees the last K observations
(SB3's ``VecFrameStack``, under the normaliser). With ``--residual NAME`` the
policy corrects a feedback baseline of ``agents/baselines.py`` (``Residual``):
it sees the baseline's action after the observation, and its own action, in
[-1, 1], moves the baseline's by at most ``--residual_scale`` (per action; 0
keeps the baseline's). Every ``checkpoint_every`` steps, on Ctrl-C and at the
end, the model (weights, optimiser, step count), the normaliser and, for SAC, the
replay buffer are written atomically (temporary file, then rename) under
``--out``; the checkpoint before it is kept in ``OUT/previous``.
``--resume`` continues the run in ``--out`` with the arguments recorded in
its ``args.json`` (only ``--total_timesteps`` may change) and appends to its
logs. Logs: TensorBoard and ``progress.csv`` under ``OUT/logs``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from gymnasium import spaces
from tqdm import tqdm

import aflc_gym
from aflc_gym.drives import DRIVES
from aflc_gym.envs.force_tracking import VECTOR_ENVS
from sb3_contrib import RecurrentPPO
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import CSVOutputFormat, Logger, make_output_format
from stable_baselines3.common.vec_env import VecEnvWrapper, VecFrameStack, VecMonitor, VecNormalize

import baselines


#: The feedback baselines a policy may correct (``--residual``), by name: each restarts per episode.
RESIDUAL_BASES = {
    c.name: c
    for c in (
        baselines.PID,
        baselines.FeedforwardPI,
        baselines.StimPID,
        baselines.StimRecruitmentPID,
        baselines.StimFeedforwardPI,
    )
}


def arg(default, help: str):  # noqa: A002 - argparse's word
    return field(default=default, metadata={"help": help})


@dataclass
class Args:
    env: str = arg(
        "force", "the task: force (ForceTracking-v0, excitation) or stimulation (StimulationTracking-v0, pulses)"
    )
    algo: str = arg("ppo", "ppo, sac, or recurrent-ppo (sb3-contrib's RecurrentPPO: PPO with an LSTM policy)")
    total_timesteps: int = arg(10_000_000, "environment steps to train for, in total (on --resume: the new total)")
    num_envs: int = arg(256, "batched environments")
    seed: int = arg(0, "seed of the policy and of the environments")
    device: str = arg("cpu", "torch device the policy trains on")
    env_device: str = arg("cpu", "torch device the muscles are simulated on")
    physics_backend: str = arg("compile", "eager or compile (compiles once per run: ~1 min on 2 cores)")
    model: str = arg(
        "",
        "the task's muscle model: millard, aflc1 or aflc2 for force, or vexat / vexat-rigid (with --physics_backend "
        "eager); hatze for stimulation; empty: the task's own, aflc1 or hatze",
    )
    displacements_mm: tuple = arg((0.0, 1.0, 8.0), "MT length displacements, mm; each episode draws one")
    learning_rate: float = arg(3e-4, "Adam learning rate")
    gamma: float = arg(
        0.98, "discount; 0.98 looks ~50 control steps ahead: 0.5 s at 100 Hz (force), 1 s at 50 Hz (stimulation)"
    )
    net_arch: tuple = arg((128, 128), "hidden layer sizes of policy and value networks")
    frame_stack: int = arg(
        1,
        "observations the policy sees, the latest last (1: the current one); fatigue is hidden, past frames hint at it",
    )
    # PPO
    n_steps: int = arg(64, "PPO: rollout length per environment")
    batch_size: int = arg(4096, "PPO: minibatch size")
    n_epochs: int = arg(5, "PPO: epochs per rollout")
    gae_lambda: float = arg(0.95, "PPO: GAE lambda")
    clip_range: float = arg(0.2, "PPO: clip range")
    ent_coef: float = arg(0.0, "PPO: entropy coefficient")
    lstm_hidden_size: int = arg(64, "recurrent-ppo: LSTM units (its policy and value networks each have one)")
    residual: str = arg(
        "",
        f"a feedback baseline the policy corrects ({', '.join(RESIDUAL_BASES)}), with its tuned gains; "
        "empty: the policy acts alone",
    )
    residual_scale: tuple = arg(
        (0.25,),
        "with --residual: the largest correction of each action, of its range [0, 1]: one value for every action, "
        "or one per action (stimulation: rate, recruitment); 0 sends the baseline's",
    )
    # SAC
    buffer_size: int = arg(300_000, "SAC: replay buffer size, transitions")
    sac_batch_size: int = arg(1024, "SAC: minibatch size")
    train_freq: int = arg(1, "SAC: environment steps (of all envs) between updates")
    gradient_steps: int = arg(8, "SAC: gradient steps per update")
    learning_starts: int = arg(10_000, "SAC: steps before the first update")
    # run
    checkpoint_every: int = arg(1_000_000, "environment steps between checkpoints")
    out: str = arg("runs/ppo", "run folder: checkpoints, args.json, logs")
    resume: bool = arg(False, "continue the run in --out from its checkpoint and args.json")


#: Flags that --resume takes from the command line rather than from args.json.
RESUMABLE = {"total_timesteps", "out", "resume"}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        shown = " ".join(map(str, f.default)) if isinstance(f.default, tuple) else f.default
        help_ = f"{f.metadata['help']} (default: {shown})"
        # SUPPRESS: only flags actually given appear, so --resume can tell them apart.
        if f.type == "bool":
            ap.add_argument(f"--{f.name}", action="store_true", default=argparse.SUPPRESS, help=help_)
        elif f.type == "tuple":
            ap.add_argument(
                f"--{f.name}",
                nargs="+",
                type=float if f.name.endswith(("_mm", "_scale")) else int,
                default=argparse.SUPPRESS,
                help=help_,
            )
        else:
            ap.add_argument(
                f"--{f.name}",
                type={"int": int, "float": float, "str": str}[f.type],
                default=argparse.SUPPRESS,
                help=help_,
            )
    return ap


def _check_device(name: str, value: str) -> str | None:
    try:
        device = torch.device(value)
    except (RuntimeError, TypeError):
        return f"--{name} {value!r} is not a torch device (e.g. cpu, cuda, cuda:1)"
    if device.type == "cuda" and not torch.cuda.is_available():
        return f"--{name} {value}: CUDA is not available in this torch build or on this machine"
    return None


def parse(argv=None) -> Args:
    """Arguments from the command line, or with ``--resume`` from the run's
    ``args.json``; every value is checked before anything is written."""
    ap = _parser()
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in vars(ap.parse_args(argv)).items()}
    if given.get("resume"):
        out = Path(given.get("out", Args.out))
        recorded = out / "args.json"
        if not recorded.is_file():
            ap.error(f"--resume: {recorded} not found; is {out} a run folder?")
        saved = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(recorded.read_text()).items()}
        conflicts = [
            f"--{k} {given[k]!r} (the run has {saved.get(k)!r})"
            for k in given
            if k not in RESUMABLE and given[k] != saved.get(k)
        ]
        if conflicts:
            ap.error(
                "--resume continues the run with its recorded arguments; these flags conflict: "
                + "; ".join(conflicts)
                + ". Start a new run with another --out to change them."
            )
        known = {f.name for f in dataclasses.fields(Args)}
        args = Args(**{**{k: v for k, v in saved.items() if k in known}, **given})
    else:
        args = Args(**given)
    problems = [p for p in (_check_device("device", args.device), _check_device("env_device", args.env_device)) if p]
    if args.algo not in ALGOS:
        problems.append(f"--algo must be one of {', '.join(ALGOS)}, got {args.algo!r}")
    for name in (
        "total_timesteps",
        "num_envs",
        "checkpoint_every",
        "n_steps",
        "batch_size",
        "n_epochs",
        "lstm_hidden_size",
        "buffer_size",
        "sac_batch_size",
        "train_freq",
        "gradient_steps",
        "frame_stack",
    ):
        if getattr(args, name) < 1:
            problems.append(f"--{name} must be positive, got {getattr(args, name)}")
    for name, lo, hi, lo_open in (
        ("learning_rate", 0, math.inf, True),
        ("gamma", 0, 1, True),
        ("gae_lambda", 0, 1, False),
        ("clip_range", 0, math.inf, True),
        ("ent_coef", 0, math.inf, False),
        ("learning_starts", 0, math.inf, False),
    ):
        v = getattr(args, name)
        if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
            problems.append(
                f"--{name} must be in {'(' if lo_open else '['}{lo}, {hi}{']' if math.isfinite(hi) else ')'}, got {v}"
            )
    if args.residual:
        task_of = "stimulation" if args.residual.startswith("stim-") else "force"
        if args.residual not in RESIDUAL_BASES:
            problems.append(f"--residual must be one of {', '.join(RESIDUAL_BASES)} or empty, got {args.residual!r}")
        elif task_of != args.env:
            problems.append(f"--residual {args.residual} controls the {task_of} task, not --env {args.env}")
    actions = len(DRIVES[VECTOR_ENVS[args.env].config_class.drive_name].action_names) if args.env in VECTOR_ENVS else 1
    scale = args.residual_scale
    if len(scale) not in {1, actions} or not all(math.isfinite(v) and 0 <= v <= 1 for v in scale) or not any(scale):
        problems.append(
            f"--residual_scale needs {'1 or ' if actions > 1 else ''}{actions} value{'s' if actions > 1 else ''} "
            f"in [0, 1], not all 0, got {' '.join(map(str, scale))}"
        )
    if not args.net_arch or min(args.net_arch) < 1:
        problems.append(f"--net_arch needs positive layer sizes, got {' '.join(map(str, args.net_arch))}")
    if args.env not in VECTOR_ENVS:
        problems.append(f"--env must be one of {', '.join(VECTOR_ENVS)}, got {args.env!r}")
    else:
        try:
            VECTOR_ENVS[args.env].config_class(**task_kwargs(args))
        except (TypeError, ValueError) as e:
            problems.append(f"the task refuses these arguments: {e} (--model, --displacements_mm, --physics_backend)")
    if problems:
        ap.error("; ".join(problems))
    return args


def _atomic(path: Path, write) -> None:
    """``write(tmp)`` then rename onto ``path``: a file is whole or absent.
    The temporary name keeps the suffix, which SB3's savers insist on."""
    tmp = path.with_name(".tmp-" + path.name)
    write(tmp)
    os.replace(tmp, path)


CHECKPOINT_FILES = ("model.zip", "vecnormalize.pkl", "replay_buffer.pkl")


def task_kwargs(args: Args) -> dict:
    """The task's keywords from the arguments (the task's own model unless ``--model``)."""
    return {
        "displacement_mm": args.displacements_mm,
        "backend": args.physics_backend,
        **({"model": args.model} if args.model else {}),
    }


def corrected(base: np.ndarray, correction: np.ndarray, scale) -> np.ndarray:
    """The action sent: the baseline's, moved by the policy's ``correction``
    (clipped to [-1, 1]) times ``scale`` (one per action, or one for all), within the task's [0, 1]."""
    return np.clip(base + np.asarray(scale) * np.clip(correction, -1.0, 1.0), 0.0, 1.0).astype(np.float32)


class Residual(VecEnvWrapper):
    """A policy that corrects a feedback baseline (``base``, a :class:`baselines.PID`):
    it observes the task's observation with the baseline's action after it,
    and acts in [-1, 1] (:func:`corrected`). A correction of zero sends the
    baseline's own action, so training starts from the baseline's control."""

    def __init__(self, venv, base, scale, config):
        self.base, self.scale, self.config = base, scale, config
        inner, k = venv.observation_space, venv.action_space.shape[0]
        seen = spaces.Box(
            np.concatenate([inner.low, np.zeros(k)]).astype(np.float32),
            np.concatenate([inner.high, np.ones(k)]).astype(np.float32),
        )
        super().__init__(venv, seen, spaces.Box(-1.0, 1.0, (k,), np.float32))

    def _seen(self, obs):
        self._base = self.base(obs)
        return np.concatenate([obs, self._base], 1)

    def reset(self):
        obs = self.venv.reset()
        self.base.reset(self.num_envs, self.config)
        return self._seen(obs)

    def step_async(self, actions):
        self.venv.step_async(corrected(self._base, actions, self.scale))

    def step_wait(self):
        obs, reward, done, infos = self.venv.step_wait()
        ended = np.flatnonzero(done)
        if len(ended):
            # The value bootstraps from an ended episode's last observation, which
            # the policy sees with the baseline's action there: a copy's, so that
            # the baseline itself steps once per step (_seen calls it below).
            last = obs.copy()
            last[ended] = [infos[i]["terminal_observation"] for i in ended]
            at_end = copy.deepcopy(self.base)(last)
            for i in ended:
                infos[i]["terminal_observation"] = np.concatenate([last[i], at_end[i]])
            self.base.restart(done)
        return self._seen(obs), reward, done, infos


def make_env(args: Args, training: bool = True):
    venv = aflc_gym.make_sb3_vec_env(args.num_envs, task=args.env, device=args.env_device, **task_kwargs(args))
    venv.seed(args.seed)
    if args.residual:
        venv = Residual(venv, RESIDUAL_BASES[args.residual](), args.residual_scale, venv.env.config)
    venv = VecMonitor(venv)
    if args.frame_stack > 1:
        venv = VecFrameStack(venv, args.frame_stack)
    return VecNormalize(venv, training=training, norm_obs=True, norm_reward=True, gamma=args.gamma)


@dataclass(frozen=True)
class Algo:
    """An algorithm ``--algo`` names: its SB3 class and policy, whether it
    learns in whole rollouts of ``n_steps`` x ``num_envs`` (PPO's flags) or
    from a replay buffer (SAC's), and its policy's own keywords."""

    cls: type
    policy: str
    on_policy: bool
    policy_kwargs: Callable[[Args], dict] = lambda args: {}


ALGOS = {
    "ppo": Algo(PPO, "MlpPolicy", True),
    "sac": Algo(SAC, "MlpPolicy", False),
    "recurrent-ppo": Algo(
        RecurrentPPO, "MlpLstmPolicy", True, lambda args: {"lstm_hidden_size": args.lstm_hidden_size}
    ),
}


def new_model(args: Args, env):
    algo = ALGOS[args.algo]
    common = dict(
        learning_rate=args.learning_rate,
        gamma=args.gamma,
        policy_kwargs={"net_arch": list(args.net_arch), **algo.policy_kwargs(args)},
        seed=args.seed,
        device=args.device,
    )
    if algo.on_policy:
        return algo.cls(
            algo.policy,
            env,
            n_steps=args.n_steps,
            batch_size=args.batch_size,
            n_epochs=args.n_epochs,
            gae_lambda=args.gae_lambda,
            clip_range=args.clip_range,
            ent_coef=args.ent_coef,
            **common,
        )
    return algo.cls(
        algo.policy,
        env,
        buffer_size=args.buffer_size,
        batch_size=args.sac_batch_size,
        train_freq=args.train_freq,
        gradient_steps=args.gradient_steps,
        learning_starts=args.learning_starts,
        **common,
    )


def save_checkpoint(model, env, out: Path) -> None:
    """Write the checkpoint; the one it replaces moves to ``out/previous``."""
    previous = out / "previous"
    if (out / "model.zip").exists():
        previous.mkdir(exist_ok=True)
        for name in CHECKPOINT_FILES:
            if (out / name).exists():
                shutil.copy2(out / name, previous / (".tmp-" + name))
                os.replace(previous / (".tmp-" + name), previous / name)
    _atomic(out / "model.zip", model.save)
    _atomic(out / "vecnormalize.pkl", env.save)
    if isinstance(model, SAC):
        _atomic(out / "replay_buffer.pkl", model.save_replay_buffer)


def load_checkpoint(args: Args, out: Path):
    """The model and normalised env of the checkpoint in ``out``; a broken or
    missing file is named, with the checkpoint to resume from instead."""
    cls = ALGOS[args.algo].cls

    def broken(name, error):
        alt = out / "previous"
        hint = (
            f"The checkpoint before it is in {alt}: copy its files into {out} to resume from there."
            if (alt / "model.zip").exists()
            else "No earlier checkpoint is kept; start a new run (without --resume)."
        )
        return SystemExit(f"error: cannot resume from {out / name}: {type(error).__name__}: {error}. {hint}")

    try:
        env = VecNormalize.load(str(out / "vecnormalize.pkl"), make_env(args).venv)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means the file is broken
        raise broken("vecnormalize.pkl", e) from None
    try:
        model = cls.load(out / "model.zip", env=env, device=args.device)
    except Exception as e:  # noqa: BLE001
        raise broken("model.zip", e) from None
    if not ALGOS[args.algo].on_policy:
        try:
            model.load_replay_buffer(out / "replay_buffer.pkl")
        except Exception as e:  # noqa: BLE001
            raise broken("replay_buffer.pkl", e) from None
    return model, env


class ResumableCSV(CSVOutputFormat):
    """SB3's ``progress.csv``, continued on resume: an existing file keeps its
    header and rows, and PPO's ``time/iterations`` counts from the run's
    start (SB3 restarts it at 1 in every ``learn`` call)."""

    # Not SB3's __init__: it opens the file with "w+", which empties it. The
    # attributes are those it sets; writing is SB3's own.
    def __init__(self, filename: Path, rollout_size: int | None):
        exists = filename.exists() and filename.stat().st_size > 0
        self.file = open(filename, "r+" if exists else "w+")  # noqa: SIM115 - closed by Logger.close
        header = self.file.readline().strip() if exists else ""
        self.keys = header.split(",") if header else []
        self.file.seek(0, os.SEEK_END)
        self.separator, self.quotechar = ",", '"'
        self.rollout_size = rollout_size

    def write(self, key_values, key_excluded, step=0):
        if self.rollout_size and "time/iterations" in key_values:
            key_values = {**key_values, "time/iterations": key_values["time/total_timesteps"] // self.rollout_size}
        super().write(key_values, key_excluded, step)


class Training(BaseCallback):
    """Progress bar, periodic checkpoints, and a clean stop on Ctrl-C."""

    def __init__(self, bar, env, out: Path, every: int):
        super().__init__()
        self.bar, self.env, self.out, self.every = bar, env, out, every
        self.stop = False

    def _on_training_start(self) -> None:
        self.next_save = (self.model.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.n_calls % 20 == 0:
            self.bar.n = self.model.num_timesteps
            self.bar.refresh()
        if self.model.num_timesteps >= self.next_save:
            save_checkpoint(self.model, self.env, self.out)
            self.next_save += self.every
        return not self.stop

    def _on_training_end(self) -> None:
        self.bar.n = self.model.num_timesteps  # the bar ends where training did, at 100 %
        self.bar.refresh()


def main(argv=None) -> Path:
    args = parse(argv)
    out = Path(args.out)
    if args.resume:
        model, env = load_checkpoint(args, out)
    else:
        if (out / "model.zip").exists():
            raise SystemExit(f"error: {out} already holds a run; continue it with --resume, or choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        env = make_env(args)
        model = new_model(args, env)
        _atomic(out / "args.json", lambda p: p.write_text(json.dumps(dataclasses.asdict(args), indent=2)))
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    rollout = args.n_steps * args.num_envs if ALGOS[args.algo].on_policy else None
    model.set_logger(
        Logger(str(logs), [ResumableCSV(logs / "progress.csv", rollout), make_output_format("tensorboard", str(logs))])
    )

    start, t0 = model.num_timesteps, time.perf_counter()
    total = args.total_timesteps
    if rollout and total > start and (total - start) % rollout:
        # PPO learns in whole rollouts: say so before the wait, not after it.
        total = start + math.ceil((total - start) / rollout) * rollout
        print(
            f"--total_timesteps {args.total_timesteps}: PPO trains whole rollouts of --n_steps x --num_envs = "
            f"{rollout} steps, so this run trains to {total}"
        )
    with tqdm(total=total, initial=start, desc=f"{args.algo} training", unit="step") as bar:
        callback = Training(bar, env, out, args.checkpoint_every)

        def interrupt(signum, frame):
            if callback.stop:  # a second Ctrl-C: stop at once
                raise KeyboardInterrupt
            callback.stop = True
            tqdm.write("interrupted: stopping after this step and saving a checkpoint (Ctrl-C again to abort)")

        # Signal handlers can only be set from the main thread (not, say, in a Ray worker thread).
        main_thread = threading.current_thread() is threading.main_thread()
        previous_handler = signal.signal(signal.SIGINT, interrupt) if main_thread else None
        try:
            if model.num_timesteps < args.total_timesteps:
                model.learn(args.total_timesteps - model.num_timesteps, reset_num_timesteps=False, callback=callback)
        finally:
            if main_thread:
                signal.signal(signal.SIGINT, previous_handler)
        save_checkpoint(model, env, out)
    model.logger.close()
    seconds = time.perf_counter() - t0
    _atomic(
        out / "train_time.json",
        lambda p: p.write_text(
            json.dumps(
                {
                    "seconds": seconds,
                    "timesteps": model.num_timesteps,
                    "resumed_from": start,
                    "threads": torch.get_num_threads(),
                }
            )
        ),
    )
    if callback.stop:
        print(
            f"stopped at step {model.num_timesteps}; checkpoint in {out}; continue with: "
            f"python agents/train.py --out {out} --resume"
        )
        raise SystemExit(130)
    print(f"trained {model.num_timesteps - start} steps in {seconds:.0f} s; checkpoint in {out}")
    return out


if __name__ == "__main__":
    main()
