"""Throughput of the tracking environments: env-steps per second.

``aflc-gym env-speed`` times, in one run and with each task's default physics
sub-stepping: for ``ForceTracking-v0`` (10 muscle steps of 1 ms per 10 ms
control step) the single env from ``gymnasium.make`` (eager, and
``backend="compile"``: the whole control step one compiled call), the native
batched vector env (numpy and torch outputs, eager and compiled),
``gymnasium.vector.SyncVectorEnv`` of the single env, and the SB3 adapter;
for ``StimulationTracking-v0`` (8 muscle steps of 2.5 ms, with pulses,
calcium per motor-unit bin and fatigue, per 20 ms control step) the single
env and the native vector env, eager and compiled; and the force task with
VEXAT as its plant (``model="vexat"``: one TR-BDF2 step per muscle step),
the single env and the native vector env, eager. The action is a
constant 0.4, and in the rows marked ``random actions`` drawn anew every
step, as a policy exploring sends them. A compiled
step pays its compilation in the first timing, reported apart.

A timing of one env (``num_envs=1``, and the MyoSuite peer) is
``--steps-one`` control steps (100), of a batch ``--steps`` (20): 20 steps
of one env (~2.5 ms) measured what ran before them as much as the env. The
first step after a reset, and after the other configurations' timings,
cost 0.3-0.9 ms against ~0.1 ms later: glibc consolidates the small blocks
that work freed at the first large allocation (the layout check's), and
caches are cold.

With ``--myosuite-python``, the same run times MyoSuite's
``myoElbowPose1D6MRandom-v0`` as a peer of the single env, in MyoSuite's own
virtual environment (its pins clash with this stack's):

    python3 -m venv .myosuite && .myosuite/bin/pip install myosuite==3.0.0
    aflc-gym env-speed --myosuite-python .myosuite/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import time
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from ..results import writable_dir
from ..results import Report, write_run
from .speed import against_baseline, rounds
from ..envs.force_tracking import (
    ForceTrackingEnv,
    ForceTrackingVectorEnv,
    StimulationTrackingVectorEnv,
    make_sb3_vec_env,
)
from ..envs.task import TaskConfig

#: The force task's episode: a timing of the single env must fit in one.
EPISODE_STEPS = TaskConfig.episode_steps


def _rates(jobs, steps, repeats, steps_one=None):
    """Env-steps per second (median of ``repeats`` timings of ``steps`` control
    steps, ``steps_one`` for one env if given) and seconds of the first such
    timing (compilation, for a compiled step), each keyed like ``jobs``:
    ``{(name, num_envs): (make, torch_actions, random_actions)}``. The
    action is a constant 0.4, or with ``random_actions`` drawn uniformly
    in [0, 1] anew every step (drawn before the timing, the same in every
    timing), as a policy exploring sends them.

    Every env is made first, then timed by :func:`aflc_gym.harness.speed.rounds`.
    Each is reset, untimed, before every timing: a single env must not step
    past its episode.
    """
    runs, resets = {}, {}
    count = {n: steps_one if n == 1 and steps_one else steps for _, n in jobs}
    for (name, n), (make, torch_actions, random_actions) in jobs.items():
        env = make(n)
        resets[(name, n)] = (lambda env=env: env.reset(seed=0)) if not hasattr(env, "step_async") else env.reset
        shape = (n, env.action_space.shape[-1]) if hasattr(env, "num_envs") else env.action_space.shape
        actions = (
            np.random.default_rng(0).uniform(0.0, 1.0, (count[n], *shape)).astype(np.float32)
            if random_actions
            else np.full((count[n], *shape), 0.4, np.float32)
        )
        runs[(name, n)] = partial(_steps, env, torch.from_numpy(actions) if torch_actions else actions)
    first, seconds = rounds(runs, repeats, "env speed", before=resets)
    return {(name, n): n * count[n] / seconds[(name, n)] for name, n in jobs}, first


#: Times the default (eager) envs of a source tree given on the command line,
#: in a process of its own: the same calls for this tree and a baseline (any
#: commit with both tasks' envs). "ready" is the process's first step after
#: ``import aflc_gym``: what a user waits for before the first step returns.
_BASELINE_CHILD = """
import json, sys, time
start = time.perf_counter()
tree, config = sys.argv[1], json.loads(sys.argv[2])
sys.path.insert(0, tree)
import numpy as np, gymnasium as gym
import aflc_gym
assert aflc_gym.__file__.startswith(tree), aflc_gym.__file__
from aflc_gym.envs import ForceTrackingVectorEnv, StimulationTrackingVectorEnv
rates = {}
def timed(key, env, n, steps, random=False):
    env.reset(seed=0)
    shape = (n, env.action_space.shape[-1]) if n > 1 else env.action_space.shape
    actions = (np.random.default_rng(0).uniform(0.0, 1.0, (steps, *shape)) if random
               else np.full((steps, *shape), 0.4)).astype(np.float32)
    env.step(actions[0])
    if key == "single env, gym.make":
        rates["ready, s"] = time.perf_counter() - start
    env.reset(seed=0)  # the timed steps, up to a whole episode, after the untimed first
    t = time.perf_counter()
    for action in actions:
        env.step(action)
    rates[key] = n * steps / (time.perf_counter() - t)
timed("single env, gym.make", gym.make("aflc_gym/ForceTracking-v0"), 1, config["steps_one"])
timed("single env, gym.make, random actions", gym.make("aflc_gym/ForceTracking-v0"), 1, config["steps_one"], True)
timed("stimulation: single env, gym.make", gym.make("aflc_gym/StimulationTracking-v0"), 1, config["steps_one"])
for n in config["sizes"]:
    timed(f"native vector env, numpy, num_envs={n}", ForceTrackingVectorEnv(n), n, config["steps"])
    timed(f"stimulation: native vector env, numpy, num_envs={n}", StimulationTrackingVectorEnv(n), n, config["steps"])
print(json.dumps(rates))
"""


def _against_baseline(args, say) -> None:
    """Print the default envs' env-steps/s of this tree and of ``args.baseline``, and MyoSuite's if asked."""
    config = {"sizes": [n for n in args.sizes if n > 1], "steps": args.steps, "steps_one": args.steps_one}
    ours, base = against_baseline(args.baseline, _BASELINE_CHILD, config, args.repeats, "aflc-gym env-speed")
    say(
        "baseline",
        f"\ndefault (eager) envs, env-steps per second, median of {args.repeats} rounds, each a fresh process per tree "
        f"({args.steps_one} steps of one env, {args.steps} of a batch; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads); ready: seconds from the start of a fresh process to its first step's return\n",
    )
    say("baseline", f"| environment | this tree | {args.baseline} | ratio |\n|---|---|---|---|")
    for key in ours:
        say("baseline", f"| {key} | {ours[key]:.3g} | {base[key]:.3g} | {ours[key] / base[key]:.2f}x |")
    if args.myosuite_python:
        single = ("single env, gym.make", "single env, gym.make, random actions")
        _myosuite_peer(args, {(name, 1): ours[name] for name in single}, say)


def _reset_seconds(env, repeats: int) -> float:
    """Seconds of a reset of ``env`` (median of ``repeats``), after one untimed."""
    env.reset(seed=0)
    seconds = []
    for seed in range(1, repeats + 1):
        start = time.perf_counter()
        env.reset(seed=seed)
        seconds.append(time.perf_counter() - start)
    return float(np.median(seconds))


def _steps(env, actions) -> None:
    for action in actions:
        env.step(action)


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="aflc-gym env-speed", description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--sizes", nargs="+", type=int, default=[1, 64, 1024, 4096, 16384], help="numbers of environments")
    ap.add_argument(
        "--steps", type=int, default=20, help=f"control steps per timing of a batch, at most {EPISODE_STEPS}"
    )
    ap.add_argument(
        "--steps-one",
        type=int,
        default=100,
        help=f"control steps per timing of one env (num_envs=1) and of the MyoSuite peer, at most {EPISODE_STEPS}",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="rounds of timings, each over every configuration; the median is reported",
    )
    ap.add_argument(
        "--sync-max",
        type=int,
        default=64,
        help="largest num_envs for SyncVectorEnv: it costs num_envs single-env steps per step",
    )
    ap.add_argument(
        "--myosuite-python",
        metavar="PYTHON",
        help="interpreter of a virtual environment with MyoSuite, to time it as a peer (see above)",
    )
    ap.add_argument(
        "--baseline",
        metavar="REF",
        help="instead, time the default (eager) envs of this tree against git commit REF, each in fresh "
        "processes, rounds alternating, and print both and their ratio (and MyoSuite's, if given)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("results/env_speed"),
        help="folder for the printed tables (tables/*.md) and the run's run.json",
    )
    args = ap.parse_args(argv)
    if (
        not (1 <= args.steps <= EPISODE_STEPS and 1 <= args.steps_one <= EPISODE_STEPS)
        or args.repeats < 1
        or min(args.sizes) < 1
    ):
        ap.error(
            f"--steps and --steps-one must be 1 to {EPISODE_STEPS} (one force-tracking episode), --repeats and --sizes positive"
        )
    if args.myosuite_python and not (shutil.which(args.myosuite_python) or os.access(args.myosuite_python, os.X_OK)):
        ap.error(f"--myosuite-python {args.myosuite_python}: no such executable (the python of a venv with MyoSuite)")
    writable_dir(args.out)
    report = Report()
    say = report.say

    if args.baseline:
        _against_baseline(args, say)
        write_run(args.out, "aflc-gym env-speed", argv, report)
        return

    force = lambda **kw: lambda n: gym.make("aflc_gym/ForceTracking-v0", **kw)  # noqa: E731
    stimulation = lambda **kw: lambda n: gym.make("aflc_gym/StimulationTracking-v0", **kw)  # noqa: E731
    # Each: how it is made, whether its actions are torch tensors, whether they are random.
    variants = {
        "single env, gym.make": (force(), False, False),
        "single env, gym.make, random actions": (force(), False, True),
        "single env, gym.make, compiled step": (force(backend="compile"), False, False),
        "single env, gym.make, compiled step, random actions": (force(backend="compile"), False, True),
        "native vector env, numpy": (lambda n: ForceTrackingVectorEnv(n), False, False),
        "native vector env, numpy, random actions": (lambda n: ForceTrackingVectorEnv(n), False, True),
        "native vector env, torch": (lambda n: ForceTrackingVectorEnv(n, output="torch"), True, False),
        "native vector env, numpy, compiled step": (
            lambda n: ForceTrackingVectorEnv(n, backend="compile"),
            False,
            False,
        ),
        "SyncVectorEnv of ForceTrackingEnv": (
            lambda n: gym.vector.SyncVectorEnv([ForceTrackingEnv] * n),
            False,
            False,
        ),
        "SB3 adapter (make_sb3_vec_env)": (lambda n: make_sb3_vec_env(n), False, False),
        "stimulation: single env, gym.make": (stimulation(), False, False),
        "stimulation: single env, gym.make, random actions": (stimulation(), False, True),
        "stimulation: single env, gym.make, compiled step": (stimulation(backend="compile"), False, False),
        "stimulation: native vector env, numpy": (lambda n: StimulationTrackingVectorEnv(n), False, False),
        "stimulation: native vector env, numpy, compiled step": (
            lambda n: StimulationTrackingVectorEnv(n, backend="compile"),
            False,
            False,
        ),
        # The force task with VEXAT as its plant (eager only): one TR-BDF2 step per physics step.
        "vexat: single env, gym.make": (force(model="vexat"), False, False),
        "vexat: native vector env, numpy": (lambda n: ForceTrackingVectorEnv(n, model="vexat"), False, False),
    }
    jobs = {
        (name, n): variants[name]
        for name in variants
        for n in args.sizes
        if not (name.startswith("Sync") and n > args.sync_max) and not ("single env" in name and n != 1)
    }
    rates, first = _rates(jobs, args.steps, args.repeats, args.steps_one)

    say(
        "rates",
        f"\nenv-steps per second (force: control step 10 ms, 10 physics steps each; stimulation: 20 ms, 8 physics "
        f"steps each), median of {args.repeats} x {args.steps} steps ({args.steps_one} for num_envs=1) "
        f"(torch {torch.__version__}, {torch.get_num_threads()} threads)\n",
    )
    say("rates", "| environment | " + " | ".join(f"num_envs={n}" for n in args.sizes) + " |")
    say("rates", "|---|" + "---|" * len(args.sizes))
    for name in variants:
        cells = [f"{rates[(name, n)]:.3g}" if (name, n) in rates else "not run" for n in args.sizes]
        say("rates", f"| {name} | " + " | ".join(cells) + " |")
    say(
        "first_timing",
        f"\nfirst timing ({args.steps} steps, {args.steps_one} for num_envs=1), s: compilation, or loading it from "
        "the disk cache (torch's; aflc-gym's for one env on CPU); one compile serves every num_envs from 2\n",
    )
    say("first_timing", "| environment | " + " | ".join(f"num_envs={n}" for n in args.sizes) + " |")
    say("first_timing", "|---|" + "---|" * len(args.sizes))
    for name in (name for name in variants if "compiled" in name):
        cells = [f"{first[(name, n)]:.1f}" if (name, n) in first else "not run" for n in args.sizes]
        say("first_timing", f"| {name} | " + " | ".join(cells) + " |")
    n = max(args.sizes)
    reset_s = _reset_seconds(ForceTrackingVectorEnv(n), 1)
    say(
        "notes",
        f"\nA reset (new episodes) of all {n} native envs takes {reset_s * 1e3:.0f} ms; the rates above exclude it. "
        f"An episode is {EPISODE_STEPS} steps, so it adds {100 * reset_s / (EPISODE_STEPS * n / rates[('native vector env, numpy', n)]):.1f} % "
        f"to eager stepping.",
    )
    reset_one, compiled = (
        _reset_seconds(gym.make("aflc_gym/ForceTracking-v0"), 5),
        ("single env, gym.make, compiled step", 1),
    )
    say(
        "notes",
        f"A reset of the single env takes {reset_one * 1e3:.1f} ms (median of 5; the rates above exclude it)"
        + (
            f": {100 * reset_one / (EPISODE_STEPS / rates[compiled]):.0f} % of an episode's {EPISODE_STEPS} compiled steps."
            if compiled in rates
            else "."
        ),
    )
    if ("single env, gym.make", 1) in rates:
        say(
            "notes",
            f"single env, gym.make: compiled step {rates[('single env, gym.make, compiled step', 1)] / rates[('single env, gym.make', 1)]:.0f}x eager",
        )
    for eager in ("native vector env, numpy", "stimulation: native vector env, numpy"):
        say(
            "notes",
            f"{eager} at num_envs={n}: compiled step {rates[(eager + ', compiled step', n)] / rates[(eager, n)]:.2g}x eager",
        )
    for vexat, hill in (
        ("vexat: single env, gym.make", "single env, gym.make"),
        ("vexat: native vector env, numpy", "native vector env, numpy"),
    ):
        cells = [
            f"{rates[(hill, k)] / rates[(vexat, k)]:.2g}x at num_envs={k}" for k in args.sizes if (vexat, k) in rates
        ]
        if cells:
            say("notes", f"{vexat}: the default model's (aflc1) eager step is " + ", ".join(cells))
    sync = max((v for (name, _), v in rates.items() if name.startswith("Sync")), default=None)
    for name in ("native vector env, numpy", "native vector env, numpy, compiled step"):
        if sync is not None:
            say(
                "notes",
                f"{name} at num_envs={n}: {rates[(name, n)] / sync:.0f}x the best SyncVectorEnv rate ({sync:.3g} env-steps/s)",
            )
    say(
        "notes",
        f"SyncVectorEnv beyond num_envs={args.sync_max} is not run: it steps one env at a time, so its rate is flat in num_envs.",
    )
    if args.myosuite_python:
        _myosuite_peer(args, rates, say)
    write_run(args.out, "aflc-gym env-speed", argv, report)
    print(f"\nwrote tables/*.md and run.json to {args.out}")


#: MyoSuite's peer of the single env: one joint, six muscles.
MYOSUITE_ENV = "myoElbowPose1D6MRandom-v0"


def _myosuite_peer(args, rates, say):
    """Time MyoSuite's env in its own interpreter, and print it beside ours."""
    run = subprocess.run(
        [
            args.myosuite_python,
            str(Path(__file__).with_name("myosuite_rate.py")),
            MYOSUITE_ENV,
            str(args.steps_one),
            str(args.repeats),
        ],
        capture_output=True,
        text=True,
    )
    if run.returncode != 0:
        raise SystemExit(f"the MyoSuite peer failed ({args.myosuite_python}):\n{run.stderr[-2000:]}")
    peer = json.loads(run.stdout.strip().splitlines()[-1])
    ours = TaskConfig()
    say(
        "peer",
        f"\nPeer, same run: MyoSuite {peer['myosuite']} `{peer['env_id']}` (MuJoCo {peer['mujoco']}), single env from "
        f"its gym.make: {peer['rate']:.3g} env-steps/s. Its step: {peer['muscles']} MuJoCo muscle actuators "
        f"(rigid tendons: force from length and velocity, no tendon compliance, no solve), rigid-body dynamics of "
        f"{peer['dofs']} joint, {peer['substeps']} sub-steps of {peer['timestep_s'] * 1e3:g} ms, float64, its "
        f"observation and reward in numpy. Ours: 1 muscle with an elastic, damped tendon (a Newton solve for the "
        f"fiber length every sub-step), no skeleton, {ours.substeps} sub-steps of {ours.physics_dt * 1e3:g} ms, float32, "
        f"observation and reward in torch.",
    )
    say("peer", f"MyoSuite under random actions: {peer['rate_random']:.3g} env-steps/s.")
    for name in (
        "single env, gym.make",
        "single env, gym.make, compiled step",
        "single env, gym.make, random actions",
        "single env, gym.make, compiled step, random actions",
    ):
        if (name, 1) in rates:
            theirs = peer["rate_random" if name.endswith("random actions") else "rate"]
            say("peer", f"{name}: {rates[(name, 1)] / theirs:.2g}x MyoSuite's env-steps/s (the same kind of actions)")


if __name__ == "__main__":
    main()
