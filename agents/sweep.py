"""Sweep agents/train.py over tasks, seeds and hyperparameters with Ray Tune.

    python agents/sweep.py --env force stimulation --seeds 0 1 2 --grid learning_rate=1e-4,3e-4 \\
        --train total_timesteps=1000000 num_envs=64
    python agents/sweep.py --config sweep.yaml          # the same, from a file (keys as the flags)
    python agents/sweep.py --out runs/sweep --resume    # continue an interrupted sweep
    python agents/sweep.py --address auto ...           # on a running Ray cluster

Every trial is one call of ``train.main`` (the same loop, its arguments as
flags), run in its own folder ``OUT/runs/<trial>`` and asking Ray for
``--cpus_per_trial`` CPUs (``--gpus_per_trial`` GPUs); torch in a trial uses
that many threads. The trainer's atomic checkpoints are the trials'
checkpoints: a trial that Ray restarts, or that ``--resume`` finds unfinished,
continues its run with ``train.py --resume``; finished trials are not run
again, also where the sweep was killed after a run finished but before Tune
recorded its result. A trial that fails (a configuration train.py refuses, a crash inside
SB3) is reported with its error and the others go on.

Search space: ``--env`` and ``--seeds`` are grids; ``--grid NAME=V1,V2,...``
adds a grid over a train.py flag; ``--random NAME=LOW:HIGH`` draws a flag
uniformly (``NAME=LOW:HIGH:log`` log-uniformly), ``--samples`` times per grid
point; ``--train NAME=VALUE`` fixes a flag for every trial. The score of a
trial is the mean episode return of its last training rollouts
(``rollout/ep_rew_mean``, from the VecMonitor; higher is better).

Results: ``OUT/sweep.csv`` (one row per trial: its flags, score, time steps,
seconds, Ray node, run folder, status, error) and ``OUT/best.md`` (per task, the flags
whose mean score over seeds is best). Ray is an optional extra: ``pip install
'aflc-gym[ray]'``. By default Ray starts on this machine's CPUs; ``--address
auto`` (or ``RAY_ADDRESS``) joins a cluster started with ``ray start``, whose
nodes must see this repository and ``--out`` at the same paths.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path

from aflc_gym.population import RAY_MISSING, error_text, ray_session

AGENTS = str(Path(__file__).resolve().parent)

#: Columns of sweep.csv after the trial's flags.
RESULT_COLUMNS = ("score", "timesteps", "seconds", "node", "run", "status", "error")


def _value(text: str):
    """A flag value as train.py would read it: int, float, or string."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _pairs(items, kind: str) -> dict:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name or not value:
            raise argparse.ArgumentTypeError(f"--{kind} expects NAME=VALUE, got {item!r}")
        out[name] = value
    return out


def _argv(flags: dict) -> list[str]:
    """train.py's command line for ``flags``."""
    argv = []
    for name, value in flags.items():
        if isinstance(value, bool):
            argv += [f"--{name}"] if value else []
        elif isinstance(value, (list, tuple)):
            argv += [f"--{name}", *map(str, value)]
        else:
            argv += [f"--{name}", str(value)]
    return argv


def _score(run: Path) -> tuple[float, int]:
    """The last mean episode return logged in ``run``, and its time step."""
    score, steps = math.nan, 0
    path = run / "logs" / "progress.csv"
    if path.is_file():
        with path.open() as f:
            for row in csv.DictReader(f):
                if row.get("rollout/ep_rew_mean"):
                    score = float(row["rollout/ep_rew_mean"])
                steps = int(float(row.get("time/total_timesteps") or steps))
    return score, steps


def _finished(run: Path) -> bool:
    """The run trained to its total_timesteps: train.py writes
    train_time.json last, after the final checkpoint and logs."""
    done = run / "train_time.json"
    if not done.is_file():
        return False
    return json.loads(done.read_text())["timesteps"] >= json.loads((run / "args.json").read_text())["total_timesteps"]


def trial(config: dict) -> None:
    """The Tune trainable: one run of train.py with the trial's flags, in
    ``OUT/runs/<trial name>``, which the trainer checkpoints atomically."""
    import ray  # noqa: PLC0415 - inside a Ray worker
    import torch  # noqa: PLC0415
    from ray import tune  # noqa: PLC0415

    sys.path.insert(0, AGENTS)  # a Ray worker runs in its own process, without the script's folder on its path
    import train  # noqa: PLC0415

    torch.set_num_threads(config["threads"])
    run = Path(config["root"]) / "runs" / tune.get_context().get_trial_name()
    started = time.perf_counter()
    if _finished(run):
        # Killed after training but before Tune recorded the result: score
        # the run as it is (train.py --resume would rewrite its last log row).
        argv = None
    elif (run / "model.zip").is_file():
        argv = ["--out", str(run), "--resume"]  # restarted: continue from the trainer's last checkpoint
    else:
        argv = _argv({**config["flags"], "out": str(run)})
        # train.py refuses bad flags with argparse's message on stderr and exit
        # code 2; raise it as this trial's error instead.
        errors = io.StringIO()
        try:
            with contextlib.redirect_stderr(errors):
                train.parse(argv)
        except SystemExit:
            message = errors.getvalue().strip().splitlines()[-1]
            raise ValueError("train.py refused the flags: " + message.split("error: ", 1)[-1]) from None
    if argv is not None:
        train.main(argv)
    score, steps = _score(run)
    tune.report(
        {
            "score": score,
            "timesteps": steps,
            "seconds": time.perf_counter() - started,
            "node": ray.get_runtime_context().get_node_id(),
            "run": str(run),
        }
    )


def search_space(args) -> dict:
    """Tune's param_space: the trial's train.py flags, grids and draws."""
    from ray import tune  # noqa: PLC0415

    flags = {name: _value(v) for name, v in args.train.items()}
    flags["env"] = tune.grid_search(list(args.env))
    flags["seed"] = tune.grid_search(list(args.seeds))
    for name, values in args.grid.items():
        flags[name] = tune.grid_search([_value(v) for v in values.split(",")])
    for name, (low, high, log) in args.random.items():
        flags[name] = tune.loguniform(low, high) if log else tune.uniform(low, high)
    return {"flags": flags, "threads": args.cpus_per_trial, "root": str(Path(args.out).resolve())}


def rows(results) -> list[dict]:
    """One dict per trial: its flags, then RESULT_COLUMNS."""
    out = []
    for r in results:
        m = r.metrics or {}
        out.append(
            {
                **r.config["flags"],
                "score": m.get("score", math.nan),
                "timesteps": m.get("timesteps", ""),
                "seconds": m.get("seconds", ""),
                "node": m.get("node", ""),
                "run": m.get("run", ""),
                "status": "error" if r.error else "done",
                "error": error_text(r.error) if r.error else "",
            }
        )
    return out


def best_table(table: list[dict]) -> str:
    """Markdown: per task, the flags whose mean score over seeds is highest,
    with the number of seeds that finished; flags every trial shares are
    left out."""
    flag_names = [k for k in dict.fromkeys(k for row in table for k in row) if k not in RESULT_COLUMNS]
    varying = [k for k in flag_names if k not in ("env", "seed") and len({str(row.get(k)) for row in table}) > 1]
    groups = defaultdict(list)
    for row in table:
        if row["status"] == "done" and not math.isnan(row["score"]):
            groups[(row["env"], *(str(row.get(k)) for k in varying))].append(row["score"])
    best = {}
    for key, scores in groups.items():
        mean = sum(scores) / len(scores)
        if key[0] not in best or mean > best[key[0]][1]:
            best[key[0]] = (key[1:], mean, len(scores))
    lines = ["| task | mean score (episode return) | seeds | flags |", "|---|---|---|---|"]
    for env, (values, mean, n) in sorted(best.items()):
        shown = " ".join(f"--{k} {v}" for k, v in zip(varying, values))
        lines.append(f"| {env} | {mean:.4g} | {n} | {shown or '(no flag varied)'} |")
    failed = sum(row["status"] == "error" for row in table)
    if failed:
        lines.append(f"\n{failed} of {len(table)} trials failed; their errors are in sweep.csv.")
    return "\n".join(lines)


def write_results(table: list[dict], out: Path) -> None:
    columns = [k for row in table for k in row if k not in RESULT_COLUMNS]
    columns = list(dict.fromkeys(columns)) + list(RESULT_COLUMNS)
    with (out / "sweep.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows(table)
    (out / "best.md").write_text(best_table(table) + "\n")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", help="a YAML file with any of the keys below (env, seeds, grid, random, train, ...)")
    ap.add_argument("--out", default="runs/sweep", help="sweep folder: one folder per trial, sweep.csv, best.md")
    ap.add_argument("--env", nargs="+", default=["force"], help="tasks: force and/or stimulation")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds, one trial each per configuration")
    ap.add_argument("--grid", nargs="+", default=[], metavar="NAME=V1,V2", help="a grid over a train.py flag")
    ap.add_argument(
        "--random",
        nargs="+",
        default=[],
        metavar="NAME=LOW:HIGH[:log]",
        help="a train.py flag drawn uniformly (or log-uniformly) per sample",
    )
    ap.add_argument("--samples", type=int, default=1, help="draws of the --random flags per grid point")
    ap.add_argument("--train", nargs="+", default=[], metavar="NAME=VALUE", help="train.py flags fixed for every trial")
    ap.add_argument("--cpus_per_trial", type=int, default=1, help="CPUs (and torch threads) each trial asks for")
    ap.add_argument(
        "--gpus_per_trial", type=float, default=0, help="GPUs each trial asks for (with --train device=cuda)"
    )
    ap.add_argument(
        "--address",
        default=None,
        help="Ray cluster address, e.g. auto (default: RAY_ADDRESS, else Ray on this machine)",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="continue the sweep in --out: unfinished trials resume, finished ones stay",
    )
    return ap


#: The keys of a --config file: the flags of the same names.
CONFIG_KEYS = ("env", "seeds", "grid", "random", "samples", "train", "cpus_per_trial", "gpus_per_trial")


def _config_defaults(path: str, ap: argparse.ArgumentParser) -> dict:
    """A --config file's values as the parser's defaults, so that flags given
    on the command line win over the file."""
    import yaml  # noqa: PLC0415 - comes with Ray

    try:
        loaded = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        ap.error(f"--config {path}: {e}")
    if not isinstance(loaded, dict) or set(loaded) - set(CONFIG_KEYS):
        ap.error(f"--config {path}: expected a mapping with keys among {', '.join(CONFIG_KEYS)}")
    for key in ("grid", "random", "train"):
        if key in loaded:
            if not isinstance(loaded[key], dict):
                ap.error(f"--config {path}: {key} must map train.py flag names to values")
            loaded[key] = [f"{k}={','.join(map(str, v)) if isinstance(v, list) else v}" for k, v in loaded[key].items()]
    return loaded


def parse(argv=None):
    ap = _parser()
    config = ap.parse_known_args(argv)[0].config
    if config:
        ap.set_defaults(**_config_defaults(config, ap))
    args = ap.parse_args(argv)
    try:
        args.grid, args.random, args.train = (
            _pairs(args.grid, "grid"),
            _pairs(args.random, "random"),
            _pairs(args.train, "train"),
        )
    except argparse.ArgumentTypeError as e:
        ap.error(str(e))
    for name, spec in args.random.items():
        parts = spec.split(":")
        try:
            low, high = float(parts[0]), float(parts[1])
        except (IndexError, ValueError):
            ap.error(f"--random {name}={spec}: expected LOW:HIGH or LOW:HIGH:log")
        log = parts[2:] == ["log"]
        if len(parts) > 3 or (len(parts) == 3 and not log) or not low < high or (log and low <= 0):
            ap.error(f"--random {name}={spec}: expected LOW < HIGH (both > 0 for log)")
        args.random[name] = (low, high, log)
    for name in ("env", "seed", "out", "resume"):
        if name in args.train or name in args.grid or name in args.random:
            ap.error(
                f"{name} is set by the sweep itself (--env, --seeds, per-trial folders); remove it from --train/--grid/--random"
            )
    if args.samples < 1 or args.cpus_per_trial < 1 or args.gpus_per_trial < 0:
        ap.error("--samples and --cpus_per_trial must be positive, --gpus_per_trial not negative")
    return args


def main(argv=None) -> list[dict]:
    args = parse(argv)
    try:
        import ray  # noqa: PLC0415 - optional extra
        from ray import tune  # noqa: PLC0415
    except ImportError:
        raise SystemExit(f"error: {RAY_MISSING} (Ray Tune: pip install 'ray[tune]')") from None
    if __name__ != "__main__":  # imported (tests, notebooks): Ray's workers cannot import agents/ by name
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    out = Path(args.out).resolve()
    with ray_session(args.address):
        trainable = tune.with_resources(trial, {"cpu": args.cpus_per_trial, "gpu": args.gpus_per_trial})
        if args.resume:
            if not tune.Tuner.can_restore(str(out)):
                raise SystemExit(f"error: --resume: {out} holds no sweep to continue")
            tuner = tune.Tuner.restore(str(out), trainable, resume_unfinished=True, resume_errored=False)
        else:
            if out.exists() and any(out.iterdir()):
                raise SystemExit(
                    f"error: {out} is not empty; continue the sweep with --resume, or choose another --out"
                )
            tuner = tune.Tuner(
                trainable,
                param_space=search_space(args),
                tune_config=tune.TuneConfig(num_samples=args.samples),
                run_config=tune.RunConfig(name=out.name, storage_path=str(out.parent), verbose=1),
            )
        table = rows(tuner.fit())
    write_results(table, out)
    print(best_table(table))
    print(f"\nwrote sweep.csv and best.md to {out}")
    return table


if __name__ == "__main__":
    main()
