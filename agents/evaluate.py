"""Evaluate stimulation controllers on a fixed force-tracking suite.

    python agents/evaluate.py                                  # shipped checkpoint + every baseline
    python agents/evaluate.py --checkpoint runs/ppo runs/sac   # your runs

The suite: every target kind (step, ramp, sine, smooth), MT length held still
or moved by 1 mm and 8 mm, on the default plant (the task's ``aflc1`` cat
soleus) and on a different plant (``millard-variant``: the Millard model, no
coupling, with a 10 % longer optimal fiber length, 20 % slower fibers and a
softer tendon). Each condition runs ``--episodes`` episodes as one batched
env per seed in ``--seeds`` (default 101 and 102: held out from training,
seed 0, and from the baselines' tuning seeds 1-3), with compiled physics.

Writes ``eval.csv`` (controller, plant, displacement_mm, rmse_percent: RMS
of force − target in % of f_o; effort: mean squared excitation) and
``episodes_<controller>.png`` under ``--out``, and prints the table.
"""
from __future__ import annotations

import argparse
import csv
import json
import pickle
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import aflc_gym  # noqa: E402
from aflc_gym.curves import TendonForceLengthCurve  # noqa: E402
from aflc_gym.envs import Plant  # noqa: E402
from aflc_gym.cli import writable_dir  # noqa: E402
from aflc_gym.envs.task import TARGET_KINDS  # noqa: E402

import baselines  # noqa: E402

CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "ppo"
SEEDS = (101, 102)
DISPLACEMENTS = (0.0, 1.0, 8.0)
BACKEND = "compile"
PLANTS = {
    "default": None,
    "millard-variant": Plant("millard", aflc_gym.MuscleParams.cat_soleus(
        optimal_fiber_length=0.038 * 1.1, max_contraction_velocity=4.65 * 0.8,
        tendon_force_length=TendonForceLengthCurve(stiffness_at_one_norm_force=25.0))),
}


class Learned:
    """A trained SB3 policy with its observation normaliser."""

    def __init__(self, path: Path):
        from stable_baselines3 import PPO, SAC

        args = json.loads((path / "args.json").read_text())
        self.name = args["algo"]
        self.model = (PPO if args["algo"] == "ppo" else SAC).load(path / "model.zip", device="cpu")
        self.norm = pickle.loads((path / "vecnormalize.pkl").read_bytes())

    def reset(self, n):
        pass

    def __call__(self, obs):
        return self.model.predict(self.norm.normalize_obs(obs), deterministic=True)[0]


def evaluate(controllers, seeds=SEEDS, episodes=32, out: Path = Path("results/eval"), plants=PLANTS,
             displacements=DISPLACEMENTS, targets=TARGET_KINDS, backend=BACKEND):
    out.mkdir(parents=True, exist_ok=True)
    fo = aflc_gym.MuscleParams.cat_soleus().max_isometric_force
    rows, examples = [], {}
    runs = len(controllers) * len(plants) * len(displacements) * len(targets) * len(seeds)
    bar = tqdm(total=runs, desc="evaluate", unit="rollout")
    for c in controllers:
        for plant_name, plant in plants.items():
            for d in displacements:
                sq, eff = [], []
                for kind in targets:
                    for seed in seeds:
                        bar.set_postfix_str(f"{c.name}, {plant_name}, {d:g} mm, {kind}, seed {seed}")
                        f, t, u = baselines.rollout(c, seed, episodes, targets=(kind,), displacement_mm=d, plant=plant,
                                                    backend=backend)
                        bar.update()
                        sq.append(((f - t) ** 2).mean())
                        eff.append((u**2).mean())
                        if plant_name == next(iter(plants)) and seed == seeds[0]:
                            examples.setdefault(c.name, []).append((f"{kind}, {d:g} mm", f[:, 0], t[:, 0]))
                rows.append((c.name, plant_name, d, 100 * np.sqrt(np.mean(sq)) / fo, float(np.mean(eff))))
    bar.close()
    with open(out / "eval.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["controller", "plant", "displacement_mm", "rmse_percent", "effort"])
        w.writerows((c, p, f"{d:g}", f"{r:.3f}", f"{e:.4f}") for c, p, d, r, e in rows)
    _plots(examples, out, next(iter(plants)), seeds[0])
    return rows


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
    plants = sorted({p for _, p, *_ in rows}, key=list(PLANTS).index)
    disps = sorted({d for _, _, d, *_ in rows})
    head = "| controller | " + " | ".join(f"{p}, {d:g} mm" for p in plants for d in disps) + " | mean | effort |"
    lines = [head, "|---|" + "---|" * (len(plants) * len(disps) + 2)]
    for c in dict.fromkeys(r[0] for r in rows):
        mine = {(p, d): (r, e) for cc, p, d, r, e in rows if cc == c}
        cells = [mine[(p, d)][0] for p in plants for d in disps]
        lines.append(f"| {c} | " + " | ".join(f"{x:.2f}" for x in cells) + f" | {np.mean(cells):.2f} | "
                     f"{np.mean([e for _, e in mine.values()]):.3f} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", nargs="*", type=Path, default=[CHECKPOINT],
                    help="run folders of trained policies (default: the shipped PPO checkpoint); none: baselines only")
    ap.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS), help="evaluation seeds (default: 101 102)")
    ap.add_argument("--episodes", type=int, default=32, help="episodes per seed and condition (default: 32)")
    ap.add_argument("--plants", nargs="+", choices=list(PLANTS), default=list(PLANTS), help="plants (default: all)")
    ap.add_argument("--displacements", nargs="+", type=float, default=list(DISPLACEMENTS),
                    help="MT length displacements, mm (default: 0 1 8)")
    ap.add_argument("--targets", nargs="+", choices=TARGET_KINDS, default=list(TARGET_KINDS),
                    help="target kinds (default: all)")
    ap.add_argument("--backend", choices=list(aflc_gym.BACKENDS), default=BACKEND,
                    help=f"physics backend (default: {BACKEND}; compiling takes 1-2 min per plant and batch size on 2 cores, eager is faster for small runs)")
    ap.add_argument("--out", type=Path, default=Path("results/eval"), help="folder for eval.csv and plots (default: results/eval)")
    ap.add_argument("--no-baselines", action="store_true", help="evaluate only the checkpoints")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be positive")
    if not args.checkpoint and args.no_baselines:
        ap.error("nothing to evaluate: no --checkpoint and --no-baselines")
    writable_dir(args.out)
    torch.set_num_threads(2)
    controllers = [Learned(p) for p in args.checkpoint]
    if not args.no_baselines:
        controllers += [baselines.PID(), baselines.FeedforwardPI(), baselines.Constant(), baselines.Zero()]
    rows = evaluate(controllers, tuple(args.seeds), args.episodes, args.out, {p: PLANTS[p] for p in args.plants},
                    tuple(args.displacements), tuple(args.targets), args.backend)
    print("\nforce-tracking RMSE, % of f_o (lower is better), seeds", args.seeds, "\n")
    print(table(rows))
    print(f"\nwrote eval.csv and episodes_*.png to {args.out}")
    return rows


if __name__ == "__main__":
    main()
