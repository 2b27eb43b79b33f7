"""``aflc-gym warmup``: compile, once, the compiled steps a configuration will use.

``backend="compile"`` compiles at its first call, for minutes on a small CPU
(a single env's control step is compiled ahead of time and kept in
``$AFLC_GYM_CACHE``; a batch's goes through torch.compile and torch's disk
cache). This runs those first calls now, with a progress bar, so that a later
process (training, evaluation, a notebook) loads them in seconds:

    aflc-gym warmup                                   # train.py's and the single env's defaults
    aflc-gym warmup --tasks force stimulation --num-envs 1 64 --models millard aflc1

Each job is one env made with ``backend="compile"``, reset and stepped once:
``gymnasium.make`` for ``--num-envs 1``, the native vector env otherwise
(every batch of 2 or more shares one compile per model). Every argument is
checked before the first compile.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from tqdm import tqdm

#: Each task's Gymnasium env id.
TASKS = {"force": "aflc_gym/ForceTracking-v0", "stimulation": "aflc_gym/StimulationTracking-v0"}


@dataclasses.dataclass(frozen=True)
class Job:
    task: str
    num_envs: int
    model: str  # empty: the task's own

    def __str__(self) -> str:
        return f"{self.task}, num_envs={self.num_envs}, model={self.model or 'default'}"


def plan(tasks, num_envs, models) -> list[Job]:
    """The jobs for ``tasks`` × ``num_envs`` × ``models`` (empty: each task's
    own), each model checked against its task; ValueError for what a task refuses."""
    from .envs.force_tracking import VECTOR_ENVS

    for n in num_envs:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"--num-envs must be positive integers, got {n!r}")
    # Batches of 2 or more share one compile: the smallest serves them all.
    sizes = [1] * (1 in num_envs) + sorted(n for n in set(num_envs) if n > 1)[:1]
    jobs = []
    for task in tasks:
        if task not in TASKS:
            raise ValueError(f"--tasks must be among {', '.join(TASKS)}, got {task!r}")
        config_class = VECTOR_ENVS[task].config_class
        for model in models or [""]:
            if model:
                config_class(model=model, backend="compile")  # refuses a model the task does not take
            jobs += [Job(task, n, model) for n in sizes]
    return jobs


def run(job: Job) -> float:
    """Make ``job``'s env with the compiled step, reset it and step it once: seconds taken."""
    import gymnasium as gym

    from .envs.force_tracking import VECTOR_ENVS

    kwargs: dict = {"backend": "compile", **({"model": job.model} if job.model else {})}
    start = time.perf_counter()
    env = gym.make(TASKS[job.task], **kwargs) if job.num_envs == 1 else VECTOR_ENVS[job.task](job.num_envs, **kwargs)
    env.reset(seed=0)
    shape = env.action_space.shape
    env.step(np.full(shape, 0.4, np.float32))
    env.close()
    return time.perf_counter() - start


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="aflc-gym warmup",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--tasks", nargs="+", default=["force"], help=f"tasks: {', '.join(TASKS)} (default: force)")
    ap.add_argument(
        "--num-envs",
        nargs="+",
        type=int,
        default=[1, 256],
        help="numbers of environments (default: 1, and agents/train.py's 256); every number from 2 shares one compile",
    )
    ap.add_argument(
        "--models",
        nargs="+",
        default=[],
        help="muscle models, for every task given (default: each task's own: aflc1 for force, hatze for stimulation)",
    )
    args = ap.parse_args(argv)
    try:
        jobs = plan(args.tasks, args.num_envs, args.models)
    except ValueError as e:
        ap.error(str(e))
    print(
        f"aflc-gym warmup: {len(jobs)} compiled step(s); each compiles once (minutes on a small CPU) "
        "or loads from the cache (seconds)"
    )
    for job in tqdm(jobs, desc="warmup", unit="step"):
        seconds = run(job)
        tqdm.write(f"  {job}: ready in {seconds:.1f} s")
    return 0
