"""Speed of the batched core against batch size and backend, and against peers.

``aflc-gym speed`` prints muscle-steps per second (median of repeats) for each
model, batch size, device and backend (float32, dt = 1 ms), then, in the same
run, two peers, each in its fastest honest mode:

- OpenSim 4.6's ``Millard2012EquilibriumMuscle`` (damped) on the same trial,
  integrated in one ``Manager.integrate`` call per trial, over a sweep of its
  integrator accuracy; the loosest accuracy whose RMS force deviation from a
  1e-9 run is no larger than ours is the matched one.
- MuJoCo's muscle actuator through ``mujoco.rollout`` (optional, ``pip install
  mujoco``), over batch layouts (muscles per model × models per rollout), on
  all of torch's threads, writing into one state buffer that every call
  reuses.

``millard`` at the largest N on the CPU is also timed in a child process
whose allocator keeps freed memory for the next call (:data:`KEPT_MEMORY`,
glibc): a batch's outputs are then written into memory the process already
holds, as MuJoCo's are into its reused buffer, not into new pages that the
OS faults in and zeroes as they are first written.

``--models millard vexat`` adds :mod:`aflc_gym.vexat` (eager, its own
TR-BDF2 step) on the same trial and dt, and prints what a VEXAT step costs
in Millard steps at each N.

What a step includes differs, and the output says so: ours is an elastic
tendon, pennation and OpenSim's curves in float32 with the MT length given;
OpenSim adds rigid-body dynamics (a prescribed slider) in float64 with error
control; MuJoCo integrates a body on a slider per muscle, in float64, with a
rigid tendon, no pennation and its own simpler curves.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import oracle
from .. import vexat
from ..models import MODELS
from ..params import MuscleParams
from ..results import Report, writable_dir, write_run
from ..simulation import simulate
from ..trials import random_trial

DT = 1e-3
#: OpenSim integrator accuracies swept for the matched-accuracy comparison.
OPENSIM_ACCURACIES = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)
#: MuJoCo batch layouts tried: independent muscles in one model.
MUJOCO_MUSCLES_PER_MODEL = (1, 16, 256, 4096)
MUJOCO_MISSING = "MuJoCo is not installed; install it with: pip install mujoco"


def _trial(steps: int, seed: int = 0):
    reference = MuscleParams.cat_soleus().reference_mt_length()
    return random_trial(np.random.default_rng(seed), steps, DT, reference, 0.004)


def _time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def rounds(runs: dict, repeats: int, desc: str, before: dict | None = None):
    """Seconds of the first call and median seconds of ``repeats`` timed calls
    of each of ``runs`` (``{key: call}``).

    Every call is made once first (curve tables, compilation, MuJoCo's thread
    pool); then each round times every one in turn, so that the machine's
    drift over the run reaches all alike: the ratios printed are between
    calls timed side by side. ``before`` (``{key: call}``, optional) runs,
    untimed, before every call of its key (an env's reset).
    """

    def timed(key):
        if before:
            before[key]()
        return _time(runs[key], 1)

    first = {key: timed(key) for key in tqdm(runs, desc=f"{desc}: first calls", unit="config")}
    times: dict = {key: [] for key in runs}
    for _ in tqdm(range(repeats), desc=f"{desc}: rounds", unit="round"):
        for key in runs:
            times[key].append(timed(key))
    return first, {key: statistics.median(t) for key, t in times.items()}


def core_runs(models, sizes, steps, backends, devices, dtype=torch.float32):
    """``{(model, device, backend, N): call}``: each call simulates the speed
    trial (``steps`` steps of 1 ms) on N muscles, without gradients."""
    lmt, act = _trial(steps)
    inputs = {
        (d, n): tuple(torch.tensor(x, dtype=dtype, device=d)[:, None].expand(steps, n).contiguous() for x in (lmt, act))
        for d in devices
        for n in sizes
    }

    def call(m, d, b, n):
        return torch.no_grad()(partial(simulate, m, *inputs[(d, n)], dt=DT, backend=b))

    return {
        (m, d, b, n): call(m, d, b, n)
        for d in devices
        for b in backends
        for m in models
        for n in sizes
        if m not in vexat.NAMES or b == "eager"  # VEXAT is eager only
    }


def mixed_runs(n: int, steps: int, backends, devices, dtype=torch.float32):
    """``{("millard", device, backend, n): call}``: as :func:`core_runs`, but
    each muscle on a random trial of its own. The table's trial drives every
    muscle alike, so that an eager step iterates Newton as often as one
    muscle needs (it stops once no entry needs more); here, in most steps,
    some muscle needs more. (A compiled step runs every iteration.)"""
    rng = np.random.default_rng(1)
    reference = MuscleParams.cat_soleus().reference_mt_length()
    lmt, act = (np.stack(x, axis=1) for x in zip(*(random_trial(rng, steps, DT, reference, 0.004) for _ in range(n))))
    inputs = {d: tuple(torch.tensor(x, dtype=dtype, device=d) for x in (lmt, act)) for d in devices}
    return {
        ("millard", d, b, n): torch.no_grad()(partial(simulate, "millard", *inputs[d], dt=DT, backend=b))
        for d in devices
        for b in backends
    }


def reused_runs(n: int, steps: int, backends, devices) -> dict:
    """As :func:`core_runs` for ``millard`` at N = ``n``, but each call writes
    into the :class:`~aflc_gym.Trajectory` of the call before
    (``simulate(out=)``), so it takes no new memory for its outputs, as
    MuJoCo's rollout writes into one buffer that every call reuses."""

    def reusing(call):
        out = None

        def run():
            nonlocal out
            out = call(out=out)
            return out

        return run

    return {key: reusing(call) for key, call in core_runs(["millard"], [n], steps, backends, devices).items()}


#: glibc settings under which freed memory stays in the process for the next
#: allocation: blocks up to 1 GiB come from the heap, not from a new mapping
#: each, and up to 4 GiB of freed heap is kept. A batch's trial returns six
#: (T, N) tensors (~790 MB at 65 536 muscles x 500 steps), each above the
#: most (32 MiB) to which glibc's adaptive threshold rises, so by default
#: each call maps new memory, which the OS faults in and zeroes page by page
#: as the compiled step first writes it. Both must be set before the process
#: starts. The mapping threshold alone changes nothing (freed blocks go back
#: to the OS); the trim threshold alone turns the adaptive threshold off,
#: so every large block is a new mapping again.
KEPT_MEMORY = {"MALLOC_MMAP_THRESHOLD_": str(2**30), "MALLOC_TRIM_THRESHOLD_": str(2**32)}


def kept_memory_speed(n: int, steps: int, repeats: int, backends) -> dict:
    """``{backend: muscle-steps/s}`` of ``millard`` at N = ``n`` on the CPU, as
    :func:`core_runs`, in a child process started with :data:`KEPT_MEMORY`
    (glibc only): each call's outputs reuse the memory the last call
    freed. A first call, then the median of ``repeats``, each round over
    the backends in turn."""
    code = (
        "import json; from aflc_gym.harness import speed; "
        f"runs = speed.core_runs(['millard'], [{n}], {steps}, {list(backends)!r}, ['cpu']); "
        f"_, s = speed.rounds(runs, {repeats}, 'kept memory'); "
        f"print(json.dumps({{key[2]: {n * steps} / sec for key, sec in s.items()}}))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], check=True, stdout=subprocess.PIPE, text=True, env={**os.environ, **KEPT_MEMORY}
    )
    return json.loads(done.stdout.splitlines()[-1])


def long_trial_speed(steps: int, repeats: int, device: str, dtype=torch.float32) -> float:
    """Muscle-steps/s of one muscle, ``millard``, compile backend, over a
    trial of ``steps`` steps: the per-step rate, without the per-call costs
    (input checks, static equilibrium) that a 500-step call still shows."""
    lmt, act = (torch.tensor(x, dtype=dtype, device=device) for x in _trial(steps, seed=1))
    with torch.no_grad():
        run = lambda: simulate("millard", lmt, act, dt=DT, backend="compile")  # noqa: E731
        run()
        return steps / _time(run, repeats)


def table_seconds() -> tuple[float, float]:
    """Seconds to build one model's four curve tables from scratch (what the
    first ``simulate()`` pays where they are not on disk yet), and to load
    them from the disk cache (what every later process pays)."""
    p = MODELS["millard"].curves_in_use(MuscleParams.cat_soleus())
    curves = [getattr(p, name) for name in MuscleParams._CURVES]
    for curve in curves:
        curve._stored_table()  # on disk from here on
    start = time.perf_counter()
    for curve in curves:
        curve._build_table()
    built = time.perf_counter()
    for curve in curves:
        curve._stored_table()
    return built - start, time.perf_counter() - built


def first_call_seconds(empty_cache: bool) -> float:
    """Seconds a first, two-step ``simulate()`` takes in a fresh process
    beyond its imports (curve tables and first dispatch), in a subprocess;
    with ``empty_cache``, one whose cache directory is new and empty (the
    tables built, as on a new install)."""
    code = (
        "import time, numpy as np, aflc_gym; from aflc_gym.harness.speed import _trial; lmt, act = _trial(2); "
        "t = time.perf_counter(); aflc_gym.simulate('millard', lmt, act, dt=1e-3); print(time.perf_counter() - t)"
    )
    with tempfile.TemporaryDirectory() as empty:
        env = {**os.environ, "AFLC_GYM_CACHE": empty} if empty_cache else None
        return float(
            subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env).stdout
        )


def opensim_speed(steps: int, repeats: int, accuracies=OPENSIM_ACCURACIES):
    """OpenSim's damped Millard muscle on the trial, one integrate call per trial.

    Returns (rows, ours, per_sample): rows of (accuracy, median seconds per
    trial, RMS force deviation in N at the integrator's own steps from an
    OpenSim run at 1e-9 stopped at those times); our RMS deviation from the
    1e-9 run at the samples; and the median seconds at 1e-7 when the
    integrator stops at every sample instead (how the tests read OpenSim).
    """
    lmt, act = _trial(steps)
    p = MuscleParams.cat_soleus()
    ref = oracle.opensim_trial("millard", lmt, act, dt=DT, params=p, accuracy=1e-9)
    ours = simulate("millard", lmt, act, dt=DT, params=p).force.numpy()
    rows = []
    for accuracy in tqdm(accuracies, desc="OpenSim accuracy sweep", unit="accuracy"):
        runs = [
            oracle.opensim_one_call("millard", lmt, act, dt=DT, params=p, accuracy=accuracy) for _ in range(repeats)
        ]
        at = oracle.opensim_trial("millard", lmt, act, dt=DT, params=p, accuracy=1e-9, at=runs[0]["time"])["force"]
        rows.append(
            (
                accuracy,
                statistics.median(r["seconds"] for r in runs),
                float(np.sqrt(np.mean((runs[0]["force"] - at) ** 2))),
            )
        )
    per_sample = statistics.median(
        oracle.opensim_trial("millard", lmt, act, dt=DT, params=p, accuracy=1e-7)["seconds"] for _ in range(repeats)
    )
    return rows, float(np.sqrt(np.mean((ours - ref["force"]) ** 2))), per_sample


def _mujoco_model(muscles: int, params: MuscleParams):
    """``muscles`` independent sliders, each moved by a muscle actuator on its joint."""
    import mujoco  # noqa: PLC0415 - optional peer

    span = 0.5 * float(params.optimal_fiber_length)
    bodies = "".join(
        f'<body pos="0 {i} 0"><joint name="j{i}" type="slide" axis="1 0 0" stiffness="500" damping="5" range="{-span} {span}"/>'
        f'<geom type="sphere" size="0.01" mass="0.1" contype="0" conaffinity="0"/></body>'
        for i in range(muscles)
    )
    actuators = "".join(
        f'<muscle joint="j{i}" lengthrange="{-span} {span}" force="{float(params.max_isometric_force)}" '
        f'ctrlrange="0 1"/>'
        for i in range(muscles)
    )
    return mujoco.MjModel.from_xml_string(
        f'<mujoco><option timestep="{DT}"/><worldbody>{bodies}</worldbody><actuator>{actuators}</actuator></mujoco>'
    )


def mujoco_runs(n: int, steps: int, layouts=MUJOCO_MUSCLES_PER_MODEL):
    """``{muscles per model: call}``: each call rolls out ``n`` muscles, as
    models of that many muscles, driven by the speed trial's activation as
    excitation, on torch's thread count of ``MjData`` and rollout's
    persistent thread pool (the caller shuts it down:
    ``mujoco.rollout.shutdown_persistent_pool()``), into one state buffer
    that every call overwrites: rollout's fastest mode (at 65 536 muscles,
    1.02x-1.07x as fast as new states each call, ~790 MB whose pages the
    OS must first map and zero)."""
    import mujoco  # noqa: PLC0415 - optional peer
    from mujoco import rollout  # noqa: PLC0415

    _, act = _trial(steps)
    runs = {}
    for k in (k for k in layouts if k <= n):
        model = _mujoco_model(k, MuscleParams.cat_soleus())
        data = [mujoco.MjData(model) for _ in range(torch.get_num_threads())]
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data[0], state, spec)
        batch = n // k
        initial = np.tile(state, (batch, 1))
        control = np.ascontiguousarray(np.broadcast_to(act[None, :, None], (batch, steps, k)))
        states = np.empty((batch, steps, state.size))
        runs[k] = partial(rollout.rollout, model, data, initial, control, state=states, persistent_pool=True)
    return runs


def _mujoco_available() -> bool:
    try:
        import mujoco  # noqa: F401, PLC0415
    except ImportError:
        return False
    return True


#: Times ``simulate`` for a tree given on the command line, in a process of its
#: own: the same calls for this tree and a baseline (any commit whose
#: ``simulate(model, lmt, activation, dt=...)`` takes (T, N) inputs).
_BASELINE_CHILD = """
import json, sys, time
import numpy as np, torch
tree, config = sys.argv[1], json.loads(sys.argv[2])
sys.path.insert(0, tree)
import aflc_gym
assert aflc_gym.__file__.startswith(tree), aflc_gym.__file__
from aflc_gym.trials import random_trial
lmt, act = random_trial(np.random.default_rng(0), config["steps"], 1e-3,
                        aflc_gym.MuscleParams.cat_soleus().reference_mt_length(), 0.004)
rates = {}
for model in config["models"]:
    for n in config["sizes"]:
        x = [torch.tensor(v, dtype=torch.float32)[:, None].expand(len(v), n).contiguous() for v in (lmt, act)]
        with torch.no_grad():
            aflc_gym.simulate(model, *x, dt=1e-3)
            start = time.perf_counter()
            aflc_gym.simulate(model, *x, dt=1e-3)
        rates[f"{model} {n}"] = n * config["steps"] / (time.perf_counter() - start)
print(json.dumps(rates))
"""


def against_baseline(ref: str, child: str, config: dict, repeats: int, prog: str) -> tuple[dict, dict]:
    """Run the Python source ``child`` (argv: a source tree, then ``config``
    as JSON; its last stdout line a JSON object of rates) for this source
    tree and for git commit ``ref`` (checked out into a temporary worktree):
    ``repeats`` rounds, each one fresh process per tree, one after the other,
    which goes first swapped from round to round.
    Returns the medians of every rate, ``(ours, baseline)``."""
    root = Path(__file__).resolve().parents[1]
    if subprocess.run(
        ["git", "-C", str(root), "rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}"], capture_output=True
    ).returncode:
        raise SystemExit(f"{prog}: --baseline {ref!r} is not a commit of the git checkout at {root}")
    with tempfile.TemporaryDirectory(prefix="aflc-gym-baseline-") as tmp:
        subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", "--quiet", tmp, ref], check=True)
        try:
            rates: dict = {"ours": [], "baseline": []}
            sides = (("ours", root), ("baseline", Path(tmp)))
            for k in tqdm(range(repeats), desc=f"this tree and {ref}, alternating", unit="round"):
                # Each tree goes first in every other round: a machine that drifts favours neither.
                for side, tree in sides if k % 2 == 0 else sides[::-1]:
                    run = subprocess.run(
                        [sys.executable, "-c", child, str(tree), json.dumps(config)], capture_output=True, text=True
                    )
                    if run.returncode:
                        raise SystemExit(f"{prog}: timing the {side} tree failed:\n{run.stderr[-2000:]}")
                    rates[side].append(json.loads(run.stdout.strip().splitlines()[-1]))
        finally:
            subprocess.run(["git", "-C", str(root), "worktree", "remove", "--force", tmp], capture_output=True)
    ours, base = (
        {key: statistics.median(r[key] for r in rates[side]) for key in rates[side][0]} for side in ("ours", "baseline")
    )
    return ours, base


def baseline_speed(ref: str, models, sizes, steps: int, repeats: int) -> dict:
    """Eager ``simulate`` muscle-steps/s of this source tree and of git
    commit ``ref`` with default arguments (:func:`against_baseline`):
    ``{(model, N): (ours, baseline)}``."""
    ours, base = against_baseline(
        ref, _BASELINE_CHILD, {"models": list(models), "sizes": list(sizes), "steps": steps}, repeats, "aflc-gym speed"
    )
    return {(m, n): (ours[f"{m} {n}"], base[f"{m} {n}"]) for m in models for n in sizes}


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="aflc-gym speed", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--models",
        nargs="+",
        default=list(MODELS),
        choices=[*MODELS, "vexat"],
        help="models to time (default: all of the models table; vexat, eager only, on request: with millard, "
        "the run prints a vexat step's cost in millard steps at each N)",
    )
    ap.add_argument(
        "--sizes",
        nargs="+",
        type=int,
        default=[1, 64, 4096, 65536],
        help="batch sizes N, muscles per call (default: 1 64 4096 65536); the peers are compared at the largest",
    )
    ap.add_argument("--steps", type=int, default=500, help="time steps per call, dt = 1 ms (default: 500)")
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="rounds of timed calls, each over every configuration; the median is reported (default: 3)",
    )
    ap.add_argument(
        "--backends",
        nargs="+",
        default=["eager", "compile"],
        choices=["eager", "compile"],
        help="step backends (compile: torch.compile, compiles on first use; default: both)",
    )
    ap.add_argument(
        "--devices",
        nargs="+",
        choices=["cpu", "cuda"],
        default=None,
        help="devices to time (default: cpu, and cuda when available)",
    )
    ap.add_argument(
        "--long-steps",
        type=int,
        default=10000,
        help="steps of the long one-muscle trial timed with the compile backend (0: skip; default: 10000)",
    )
    ap.add_argument("--no-opensim", action="store_true", help="skip the OpenSim comparison")
    ap.add_argument("--no-mujoco", action="store_true", help="skip the MuJoCo comparison")
    ap.add_argument(
        "--baseline",
        metavar="REF",
        help="instead, time the default (eager) simulate of this tree against git commit REF, each in "
        "fresh processes, rounds alternating, and print both and their ratio",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("results/speed"),
        help="folder for the printed tables (tables/*.md) and the run's run.json (default: results/speed)",
    )
    args = ap.parse_args(argv)
    if min(args.sizes) < 1 or args.steps < 1 or args.repeats < 1 or args.long_steps < 0:
        ap.error("--sizes, --steps and --repeats must be positive, --long-steps not negative")
    if args.baseline and "vexat" in args.models:
        ap.error("--baseline times the models table's simulate; vexat is not in it")
    writable_dir(args.out)
    report = Report()
    say = report.say
    if args.baseline:
        say(
            "baseline",
            f"eager simulate (the default), float32, dt = 1 ms, {args.steps} steps per call, "
            f"muscle-steps per second, median of {args.repeats} rounds (torch {torch.__version__}, "
            f"{torch.get_num_threads()} threads)\n",
        )
        say("baseline", f"| model | N | this tree | {args.baseline} | ratio |\n|---|---|---|---|---|")
        for (m, n), (ours, base) in baseline_speed(
            args.baseline, args.models, args.sizes, args.steps, args.repeats
        ).items():
            say("baseline", f"| {m} | {n} | {ours:.3g} | {base:.3g} | {ours / base:.1f}x |")
        write_run(args.out, "aflc-gym speed", argv, report)
        return
    devices = args.devices or ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    if "cuda" in devices and not torch.cuda.is_available():
        ap.error("--devices cuda: this torch build sees no CUDA device")
    if not args.no_opensim and not oracle.available():
        print(f"{oracle.MISSING}\nSkipping the OpenSim comparison (as with --no-opensim).")
        args.no_opensim = True
    if not args.no_mujoco and not _mujoco_available():
        print(f"{MUJOCO_MISSING}\nSkipping the MuJoCo comparison (as with --no-mujoco).")
        args.no_mujoco = True

    build, load = (statistics.median(x) for x in zip(*(table_seconds() for _ in range(args.repeats))))
    first, first_empty = (
        statistics.median(first_call_seconds(empty) for _ in range(args.repeats)) for empty in (False, True)
    )
    n = max(args.sizes)
    runs = {
        ("ours", *key): run
        for key, run in core_runs(args.models, args.sizes, args.steps, args.backends, devices).items()
    }
    if "millard" in args.models:
        runs.update({("mixed", *key): run for key, run in mixed_runs(n, args.steps, args.backends, devices).items()})
        runs.update({("reused", *key): run for key, run in reused_runs(n, args.steps, args.backends, devices).items()})
    if not args.no_mujoco:
        runs.update({("mujoco", k): run for k, run in mujoco_runs(n, args.steps).items()})
    first_s, seconds = rounds(runs, args.repeats, "core speed and MuJoCo" if not args.no_mujoco else "core speed")
    if not args.no_mujoco:
        from mujoco import rollout  # noqa: PLC0415 - optional peer

        rollout.shutdown_persistent_pool()
    # (model, device, backend, N, muscle-steps/s, seconds of the first call: curve tables, and compilation)
    rows = [(*key[1:], key[4] * args.steps / sec, first_s[key]) for key, sec in seconds.items() if key[0] == "ours"]
    mj = (
        None
        if args.no_mujoco
        else [(key[1], n // key[1], n * args.steps / sec) for key, sec in seconds.items() if key[0] == "mujoco"]
    )
    kept = (
        kept_memory_speed(n, args.steps, args.repeats, args.backends)
        if "millard" in args.models and "cpu" in devices and platform.libc_ver()[0] == "glibc"
        else {}
    )
    long = (
        {d: long_trial_speed(args.long_steps, args.repeats, d) for d in devices}
        if "compile" in args.backends and args.long_steps
        else {}
    )
    osim = None if args.no_opensim else opensim_speed(args.steps, args.repeats)

    say(
        "rates",
        f"\nmuscle-steps per second, float32, dt = 1 ms, {args.steps} steps per call, median of {args.repeats} "
        f"(torch {torch.__version__}, {torch.get_num_threads()} threads)\n",
    )
    say("rates", "| model | device | backend | " + " | ".join(f"N={s}" for s in args.sizes) + " |")
    say("rates", "|" + "---|" * (3 + len(args.sizes)))
    table = {}
    for model, device, backend, size, rate, _ in rows:
        table.setdefault((model, device, backend), {})[size] = rate
    for (model, device, backend), rates in table.items():
        say("rates", f"| {model} | {device} | {backend} | " + " | ".join(f"{rates[s]:.3g}" for s in args.sizes) + " |")

    def variant(what: str, rates: dict, versus: str):
        """Print ``millard``'s ``rates`` (``{(device, backend): muscle-steps/s}``) at N = n beside the table's."""
        if rates:
            say("variants", f"\nmillard, N={n}, {what}, muscle-steps/s:")
            for (device, backend), rate in rates.items():
                say(
                    "variants",
                    f"- {device}, {backend}: {rate:.3g} ({rate / table[('millard', device, backend)][n]:.2f}x {versus})",
                )

    mixed, reused = (
        {key[2:4]: n * args.steps / sec for key, sec in seconds.items() if key[0] == tag} for tag in ("mixed", "reused")
    )
    variant(
        "each muscle on a random trial of its own (the table drives every muscle with the same trial: an eager "
        "batch then iterates Newton as often as one muscle does)",
        mixed,
        "the same trial's",
    )
    variant(
        "each call writing into the Trajectory of the call before (simulate(out=...)): no new memory for the "
        "outputs, as MuJoCo's rollout below; timed in the same rounds",
        reused,
        "the table's",
    )
    variant(
        f"cpu, in a process whose allocator keeps the memory a call frees for the next call's outputs "
        f"({' '.join(f'{k}={v}' for k, v in KEPT_MEMORY.items())}, glibc), timed in a child process after the "
        "rounds above",
        {("cpu", b): rate for b, rate in kept.items()},
        "the table's",
    )
    compiled = [row for row in rows if row[2] == "compile"]
    if compiled:
        say(
            "first_call",
            "\nfirst call of the compile backend, s (compilation: one for N = 1 and one for any larger N, per model, "
            "dtype and device; the rest reuse it):\n",
        )
        say("first_call", "| model | device | " + " | ".join(f"N={s}" for s in args.sizes) + " |")
        say("first_call", "|" + "---|" * (2 + len(args.sizes)))
        firsts = {}
        for model, device, _, size, _, first_call in compiled:
            firsts.setdefault((model, device), {})[size] = first_call
        for (model, device), by_size in firsts.items():
            say("first_call", f"| {model} | {device} | " + " | ".join(f"{by_size[s]:.1f}" for s in args.sizes) + " |")

    for device, rate in long.items():
        say(
            "long_trial",
            f"\none muscle (millard, {device}, compile), one {args.long_steps}-step trial: {rate:.3g} muscle-steps/s",
        )
    say(
        "startup",
        f"\nstart-up (medians of {args.repeats}): one model's four curve tables build in {build:.3f} s, paid by the "
        f"first simulate() where they are not in the disk cache yet, and load from it in {load:.4f} s; a first "
        f"two-step call (millard, float64, eager) in a fresh process takes {first:.3f} s beyond the imports "
        f"({first_empty:.3f} s with an empty cache)",
    )
    if "aflc1" in args.models and "aflc2" in args.models:
        say("aflc2_over_aflc1", "")
        for device in devices:
            for backend in args.backends:
                ratio = table[("aflc1", device, backend)][n] / table[("aflc2", device, backend)][n]
                say(
                    "aflc2_over_aflc1",
                    f"AFLC 2 / AFLC 1 run time at N={n}, {device}, {backend}: {ratio:.2f}x (paper: ~17x)",
                )

    if "vexat" in args.models and "millard" in args.models and "eager" in args.backends:
        say("vexat_over_millard", "\nvexat step cost / millard step cost (eager, the same trial and dt):")
        for device in devices:
            costs = [table[("millard", device, "eager")][s] / table[("vexat", device, "eager")][s] for s in args.sizes]
            say(
                "vexat_over_millard",
                f"- {device}: " + ", ".join(f"N={s}: {c:.1f}x" for s, c in zip(args.sizes, costs)),
            )

    ours = {(d, b): table[("millard", d, b)][n] for d in devices for b in args.backends if ("millard", d, b) in table}
    ours.update({(d, f"{b}, out="): rate for (d, b), rate in reused.items()})
    ours.update({("cpu", f"{b}, freed memory kept"): rate for b, rate in kept.items()})
    if osim is not None and ours:
        sweep, our_rms, per_sample = osim
        trial_s = args.steps * DT
        say(
            "opensim",
            f"\nOpenSim 4.6 Millard2012EquilibriumMuscle (damped), one muscle, the same {trial_s:g} s trial integrated "
            "in one Manager.integrate call (float64, error-controlled, a prescribed slider's rigid-body dynamics), "
            f"median of {args.repeats}; RMS force deviation from OpenSim at 1e-9, at the integrator's own steps:\n",
        )
        say("opensim", "| accuracy | s per trial | muscle-steps/s | RMS deviation (N) |\n|---|---|---|---|")
        for accuracy, sec, rms in sweep:
            say("opensim", f"| {accuracy:g} | {sec:.4f} | {args.steps / sec:.3g} | {rms:.2e} |")
        one_call = [sec for accuracy, sec, _ in sweep if accuracy == 1e-7]
        if one_call:
            say(
                "opensim",
                f"\nstopping at every sample instead (as the tests read OpenSim), accuracy 1e-7: {per_sample:.4f} s per "
                f"trial, {per_sample / one_call[0]:.2g}x the one-call time",
            )
        matched = [row for row in sweep if row[2] <= our_rms]
        say(
            "opensim",
            f"\naflc-gym millard (float32, dt = 1 ms): RMS deviation from OpenSim at 1e-9 {our_rms:.2e} N at the samples",
        )
        if matched:
            accuracy, sec, _ = matched[0]
            say(
                "opensim",
                f"matched accuracy: the loosest OpenSim setting at least as accurate as ours is {accuracy:g} "
                f"({args.steps / sec:.3g} muscle-steps/s)",
            )
            for (device, backend), rate in ours.items():
                say(
                    "opensim",
                    f"aflc-gym millard, N={n}, {device}, {backend}: {rate:.3g} muscle-steps/s = "
                    f"{rate / (args.steps / sec):.3g}x OpenSim at matched accuracy",
                )
        else:
            say("opensim", "no swept OpenSim accuracy is as accurate as ours; no matched ratio")
    if mj is not None and ours:
        best = max(mj, key=lambda row: row[2])
        say(
            "mujoco",
            f"\nMuJoCo {__import__('mujoco').__version__} muscle actuator, mujoco.rollout on {torch.get_num_threads()} threads, "
            f"N={n} muscles, {args.steps} steps (float64; each step also integrates a 1-DoF body per muscle; "
            "rigid tendon, no pennation; rollout writes the full state every step, into one buffer that every call reuses), "
            "median of "
            f"{args.repeats}, timed in the same rounds as ours:\n",
        )
        say("mujoco", "| muscles per model | models per rollout | muscle-steps/s |\n|---|---|---|")
        for k, batch, rate in mj:
            say("mujoco", f"| {k} | {batch} | {rate:.3g} |")
        say("mujoco", "")
        for (device, backend), rate in ours.items():
            say(
                "mujoco",
                f"aflc-gym millard, N={n}, {device}, {backend}: {rate:.3g} muscle-steps/s = {rate / best[2]:.3g}x "
                f"MuJoCo's best layout ({best[0]} muscles per model)",
            )

    write_run(args.out, "aflc-gym speed", argv, report)
    print(f"\nwrote tables/*.md and run.json to {args.out}")


if __name__ == "__main__":
    main()
