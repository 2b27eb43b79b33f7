"""Evaluate controllers of both tracking tasks on fixed suites.

    python agents/evaluate.py                                  # shipped checkpoints + every baseline, both tasks
    python agents/evaluate.py --checkpoint runs/ppo runs/sac   # your runs (each on the task it was trained on)
    python agents/evaluate.py --env stimulation                # one task

The suite: every target kind (step, ramp, sine, smooth), MT length held still
or moved by 1 mm and 8 mm, on the default plant (the task's ``aflc1`` cat
soleus) and on a different plant (``millard-variant``: the Millard model, no
coupling, with a 10 % longer optimal fiber length, 20 % slower fibers and a
softer tendon). Each condition has ``--episodes`` episodes per seed in
``--seeds`` (default 101 and 102: held out from training, seed 0, and from
the baselines' tuning seeds 1-3): those of a batched env of that many
episodes reset with that seed. Every controller, condition, seed and
episode of a plant runs as one batch of the native vector env
(:func:`suite_batch`; 3 840 envs per plant by default), each controller
acting on its own part, with the default eager step.

The stimulation suite (``StimulationTracking-v0``, 60 s episodes): every
target kind mixed in one batch (each episode draws one), MT length still or
moved by 1 mm and 8 mm, ``--episodes`` episodes per seed, on the default
plant. Each condition is reported over the whole episode and over its fresh
first half and fatigued second half (fatigue is hidden state: it builds over
the episode).

Writes ``eval.csv`` (env, controller, plant, displacement_mm, period:
episode, first half or second half; rmse_percent: RMS of force − target in
% of f_o; effort: mean squared excitation, or mean delivered charge rate /
max rate × recruitment) and ``episodes_<controller>.png`` under ``--out``,
and prints the tables (also written as ``tables/*.md``, with the run's
``run.json``: see ``aflc_gym.results``). Each finished batch's result is kept in
``--out``/rollouts, named by a hash of everything that determines it (the
controllers with their gains or checkpoints, plant, conditions, seeds,
episodes, backend, env keywords): ``--resume`` takes those and runs only the
rest, so an interrupted evaluation loses at most the batch it was in.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import pickle
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import aflc_gym
from aflc_gym.cache import part_path, written_beside
from aflc_gym.curves import TendonForceLengthCurve
from aflc_gym.envs import Plant
from aflc_gym.results import writable_dir
from aflc_gym.envs import task
from aflc_gym.envs.force_tracking import VECTOR_ENVS, record
from aflc_gym.envs.task import TARGET_KINDS, StimulationConfig, TaskConfig
from aflc_gym.results import write_run

import baselines
import train

CHECKPOINTS = [
    Path(__file__).resolve().parent / "checkpoints" / name
    for name in ("ppo", "sac", "stim-ppo", "stim-ppo-stack4", "stim-recurrent-ppo", "stim-residual-ppo")
]
SEEDS = (101, 102)
DISPLACEMENTS = (0.0, 1.0, 8.0)
BACKEND = "eager"
PLANTS = {
    "default": None,
    "millard-variant": Plant(
        "millard",
        aflc_gym.MuscleParams.cat_soleus(
            optimal_fiber_length=0.038 * 1.1,
            max_contraction_velocity=4.65 * 0.8,
            tendon_force_length=TendonForceLengthCurve(stiffness_at_one_norm_force=25.0),
        ),
    ),
}


#: Each task's baselines, by name, in the order the tables list them (the oracle last: it is a bound).
BASELINES = {
    "force": {
        c.name: c
        for c in (
            baselines.PID,
            baselines.FeedforwardPI,
            baselines.MPC,
            baselines.Constant,
            baselines.Zero,
            baselines.OracleMPC,
        )
    },
    "stimulation": {
        c.name: c
        for c in (
            baselines.StimPID,
            baselines.StimRecruitmentPID,
            baselines.StimFeedforwardPI,
            baselines.StimConstant,
            baselines.StimMPC,
            baselines.StimOracleMPC,
        )
    },
}
#: Baselines run only when ``--baselines`` names them: on the default
#: stimulation suite each MPC adds 4-5 minutes on 2 cores (3000 control
#: steps, each a planned step's forward and backward passes twice and the
#: model's own step), where the whole default evaluation takes about 4.
OPT_IN = ("stim-mpc", "stim-oracle-mpc")


class Learned:
    """A trained SB3 policy with its observation normaliser, fed the last
    ``frame_stack`` observations as SB3's ``VecFrameStack`` stacks them (zeros
    before the episode's first; every episode of a suite starts together). A
    recurrent policy carries its LSTM state from zeros at the episodes' start."""

    def __init__(self, path: Path):
        args = json.loads((path / "args.json").read_text())
        self.env = args.get("env", "force")
        self.frame_stack = args.get("frame_stack", 1)
        stacked = f"-stack{self.frame_stack}" if self.frame_stack > 1 else ""
        # A policy that corrects a baseline (train.Residual) runs it beside itself.
        self.base = train.RESIDUAL_BASES[args["residual"]]() if args.get("residual") else None
        self.scale = args.get("residual_scale")
        name = ("residual-" if self.base else "") + args["algo"] + stacked
        self.name = name if self.env == "force" else f"stim-{name}"
        self.model = train.ALGOS[args["algo"]].cls.load(path / "model.zip", device="cpu")
        norm = (path / "vecnormalize.pkl").read_bytes()
        self.norm = pickle.loads(norm)
        self._digest = hashlib.sha256((path / "model.zip").read_bytes() + norm).hexdigest()[:16]

    def __repr__(self):  # what a kept rollout of this policy is keyed on: the trained files, not where they are
        return f"Learned({self.name}, sha256 {self._digest})"

    def reset(self, n, config, episodes=None):
        seen = config.observation_size + (len(config.drive.action_names) if self.base else 0)
        self.frames = np.zeros((n, self.frame_stack * seen), np.float32)
        # A recurrent policy's LSTM state, from zeros at the episodes' start (the others ignore it).
        self.memory, self.starts = None, np.ones(n, bool)
        if self.base:
            self.base.reset(n, config, episodes)

    def __call__(self, obs):
        base = self.base(obs) if self.base else None
        seen = obs if base is None else np.concatenate([obs, base], 1)
        self.frames = np.concatenate([self.frames[:, seen.shape[1] :], seen], 1)
        action, self.memory = self.model.predict(
            self.norm.normalize_obs(self.frames), state=self.memory, episode_start=self.starts, deterministic=True
        )
        self.starts = np.zeros_like(self.starts)
        return action if base is None else train.corrected(base, action, self.scale)


def kept(folder: Path, resume: bool, key: dict, compute) -> dict:
    """``compute()``'s arrays, saved in ``folder`` under a name hashed from
    ``key`` when it returns; with ``resume``, read from that file instead
    where it exists."""
    path = part_path(folder, key, ".npz")
    if resume and path.is_file():
        with np.load(path) as saved:
            return {k: saved[k] for k in saved.files if k != "key"}
    result = compute()
    with written_beside(path) as tmp:
        np.savez(tmp, key=json.dumps(key, default=repr), **result)
    return result


def suite_batch(controllers, env: str, conditions, seeds, episodes, bar, traced=(), **task_kwargs) -> dict:
    """Every controller on every condition and seed, as one batch of the
    native vector env of task ``env``: the episodes of each (condition, seed)
    are those of ``episodes`` envs reset with that seed under that condition
    (``conditions``: env keywords that only a reset reads, such as the
    displacement and the targets), repeated for each controller, which acts
    on its own part of the batch. ``task_kwargs``: the keywords every
    condition shares (the plant, the backend, ...).

    Returns force, target (N) and effort, each (steps, controllers,
    conditions, seeds, episodes), and for each index (condition, seed) in
    ``traced``, the :func:`record` of each controller's first episode of it
    after every step but the last (the last would show the next episode),
    (controllers, steps - 1, fields of a record)."""
    block = task.concat(
        [
            baselines.episodes(env, seed, episodes, **task_kwargs, **condition)
            for condition in conditions
            for seed in seeds
        ]
    )
    m = block.step.shape[0]
    venv = VECTOR_ENVS[env](len(controllers) * m, **task_kwargs)
    venv.reset(seed=0)
    venv.state = task.concat([block] * len(controllers))
    cfg = venv.config
    obs = task.observe(cfg, venv.state).numpy()
    for c in controllers:
        c.reset(m, cfg, block)
    fo, at = cfg.params.max_isometric_force, cfg.observation_layout
    first = [[(c * m + (k * len(seeds) + j) * episodes) for c in range(len(controllers))] for k, j in traced]
    force, target, effort, traces = [], [], [], [[[] for _ in controllers] for _ in traced]
    for step in range(cfg.episode_steps):
        action = np.concatenate([c(obs[i * m : (i + 1) * m]) for i, c in enumerate(controllers)])
        obs, _, _, _, info = venv.step(action)
        last = info.get("final_obs", obs)
        force.append(last[:, at["force"]] * fo)
        target.append(last[:, at["target"]] * fo)
        sent = np.clip(np.asarray(action, dtype=np.float32).reshape(len(action), -1), 0, 1)
        effort.append(cfg.drive.effort(torch.from_numpy(sent)).numpy())
        if step < cfg.episode_steps - 1:
            for rows, kept_rows in zip(first, traces):
                for i, trace in zip(rows, kept_rows):
                    trace.append(record(cfg, venv.state, i))
        bar.update()
    shape = (cfg.episode_steps, len(controllers), len(conditions), len(seeds), episodes)
    return {
        "force": np.array(force).reshape(shape),
        "target": np.array(target).reshape(shape),
        "effort": np.array(effort).reshape(shape),
        **{f"trace_{k}_{j}": np.array(t) for (k, j), t in zip(traced, traces)},
    }


def _key(env, controllers, conditions, seeds, episodes, backend, task_kwargs, **more) -> dict:
    """What determines a suite batch's result (:func:`kept`): the controllers as
    their reprs (gains, or a policy's files), ``more`` (the plant)."""
    return {
        "env": env,
        "controllers": [repr(c) for c in controllers],
        **more,
        "conditions": conditions,
        "seeds": seeds,
        "episodes": episodes,
        "backend": backend,
        "task": task_kwargs,
    }


def evaluate(
    controllers,
    seeds=SEEDS,
    episodes=32,
    out: Path = Path("results/eval"),
    plants=PLANTS,
    displacements=DISPLACEMENTS,
    targets=TARGET_KINDS,
    backend=BACKEND,
    resume=False,
    **task_kwargs,
):
    """The force suite's rows, and episode plots; ``task_kwargs``: further
    ForceTracking keywords. Each plant is one batch (:func:`suite_batch`),
    kept under ``out``/rollouts (see :func:`kept`)."""
    out.mkdir(parents=True, exist_ok=True)
    fo = aflc_gym.MuscleParams.cat_soleus().max_isometric_force
    conditions = [{"displacement_mm": d, "targets": (kind,)} for d in displacements for kind in targets]
    steps = TaskConfig(**task_kwargs).episode_steps
    bar = tqdm(total=len(plants) * steps, desc="evaluate", unit="step")
    rows, examples = [], {}
    for done, (plant_name, plant) in enumerate(plants.items(), 1):
        bar.set_postfix_str(f"{plant_name} plant: {len(controllers)} controllers x {len(conditions)} conditions")
        key = _key("force", controllers, conditions, seeds, episodes, backend, task_kwargs, plant=repr(plant))

        def run():
            r = suite_batch(
                controllers, "force", conditions, seeds, episodes, bar, plant=plant, backend=backend, **task_kwargs
            )
            return {
                "sq": ((r["force"] - r["target"]) ** 2).mean((0, 3, 4), dtype=np.float64),  # (controllers, conditions)
                "effort": r["effort"].mean((0, 3, 4), dtype=np.float64),
                "force": r["force"][:, :, :, 0, 0],  # each condition's first episode of the first seed, for the plots
                "target": r["target"][:, :, :, 0, 0],
            }

        r = kept(out / "rollouts", resume, key, run)
        bar.update(done * steps - bar.n)  # a kept batch did not step
        for i, c in enumerate(controllers):
            for d in displacements:
                mine = [k for k, cond in enumerate(conditions) if cond["displacement_mm"] == d]
                rmse = 100 * np.sqrt(r["sq"][i, mine].mean()) / fo
                rows.append(("force", c.name, plant_name, d, "episode", rmse, float(r["effort"][i, mine].mean())))
            if plant_name == next(iter(plants)):
                examples[c.name] = [
                    (f"{cond['targets'][0]}, {cond['displacement_mm']:g} mm", r["force"][:, i, k], r["target"][:, i, k])
                    for k, cond in enumerate(conditions)
                ]
    bar.close()
    _plots(examples, out, next(iter(plants)), seeds[0])
    names = [c.name for c in controllers]
    return sorted(rows, key=lambda row: names.index(row[1]))  # by controller, then plant and displacement


def evaluate_stimulation(
    controllers,
    seeds=SEEDS,
    episodes=32,
    out: Path = Path("results/eval"),
    displacements=DISPLACEMENTS,
    backend=BACKEND,
    resume=False,
    **task_kwargs,
):
    """The stimulation suite's rows, and an episode plot per controller (the
    first episode of the first seed at 1 mm, or the first displacement);
    ``task_kwargs``: further StimulationTracking keywords (e.g. a shorter
    ``episode_steps``). The suite is one batch (:func:`suite_batch`), kept
    under ``out``/rollouts (see :func:`kept`)."""
    out.mkdir(parents=True, exist_ok=True)
    fo = aflc_gym.MuscleParams.cat_soleus().max_isometric_force
    conditions = [{"displacement_mm": d} for d in displacements]
    shown = list(displacements).index(1.0) if 1.0 in displacements else 0
    steps = StimulationConfig(**task_kwargs).episode_steps
    bar = tqdm(total=steps, desc="evaluate stimulation", unit="step")
    bar.set_postfix_str(f"{len(controllers)} controllers x {len(conditions)} displacements x {len(seeds)} seeds")
    key = _key("stimulation", controllers, conditions, seeds, episodes, backend, task_kwargs)

    def run():
        r = suite_batch(
            controllers, "stimulation", conditions, seeds, episodes, bar, [(shown, 0)], backend=backend, **task_kwargs
        )
        # per step, over the seeds and episodes: (steps, controllers, displacements)
        return {
            "sq": ((r["force"] - r["target"]) ** 2).mean((3, 4), dtype=np.float64),
            "effort": r["effort"].mean((3, 4), dtype=np.float64),
            "trace": r[f"trace_{shown}_0"],
        }

    r = kept(out / "rollouts", resume, key, run)
    bar.update(steps - bar.n)  # a kept batch did not step
    bar.close()
    rows = []
    half = steps // 2
    for i, c in enumerate(controllers):
        for k, d in enumerate(displacements):
            err, eff = r["sq"][:, i, k], r["effort"][:, i, k]
            for period, part in (
                ("episode", slice(None)),
                ("first half", slice(None, half)),
                ("second half", slice(half, None)),
            ):
                rows.append(
                    (
                        "stimulation",
                        c.name,
                        "default",
                        d,
                        period,
                        100 * np.sqrt(err[part].mean()) / fo,
                        float(eff[part].mean()),
                    )
                )
    _stim_plots(controllers, rows, r["trace"], out, seeds[0], displacements[shown])
    return rows


def _stim_figure(named_traces, path: Path, title: str):
    """Stimulation episodes (``named_traces``: (name, trace) pairs, a trace as
    :func:`record` rows): target and force in a panel per controller, then
    each one's rate, recruitment and hidden fatigued fraction in shared panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(named_traces)
    fig, axes = plt.subplots(n + 3, 1, figsize=(10, 4 + 2.5 * n), sharex=True, height_ratios=[3] * n + [1, 1, 1])
    for k, (name, trace) in enumerate(named_traces):
        time, target, force, rate, recruitment, fatigued = trace.T
        axes[k].plot(time, target, "k--", lw=1, label="target", zorder=3)  # above a force that pulses
        axes[k].plot(time, force, f"C{k}", lw=1, label=f"force, {name}")
        axes[k].set_ylabel("tendon force (N)", fontsize=8)
        axes[k].legend(loc="upper right", fontsize=7)
        for ax, y in zip(axes[n:], (rate, recruitment, fatigued)):
            ax.plot(time, y, f"C{k}", lw=1, label=name)
    for ax, label in zip(axes[n:], ("rate (Hz)", "recruitment", "fatigued fraction\n(hidden)")):
        ax.set_ylabel(label, fontsize=8)
    if n > 1:
        axes[n].legend(loc="upper right", fontsize=7)
    axes[n + 1].set_ylim(0, 1.05)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _stim_plots(controllers, rows, traces, out: Path, seed: int, displacement: float):
    """``episodes_<controller>.png`` for each controller: the shown episode;
    and ``episodes_learned_vs_best.png``: the learned policy's and the
    baseline's of the lowest episode-mean RMSE, one above the other."""
    plant = f"simulated plant: Hatze calcium, Xia & Frey-Law flows; seed {seed}, {displacement:g} mm"
    for c, trace in zip(controllers, traces):
        _stim_figure([(c.name, trace)], out / f"episodes_{c.name}.png", f"{c.name} on StimulationTracking-v0 ({plant})")
    learned = [i for i, c in enumerate(controllers) if isinstance(c, Learned)]
    others = [i for i, c in enumerate(controllers) if not isinstance(c, Learned)]
    if not learned or not others:
        return
    mean = {c.name: np.mean([r[5] for r in rows if r[1] == c.name and r[4] == "episode"]) for c in controllers}
    pair = [min(group, key=lambda i: mean[controllers[i].name]) for group in (learned, others)]
    _stim_figure(
        [(f"{controllers[i].name} (episode mean {mean[controllers[i].name]:.2f} % f_o)", traces[i]) for i in pair],
        out / "episodes_learned_vs_best.png",
        f"The learned policy and the best baseline on one StimulationTracking-v0 episode ({plant})",
    )


def write_csv(rows, out: Path):
    with written_beside(out / "eval.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["env", "controller", "plant", "displacement_mm", "period", "rmse_percent", "effort"])
        w.writerows((env, c, p, f"{d:g}", period, f"{r:.3f}", f"{e:.4f}") for env, c, p, d, period, r, e in rows)


def _plots(examples, out: Path, plant: str, seed: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for name, episodes in examples.items():
        shown = episodes[:: max(1, len(episodes) // 6)][:6]
        fig, axes = plt.subplots(2, 3, figsize=(12, 5), sharex=True)
        for ax, (label, f, t) in zip(axes.flat, shown):
            time = np.arange(1, len(f) + 1) * 0.01
            ax.plot(time, t, "k--", label="target")
            ax.plot(time, f, "C0", label="force")
            ax.set_title(label, fontsize=9)
        axes[0, 0].legend(fontsize=8)
        for ax in axes[:, 0]:
            ax.set_ylabel("force (N)")
        for ax in axes[-1]:
            ax.set_xlabel("time (s)")
        fig.suptitle(f"{name}: target vs produced force ({plant} plant, seed {seed}, first episode)")
        fig.tight_layout()
        fig.savefig(out / f"episodes_{name}.png", dpi=80)
        plt.close(fig)


def table(rows) -> str:
    """The force-tracking rows as a markdown table: a column per plant and displacement."""
    rows = [r[1:4] + r[5:] for r in rows if r[0] == "force"]
    plants = sorted({p for _, p, *_ in rows}, key=list(PLANTS).index)
    disps = sorted({d for _, _, d, *_ in rows})
    head = "| controller | " + " | ".join(f"{p}, {d:g} mm" for p in plants for d in disps) + " | mean | effort |"
    lines = [head, "|---|" + "---|" * (len(plants) * len(disps) + 2)]
    for c in dict.fromkeys(r[0] for r in rows):
        mine = {(p, d): (r, e) for cc, p, d, r, e in rows if cc == c}
        cells = [mine[(p, d)][0] for p in plants for d in disps]
        lines.append(
            f"| {c} | " + " | ".join(f"{x:.2f}" for x in cells) + f" | {np.mean(cells):.2f} | "
            f"{np.mean([e for _, e in mine.values()]):.3f} |"
        )
    return "\n".join(lines)


def stimulation_table(rows) -> str:
    """The stimulation rows as a markdown table: a column per displacement and
    half of the episode, and the delivered charge."""
    rows = [r for r in rows if r[0] == "stimulation"]
    disps = sorted({r[3] for r in rows})
    cols = [(d, period) for d in disps for period in ("first half", "second half")]
    head = (
        "| controller | "
        + " | ".join(f"{d:g} mm, {'fresh' if p == 'first half' else 'fatigued'}" for d, p in cols)
        + " | episode mean | charge |"
    )
    lines = [head, "|---|" + "---|" * (len(cols) + 2)]
    for c in dict.fromkeys(r[1] for r in rows):
        mine = {(d, p): (r, e) for _, cc, _, d, p, r, e in rows if cc == c}
        whole = [mine[(d, "episode")] for d in disps]
        lines.append(
            f"| {c} | "
            + " | ".join(f"{mine[k][0]:.2f}" for k in cols)
            + f" | {np.mean([r for r, _ in whole]):.2f} | {np.mean([e for _, e in whole]):.3f} |"
        )
    return "\n".join(lines)


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"not JSON ({e}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object of env keywords, got {text!r}")
    return value


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--checkpoint",
        nargs="*",
        type=Path,
        default=CHECKPOINTS,
        help="run folders of trained policies, each evaluated on its task (default: the shipped PPO "
        "checkpoints of both tasks); none: baselines only",
    )
    ap.add_argument(
        "--env",
        nargs="+",
        choices=["force", "stimulation"],
        default=["force", "stimulation"],
        help="tasks to evaluate (default: both)",
    )
    ap.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS), help="evaluation seeds (default: 101 102)")
    baselines.add_threads_argument(ap)
    ap.add_argument("--episodes", type=int, default=32, help="episodes per seed and condition (default: 32)")
    ap.add_argument(
        "--plants",
        nargs="+",
        choices=list(PLANTS),
        default=None,
        help="plants of the force suite (default: all; the stimulation suite has its default plant alone)",
    )
    ap.add_argument(
        "--displacements",
        nargs="+",
        type=float,
        default=list(DISPLACEMENTS),
        help="MT length displacements, mm (default: 0 1 8)",
    )
    ap.add_argument(
        "--targets",
        nargs="+",
        choices=TARGET_KINDS,
        default=None,
        help="target kinds of the force suite (default: all; the stimulation suite mixes all in each batch)",
    )
    ap.add_argument(
        "--env-kwargs",
        type=_json_object,
        default={},
        metavar="JSON",
        help="further env keywords for every task evaluated, as a JSON object, e.g. '{\"fatigue_rate\": 0.01}'",
    )
    ap.add_argument(
        "--backend",
        choices=list(aflc_gym.BACKENDS),
        default=BACKEND,
        help=f"physics backend (default: {BACKEND}; compile compiles each task's batched step first, minutes on 2 cores)",
    )
    ap.add_argument(
        "--out", type=Path, default=Path("results/eval"), help="folder for eval.csv and plots (default: results/eval)"
    )
    ap.add_argument("--no-baselines", action="store_true", help="evaluate only the checkpoints")
    ap.add_argument(
        "--baselines",
        nargs="+",
        metavar="NAME",
        default=None,
        help="the baselines to run (default: every one of each task but the stimulation MPCs: "
        + "; ".join(f"{env}: {' '.join(n for n in names if n not in OPT_IN)}" for env, names in BASELINES.items())
        + f"); the MPC rows cost most of the force suite's time; {' and '.join(OPT_IN)} run only when named "
        "(each adds minutes to the stimulation suite)",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="take the batches an earlier run in --out finished with the same settings (--out/rollouts), run the rest",
    )
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be positive")
    if args.baselines is not None and args.no_baselines:
        ap.error("--baselines and --no-baselines: give one")
    if not args.checkpoint and args.no_baselines:
        ap.error("nothing to evaluate: no --checkpoint and --no-baselines")
    if args.baselines is not None:
        known = {name for env in args.env for name in BASELINES[env]}
        unknown = sorted(set(args.baselines) - known)
        if unknown:
            ap.error(
                f"--baselines: {', '.join(unknown)}: not a baseline of --env {' '.join(args.env)} ({', '.join(sorted(known))})"
            )
    chosen = {
        env: []
        if args.no_baselines
        else [
            make()
            for name, make in BASELINES[env].items()
            if (name not in OPT_IN if args.baselines is None else name in args.baselines)
        ]
        for env in BASELINES
    }
    baselines.use_threads(ap, args.threads)
    if min(args.seeds) < 0:
        ap.error(f"--seeds must be non-negative integers, got {min(args.seeds)}")
    for path in args.checkpoint:
        missing = [f for f in ("args.json", "model.zip", "vecnormalize.pkl") if not (path / f).is_file()]
        if missing:
            ap.error(f"--checkpoint {path}: not a run folder of agents/train.py (no {', '.join(missing)})")
    if args.env == ["stimulation"]:
        given = [flag for flag, value in (("--plants", args.plants), ("--targets", args.targets)) if value is not None]
        if given:
            ap.error(
                f"{' and '.join(given)}: the stimulation suite has one plant and mixes every target kind; "
                "these apply to --env force"
            )
    args.plants = args.plants or list(PLANTS)
    args.targets = args.targets or list(TARGET_KINDS)
    try:
        TaskConfig(displacement_mm=tuple(args.displacements))
    except ValueError as e:
        ap.error(f"--displacements: {e}")
    fixed = sorted({"displacement_mm", "backend", "plant", "targets"} & set(args.env_kwargs))
    if fixed:
        ap.error(
            f"--env-kwargs: {', '.join(fixed)}: set by the suite (--displacements, --backend, --plants, --targets)"
        )
    for env in args.env:
        try:  # the env's own checks: a typo names the closest keyword
            (aflc_gym.StimulationTrackingEnv if env == "stimulation" else aflc_gym.ForceTrackingEnv)(**args.env_kwargs)
        except (TypeError, ValueError) as e:
            ap.error(f"--env-kwargs for --env {env}: {e}")
    writable_dir(args.out)
    learned = [Learned(p) for p in args.checkpoint]
    for env in args.env:
        if not chosen[env] and not any(c.env == env for c in learned):
            ap.error(f"nothing to evaluate on --env {env}: no checkpoint of it, and none of its baselines chosen")
    names = [c.name for c in learned]
    for c, path in zip(learned, args.checkpoint):
        if names.count(c.name) > 1:  # two runs of one algorithm: told apart by their folders
            c.name = f"{c.name} ({Path(path).name})"
    rows, start = [], time.perf_counter()
    try:
        if "force" in args.env:
            controllers = [c for c in learned if c.env == "force"] + chosen["force"]
            rows += evaluate(
                controllers,
                tuple(args.seeds),
                args.episodes,
                args.out,
                {p: PLANTS[p] for p in args.plants},
                tuple(args.displacements),
                tuple(args.targets),
                args.backend,
                args.resume,
                **args.env_kwargs,
            )
        if "stimulation" in args.env:
            controllers = [c for c in learned if c.env == "stimulation"] + chosen["stimulation"]
            rows += evaluate_stimulation(
                controllers,
                tuple(args.seeds),
                args.episodes,
                args.out,
                tuple(args.displacements),
                args.backend,
                args.resume,
                **args.env_kwargs,
            )
    except KeyboardInterrupt:
        raise SystemExit(
            f"\ninterrupted: the finished batches are kept in {args.out / 'rollouts'}; "
            "run again with --resume to run the rest"
        ) from None
    write_csv(rows, args.out)
    tables = {}
    seeds = ", ".join(map(str, args.seeds))
    if "force" in args.env:
        tables["force"] = (
            f"ForceTracking-v0: RMSE, % of f_o (lower is better), seeds {seeds}, {args.episodes} episodes "
            f"per seed and condition; effort: mean squared excitation\n\n{table(rows)}"
        )
    if "stimulation" in args.env:
        tables["stimulation"] = (
            "StimulationTracking-v0 (simulated plant): RMSE, % of f_o (lower is better), fresh first and fatigued "
            f"second half of the episodes, seeds {seeds}, {args.episodes} episodes per seed and condition; charge: mean "
            f"delivered charge (rate / max rate x recruitment)\n\n{stimulation_table(rows)}"
        )
    print("\n" + "\n\n".join(tables.values()))
    write_run(args.out, "python agents/evaluate.py", argv, tables)
    print(
        f"\nwrote eval.csv, episodes_*.png, tables/*.md and run.json to {args.out} in {time.perf_counter() - start:.1f} s"
    )
    return rows


if __name__ == "__main__":
    main()
