"""Population fits: one :func:`aflc_gym.fit.fit` per data set, as Ray tasks.

    rows = aflc_gym.population.fit_many(["subject1", "subject2"], "aflc1",
                                        {"gamma": (0, 3), "activation": (0, 1)})

Each data set is a folder with a ``trials.csv`` of static samples (each an
isometric equilibrium), one row per sample::

    trial,group,mt_length_m,force_n,activation
    a=0.2,g0,0.0650,4.81,0.2

``trial`` names the trial its row belongs to; ``group``: trials with the same
group share a fitted activation level; ``mt_length_m``: MT length, m;
``force_n``: measured tendon force, N; ``activation`` in [0, 1], or empty in
every row of a trial when ``activation`` is a free quantity.

Every data set is one Ray task that asks for ``cpus_per_task`` CPUs and runs
its fit batched (all trials and restarts in one tensor call) on that many torch
threads; the progress bar shows each fit's iterations as they run. Ray is an
optional extra (``pip install 'aflc-gym[ray]'``); it runs
on this machine by default, or on an existing cluster with ``address="auto"``
(or ``RAY_ADDRESS``), where every node must read the data sets at the same
path (a shared filesystem). A data set whose fit fails gets a row with its error;
the others go on.

``aflc-gym fit-many`` is the command line: it prints a markdown table and
writes ``fit_many.csv`` with the columns ``data,model,quantity,value,
standard_error,on_bound,rmse_n,node,error``, one row per fitted quantity
(activation levels as ``activation[GROUP]``). Each data set's rows are kept
in ``--out``/data_sets as its fit finishes, named by a hash of the data set's
path and ``trials.csv``, the model and the fit's settings: ``--resume`` takes
those and fits only the rest.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import fit as fitting
from . import vexat
from .cache import part_path, written_beside
from .params import MuscleParams
from .results import writable_dir

__all__ = ["load_trials", "save_trials", "fit_many", "ray_session", "error_text", "RAY_MISSING", "COLUMNS"]

RAY_MISSING = "Ray is not installed; install it with: pip install 'aflc-gym[ray]' (or pip install ray)"
#: The columns of ``trials.csv``.
COLUMNS = ("trial", "group", "mt_length_m", "force_n", "activation")
#: The columns of ``fit_many.csv``.
OUTPUT_COLUMNS = ("data", "model", "quantity", "value", "standard_error", "on_bound", "rmse_n", "node", "error")


def load_trials(folder) -> list[fitting.Trial]:
    """The static trials of ``folder/trials.csv`` (see the module docstring).
    A malformed file raises ``ValueError`` naming the file and line."""
    path = Path(folder) / "trials.csv"
    if not path.is_file():
        raise ValueError(f"{path}: not found; a data set is a folder with a trials.csv")
    rows: dict[str, list] = {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or tuple(reader.fieldnames) != COLUMNS:
            raise ValueError(
                f"{path}: line 1: the header must be {','.join(COLUMNS)}, got {','.join(reader.fieldnames or [])}"
            )
        for line, row in enumerate(reader, start=2):
            try:
                lmt, force = float(row["mt_length_m"]), float(row["force_n"])
                act = float(row["activation"]) if row["activation"] else None
            except (TypeError, ValueError):
                raise ValueError(
                    f"{path}: line {line}: mt_length_m and force_n must be numbers, activation a number "
                    f"or empty, got {row}"
                ) from None
            if not (math.isfinite(lmt) and math.isfinite(force)) or (act is not None and not 0 <= act <= 1):
                raise ValueError(f"{path}: line {line}: lengths and forces must be finite, activation in [0, 1]")
            rows.setdefault(row["trial"], []).append((line, row["group"], lmt, force, act))
    if not rows:
        raise ValueError(f"{path}: no samples")
    trials = []
    for name, samples in rows.items():
        groups = {g for _, g, *_ in samples}
        if len(groups) != 1:
            raise ValueError(
                f"{path}: line {samples[0][0]}: trial {name!r} has rows in several groups {sorted(groups)}"
            )
        acts = [a for *_, a in samples]
        if any(a is None for a in acts) and not all(a is None for a in acts):
            raise ValueError(f"{path}: line {samples[0][0]}: trial {name!r} mixes empty and given activations")
        trials.append(
            fitting.Trial(
                np.array([s[2] for s in samples]),
                np.array([s[3] for s in samples]),
                activation=None if acts[0] is None else np.array(acts),
                group=groups.pop() or None,
                name=name,
            )
        )
    return trials


def save_trials(folder, trials: list[fitting.Trial]) -> Path:
    """Write static ``trials`` as ``folder/trials.csv`` (the format :func:`load_trials` reads)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "trials.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for i, t in enumerate(trials):
            if t.dt is not None:
                raise ValueError("save_trials writes static samples (dt=None) only")
            act = [""] * len(t.force) if t.activation is None else [repr(float(a)) for a in np.atleast_1d(t.activation)]
            for lmt, force, a in zip(t.mt_length, t.force, act):
                w.writerow(
                    [t.name or f"trial{i}", "" if t.group is None else t.group, repr(float(lmt)), repr(float(force)), a]
                )
    return path


def _fit_one(folder: str, model: str, free: dict, fit_kwargs: dict, threads: int, queue=None) -> dict:
    """One data set's fit, as a Ray task: its result and the node it ran on;
    each iteration's (data set, iteration, best cost) is put on ``queue``
    (a ``ray.util.queue.Queue``) for the driver's progress bar."""
    import ray  # noqa: PLC0415 - only inside a Ray worker

    torch.set_num_threads(threads)
    progress = None if queue is None else lambda it, cost: queue.put_nowait((folder, it, cost))
    res = fitting.fit(model, load_trials(folder), free, progress=progress, **fit_kwargs)
    return {"rows": res.rows(), "rmse": res.rmse, "node": ray.get_runtime_context().get_node_id()}


def _rows(folder: str, model: str, result: dict | None, error: str = "") -> list[dict]:
    if result is None:
        return [
            {
                "data": folder,
                "model": model,
                "quantity": "",
                "value": "",
                "standard_error": "",
                "on_bound": "",
                "rmse_n": "",
                "node": "",
                "error": error,
            }
        ]
    return [
        {
            "data": folder,
            "model": model,
            "quantity": q,
            "value": v,
            "standard_error": se,
            "on_bound": bound,
            "rmse_n": result["rmse"],
            "node": result["node"],
            "error": "",
        }
        for q, v, se, bound in result["rows"]
    ]


@contextlib.contextmanager
def ray_session(address: str | None):
    """Ray as it is where already initialised; else started for the block on
    ``address`` ("auto", host:port), ``RAY_ADDRESS``, or this machine's CPUs,
    and shut down after it."""
    import ray  # noqa: PLC0415 - optional extra

    started = not ray.is_initialized()
    if started:
        ray.init(address=address or os.environ.get("RAY_ADDRESS"), include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def error_text(error: BaseException) -> str:
    """``Type: message`` of the exception a Ray task or trial raised (a
    RayTaskError wraps it as its cause)."""
    cause = getattr(error, "cause", None) or error
    return f"{type(cause).__name__}: {cause}"


def _part_key(folder: str, model: str, free: dict, fit_kwargs: dict) -> dict:
    """What a data set's fit depends on: the data (path and content), model, bounds, settings."""
    data = Path(folder) / "trials.csv"
    content = hashlib.sha256(data.read_bytes()).hexdigest() if data.is_file() else None
    return {"data": folder, "trials.csv": content, "model": model, "free": free, "fit": fit_kwargs}


def fit_many(
    folders,
    model: str,
    free: dict,
    *,
    address: str | None = None,
    cpus_per_task: int = 1,
    progress: bool = True,
    keep: Path | None = None,
    resume: bool = False,
    **fit_kwargs,
) -> list[dict]:
    """Fit ``model``'s ``free`` quantities to every data set in ``folders``, one
    Ray task each; rows as in ``fit_many.csv`` (see the module docstring).

    address: a Ray cluster ("auto", or host:port); default ``RAY_ADDRESS``, else
        a local Ray on this machine's CPUs. An already initialised Ray is used
        as it is.
    keep: a folder where each data set's rows are written (as JSON, named by
        :func:`aflc_gym.cache.part_path`) as soon as its fit succeeds.
    resume: take the rows kept in ``keep`` for the same data and settings
        instead of fitting again; Ray is not started if nothing is left.
    fit_kwargs: passed to :func:`aflc_gym.fit.fit` (``restarts``, ``params``, ...).
    """
    try:
        import ray  # noqa: PLC0415 - optional extra
    except ImportError:
        raise ModuleNotFoundError(RAY_MISSING) from None
    folders = [str(f) for f in folders]
    if not folders:
        raise ValueError("fit_many needs at least one data set")
    if not isinstance(cpus_per_task, int) or cpus_per_task < 1:
        raise ValueError(f"cpus_per_task must be a positive integer, got {cpus_per_task!r}")
    if resume and keep is None:
        raise ValueError("resume takes the rows kept in keep: give keep")
    if "progress" in fit_kwargs:
        raise ValueError(
            "fit_many reports each fit's progress on its own bar (progress=True); fit's progress is not taken"
        )
    fitting.check(model, free, **fit_kwargs)  # before Ray starts: a typo costs no cluster, and no result file
    parts = {f: part_path(keep, _part_key(f, model, free, fit_kwargs), ".json") for f in folders} if keep else {}
    results = {f: json.loads(parts[f].read_text()) for f in folders if resume and parts[f].is_file()}
    todo = [f for f in folders if f not in results]
    if results and progress:
        print(f"resume: {len(results)} of {len(folders)} data sets already fitted in {keep}")
    if todo:
        with ray_session(address):
            from ray.util.queue import Queue  # noqa: PLC0415 - optional extra

            # No CPU of its own: it must not wait for, or take, a fit's.
            queue = Queue(actor_options={"num_cpus": 0}) if progress else None
            task = ray.remote(_fit_one).options(num_cpus=cpus_per_task)
            # Workers do not share the driver's working directory: pass absolute paths.
            pending = {
                task.remote(str(Path(folder).resolve()), model, free, fit_kwargs, cpus_per_task, queue): folder
                for folder in todo
            }
            with tqdm(total=len(todo), desc="fit-many", unit="data set", disable=not progress) as bar:
                while pending:
                    done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                    # The fits' iterations so far: a long fit shows it is moving.
                    while queue is not None and not queue.empty():
                        name, iteration, cost = queue.get_nowait()
                        bar.set_postfix_str(f"{Path(name).name}: iteration {iteration}, cost {cost:.3g}")
                    if not done:
                        continue
                    (ref,) = done
                    folder = pending.pop(ref)
                    try:
                        results[folder] = _rows(folder, model, ray.get(ref))
                    except ray.exceptions.RayTaskError as e:
                        results[folder] = _rows(folder, model, None, error_text(e))
                    else:
                        if keep:
                            with written_beside(parts[folder]) as tmp:
                                Path(tmp).write_text(json.dumps(results[folder]))
                    bar.update()
    return [row for folder in folders for row in results[folder]]


def _bounds(text: str):
    name, _, rng = text.partition("=")
    parts = rng.split(":")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if not name or len(values) not in (2, 3):
        raise argparse.ArgumentTypeError(f"expected NAME=LOWER:UPPER or NAME=LOWER:UPPER:START, got {text!r}")
    return name, values


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="aflc-gym fit-many", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--data", nargs="+", required=True, help="data set folders, each with a trials.csv")
    ap.add_argument("--model", default="aflc1", help="model to fit (default: aflc1)")
    ap.add_argument(
        "--free",
        nargs="+",
        type=_bounds,
        required=True,
        metavar="NAME=LO:HI[:START]",
        help="free quantities with bounds, e.g. gamma=0:3 activation=0:1 max_isometric_force=5:100",
    )
    ap.add_argument(
        "--params",
        type=Path,
        default=None,
        help="a JSON file of the muscle's fixed fields: MuscleParams.save's, or for a VEXAT model "
        "VexatParams.save's (default: the model's cat soleus)",
    )
    ap.add_argument("--restarts", type=int, default=16, help="starting points per fit, batched (default: 16)")
    ap.add_argument("--cpus-per-task", type=int, default=1, help="CPUs each data set's task asks Ray for (default: 1)")
    ap.add_argument(
        "--address",
        default=None,
        help="Ray cluster address, e.g. auto (default: RAY_ADDRESS, else a local Ray on this machine)",
    )
    ap.add_argument(
        "--out", type=Path, default=Path("results/fit_many"), help="folder for fit_many.csv (default: results/fit_many)"
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="take the data sets an earlier run in --out fitted with the same data and settings "
        "(--out/data_sets), fit the rest",
    )
    args = ap.parse_args(argv)
    try:
        import ray  # noqa: F401, PLC0415
    except ImportError:
        raise SystemExit(RAY_MISSING) from None
    out = writable_dir(args.out)
    try:
        params = (
            (vexat.VexatParams if args.model in vexat.NAMES else MuscleParams).load(args.params)
            if args.params
            else None
        )
        rows = fit_many(
            args.data,
            args.model,
            dict(args.free),
            address=args.address,
            cpus_per_task=args.cpus_per_task,
            keep=out / "data_sets",
            resume=args.resume,
            restarts=args.restarts,
            params=params,
        )
    except (OSError, TypeError, ValueError) as e:  # the arguments, checked before Ray starts
        raise SystemExit(f"aflc-gym fit-many: {e}") from None
    except KeyboardInterrupt:
        raise SystemExit(
            f"\ninterrupted: the data sets fitted so far are kept in {out / 'data_sets'}; "
            "run again with --resume to fit the rest"
        ) from None
    # A run with a failed data set does not replace an earlier result.
    failed = any(r["error"] for r in rows)
    path = out / ("fit_many.failed.csv" if failed and (out / "fit_many.csv").exists() else "fit_many.csv")
    with written_beside(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=OUTPUT_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    print(f"\n{args.model} fitted to each data set (one Ray task each)\n")
    print("| data | RMSE (N) | fitted (± SE) | on a bound | error |\n|---|---|---|---|---|")
    for folder in args.data:
        mine = [r for r in rows if r["data"] == str(folder)]
        if mine[0]["error"]:
            print(f"| {folder} | | | | {mine[0]['error']} |")
            continue
        fitted = ", ".join(f"{r['quantity']} {r['value']:.4g} ± {r['standard_error']:.2g}" for r in mine)
        bound = ", ".join(r["quantity"] for r in mine if r["on_bound"]) or "-"
        print(f"| {folder} | {mine[0]['rmse_n']:.3g} | {fitted} | {bound} | |")
    print(
        f"\nwrote {path}"
        + (f" (a data set failed: {out / 'fit_many.csv'} is kept as it was)" if path.name != "fit_many.csv" else "")
    )
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
