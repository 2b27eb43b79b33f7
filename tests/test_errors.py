"""Errors before work: each bad argument gets one line naming it, before
anything is written or started; unit and shape mistakes are caught; long
runs keep what they finished."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import aflc_gym
from aflc_gym import MuscleParams, fit, population, warmup
from aflc_gym.curves import ActiveForceLengthCurve
from aflc_gym.envs import Plant
from aflc_gym.harness import env_speed, validate

ROOT = Path(__file__).resolve().parents[1]
SOLEUS = MuscleParams.cat_soleus()
L0 = SOLEUS.reference_mt_length()
TRIALS = [fit.Trial(mt_length=L0 + np.linspace(0, 0.002, 5), force=np.full(5, 10.0), activation=np.full(5, 0.5))]


def _simulate(lmt, **kw):
    return lambda: aflc_gym.simulate("aflc1", lmt, np.full(np.shape(lmt), 0.5), dt=1e-3, **kw)


# (case, call, exception, what the one line must say)
CASES = [
    (
        "fit: a bound outside gamma's range",
        lambda: fit.fit("aflc1", TRIALS, {"gamma": (0, 10)}),
        ValueError,
        r"free\['gamma'\]: bound 10 .*must be in \[0.0, 3.0\]",
    ),
    (
        "fit: a negative force bound",
        lambda: fit.fit("millard", TRIALS, {"max_isometric_force": (-5, 50)}),
        ValueError,
        r"free\['max_isometric_force'\]: bound -5 .*\(0, inf\) N",
    ),
    (
        "fit: a bound in mm",
        lambda: fit.fit("millard", TRIALS, {"optimal_fiber_length": (0.01, 38)}),
        ValueError,
        r"bound 38 .*in metres",
    ),
    (
        "fit: restarts 0",
        lambda: fit.fit("millard", TRIALS, {"max_isometric_force": (5, 50)}, restarts=0),
        ValueError,
        "restarts must be a positive integer, got 0",
    ),
    (
        "fit: an unknown model",
        lambda: fit.fit("milard", TRIALS, {"max_isometric_force": (5, 50)}),
        ValueError,
        "unknown model 'milard'",
    ),
    (
        "simulate: an unknown model, named beside every model it takes",
        lambda: aflc_gym.simulate("vexatt", np.full(3, 0.07), np.full(3, 0.5), dt=1e-3),
        ValueError,
        "unknown model 'vexatt'; valid models are millard, .* \\(and vexat, vexat-rigid for simulate",
    ),
    ("fit: reversed bounds", lambda: fit.check("aflc1", {"gamma": (3, 0)}), ValueError, "lower < upper"),
    (
        "MuscleParams: fields of batch sizes 2 and 3",
        lambda: SOLEUS.replace(max_isometric_force=torch.ones(2) * 20, optimal_fiber_length=torch.full((3,), 0.04)),
        ValueError,
        r"different batch sizes \[2, 3\]",
    ),
    (
        "MuscleParams: l_opt in mm",
        lambda: MuscleParams.cat_soleus(optimal_fiber_length=38),
        ValueError,
        "optimal_fiber_length is 38 m, over 1 m: lengths are in metres",
    ),
    ("simulate: MT length in mm", _simulate(np.full(10, L0 * 1000)), ValueError, "lengths are in metres .*mm"),
    (
        "simulate: a (T,) coefficient with a (T,) trial",
        _simulate(np.full(10, L0), gamma=np.full(10, 0.1)),
        ValueError,
        r"gamma has shape \(10,\), the trial's length T",
    ),
    (
        "simulate: an (N, T) trial for N muscles",
        _simulate(np.full((3, 5), L0), params=SOLEUS.replace(max_isometric_force=torch.full((3,), 22.0))),
        ValueError,
        r"trials are \(T, N\), time first: transpose",
    ),
    (
        "warmup: a model the task does not take",
        lambda: warmup.plan(["stimulation"], [1], ["aflc1"]),
        ValueError,
        "model must be one of hatze for this task, got 'aflc1'",
    ),
    (
        "warmup: num_envs 0",
        lambda: warmup.plan(["force"], [1, 0], []),
        ValueError,
        "--num-envs must be positive integers, got 0",
    ),
    (
        "warmup: an unknown task",
        lambda: warmup.plan(["forc"], [1], []),
        ValueError,
        "--tasks must be among force, stimulation, got 'forc'",
    ),
    ("Plant: an unknown model", lambda: Plant("foo", SOLEUS), ValueError, "unknown model 'foo'"),
    ("Plant: an unknown coefficient", lambda: Plant("aflc1", SOLEUS, {"gama": 0.1}), TypeError, "no coefficient gama"),
    (
        "env: a keyword typo",
        lambda: gym.make("aflc_gym/ForceTracking-v0", displacment_mm=4),
        TypeError,
        "ForceTrackingEnv: unknown keyword 'displacment_mm'; did you mean 'displacement_mm'",
    ),
    (
        "vector env: device mps",
        lambda: gym.make_vec("aflc_gym/ForceTracking-v0", 2, vectorization_mode="vector_entry_point", device="mps"),
        ValueError,
        "device 'mps': the environments run on 'cpu' or 'cuda'",
    ),
]


@pytest.mark.parametrize("call, error, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_bad_argument_raises_one_line_naming_it(call, error, message):
    with pytest.raises(error, match=message) as e:
        call()
    assert "\n" not in str(e.value)


def test_no_bad_argument_starts_a_compiler_or_ray():
    """Every case above, in a fresh process: none imports torch's compiler or Ray before it refuses."""
    code = (
        "import sys; sys.path.insert(0, 'tests'); import test_errors as t\n"
        "for case, call, error, message in t.CASES:\n"
        "    try: call()\n"
        "    except error: pass\n"
        "    else: raise SystemExit(case + ': did not raise')\n"
        "print(sorted({m.split('.')[0] + '.' + m.split('.')[1] if m.startswith('torch.') else m.split('.')[0]\n"
        "              for m in sys.modules if m.startswith(('torch._dynamo', 'torch._inductor', 'ray'))}))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip().splitlines()[-1] == "[]"


def _data_set(folder: Path) -> Path:
    population.save_trials(folder, TRIALS)
    return folder


FIT_MANY = [
    ("a typo in --free", ["--free", "gama=0:3"], "unknown free quantity 'gama'"),
    ("an unknown --model", ["--model", "aflc3", "--free", "gamma=0:3"], "unknown model 'aflc3'"),
    ("reversed bounds", ["--free", "gamma=3:0"], "lower < upper"),
    ("--restarts 0", ["--free", "gamma=0:3", "--restarts", "0"], "restarts must be a positive integer"),
    ("a missing --params", ["--free", "gamma=0:3", "--params", "missing.json"], "missing.json"),
    ("a malformed --params", ["--free", "gamma=0:3", "--params", "{bad}"], r"{bad}, line 1, column 2"),
]


@pytest.mark.parametrize("args, message", [c[1:] for c in FIT_MANY], ids=[c[0] for c in FIT_MANY])
def test_fit_many_refuses_bad_arguments_before_ray_and_keeps_the_earlier_result(tmp_path, monkeypatch, args, message):
    ray = pytest.importorskip("ray")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "{bad}").write_text("{not json")
    out = tmp_path / "out"
    out.mkdir()
    (out / "fit_many.csv").write_text("an earlier, good result\n")
    with pytest.raises(SystemExit, match=message) as e:
        population.main(["--data", str(_data_set(tmp_path / "s")), *args, "--out", str(out)])
    assert "\n" not in str(e.value) and not ray.is_initialized()
    assert (out / "fit_many.csv").read_text() == "an earlier, good result\n" and sorted(
        p.name for p in out.iterdir()
    ) == ["fit_many.csv"]


COMMANDS = [
    (
        "train.py --learning_rate -1",
        ["agents/train.py", "--learning_rate", "-1"],
        r"--learning_rate must be in \(0, inf\)",
    ),
    ("train.py --gamma 2", ["agents/train.py", "--gamma", "2"], r"--gamma must be in \(0, 1\]"),
    ("evaluate.py --checkpoint /nonexist", ["agents/evaluate.py", "--checkpoint", "/nonexist"], "not a run folder"),
    ("evaluate.py --seeds -1", ["agents/evaluate.py", "--seeds", "-1"], "--seeds must be non-negative"),
    ("evaluate.py --threads 0", ["agents/evaluate.py", "--threads", "0"], "--threads must be a positive integer"),
    (
        "evaluate.py --displacements 50",
        ["agents/evaluate.py", "--displacements", "50"],
        r"--displacements: .*\[0, 20\] mm",
    ),
    (
        "evaluate.py --plants with --env stimulation",
        ["agents/evaluate.py", "--env", "stimulation", "--plants", "default"],
        "--plants: the stimulation suite has one plant",
    ),
    (
        "evaluate.py --targets with --env stimulation",
        ["agents/evaluate.py", "--env", "stimulation", "--targets", "step"],
        "--targets: the stimulation suite .* mixes every target kind",
    ),
    (
        "evaluate.py --env-kwargs typo",
        ["agents/evaluate.py", "--env", "stimulation", "--env-kwargs", '{"fatigue_rat": 1}'],
        "--env-kwargs for --env stimulation: .*unknown keyword 'fatigue_rat'; did you mean 'fatigue_rate'",
    ),
    (
        "evaluate.py --env-kwargs a force keyword for both tasks",
        ["agents/evaluate.py", "--env-kwargs", '{"fatigue_rate": 0.01}'],
        "--env-kwargs for --env force: .*unknown keyword 'fatigue_rate'",
    ),
    ("evaluate.py --env-kwargs not an object", ["agents/evaluate.py", "--env-kwargs", "[1]"], "must be a JSON object"),
    (
        "evaluate.py --env-kwargs the suite's own",
        ["agents/evaluate.py", "--env-kwargs", '{"backend": "eager"}'],
        "--env-kwargs: backend: set by the suite",
    ),
]


@pytest.mark.parametrize("argv, message", [c[1:] for c in COMMANDS], ids=[c[0] for c in COMMANDS])
def test_agents_scripts_refuse_bad_arguments_in_one_line_and_write_nothing(tmp_path, argv, message):
    out = tmp_path / "out"
    run = subprocess.run(
        [sys.executable, str(ROOT / argv[0]), *argv[1:], "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert run.returncode == 2, run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert "error:" in last and __import__("re").search(message, last), run.stderr
    assert not out.exists()


def test_env_speed_checks_the_myosuite_interpreter_first(capsys):
    with pytest.raises(SystemExit):
        env_speed.main(["--myosuite-python", "/nope/python"])
    assert "--myosuite-python /nope/python: no such executable" in capsys.readouterr().err


def test_make_sb3_vec_env_without_sb3_says_what_to_install(monkeypatch):
    # As if never installed, even where an earlier test imported it.
    for name in [n for n in sys.modules if n.split(".")[0] == "stable_baselines3"] + ["stable_baselines3"]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.delitem(sys.modules, "aflc_gym.envs.sb3", raising=False)
    with pytest.raises(ModuleNotFoundError, match=r"pip install 'aflc-gym\[rl\]'"):
        aflc_gym.envs.make_sb3_vec_env(2)


def test_curves_take_numbers_and_numpy_arrays():
    curve = ActiveForceLengthCurve()
    at_one = curve(torch.tensor([1.0], dtype=torch.float64))
    assert curve(1.0).dtype == torch.float64 and torch.equal(curve(1.0).reshape(1), at_one)
    assert torch.equal(curve(np.array([1.0])), at_one)
    assert curve(np.array([1.0], dtype=np.float32)).dtype == torch.float32


def test_muscle_params_compare_by_value():
    assert MuscleParams.cat_soleus() == MuscleParams.cat_soleus()
    assert MuscleParams.from_dict(SOLEUS.to_dict()) == SOLEUS and hash(
        MuscleParams.from_dict(SOLEUS.to_dict())
    ) == hash(SOLEUS)
    assert SOLEUS != SOLEUS.replace(max_isometric_force=21.0)
    batch = SOLEUS.replace(max_isometric_force=torch.tensor([20.0, 22.0]))
    assert MuscleParams.from_dict(batch.to_dict()) == batch and batch != SOLEUS.replace(
        max_isometric_force=torch.tensor([20.0, 23.0])
    )
    assert SOLEUS != SOLEUS.replace(
        tendon_force_length=SOLEUS.tendon_force_length.__class__(stiffness_at_one_norm_force=25.0)
    )


def test_fit_says_whether_it_converged():
    free = {"max_isometric_force": (5, 50)}
    assert fit.fit("millard", TRIALS, free, restarts=2).converged
    with pytest.warns(UserWarning, match="fit stopped at max_iterations=1"):
        assert not fit.fit("millard", TRIALS, free, restarts=2, max_iterations=1).converged


def test_an_interrupted_validate_keeps_its_finished_experiments_and_resumes(tmp_path, monkeypatch):
    ran = []

    def finished(out, progress=None):
        ran.append("finished")
        progress("one")
        return validate.Experiment(
            "finished", "a source", rows=[("finished", "millard", "rmse", 1.0, 2.0, 1.0)], tables=["| table |"]
        )

    def interrupted(out, progress=None):
        ran.append("interrupted")
        raise KeyboardInterrupt

    monkeypatch.setattr(validate, "EXPERIMENTS", {"finished": finished, "interrupted": interrupted})
    monkeypatch.setattr(validate, "FITS", {"finished": 1, "interrupted": 1})
    (tmp_path / "validate.csv").write_text("an earlier, good result\n")
    with pytest.raises(SystemExit, match="1 finished experiment.* --resume"):
        validate.main(["--out", str(tmp_path)])
    assert (tmp_path / "validate.csv").read_text() == "an earlier, good result\n"
    assert json.loads((tmp_path / "experiments" / "finished.json").read_text())["rows"][0][3] == 1.0

    monkeypatch.setitem(validate.EXPERIMENTS, "interrupted", finished)
    ran.clear()
    validate.main(["--out", str(tmp_path), "--resume"])
    assert ran == ["finished"]  # only the experiment that had not finished ran again
    assert (tmp_path / "validate.csv").read_text().count("finished,millard,rmse") == 2
