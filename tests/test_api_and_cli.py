"""The public API and the command line as a new user meets them: shapes, dtypes, input types, messages, the CLI, the wheel."""

import json
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest
import torch

import aflc_gym
from aflc_gym import cli, curves, results
from aflc_gym.harness import accuracy, oracle, speed
from aflc_gym.harness.benchmark import cli as bench_cli
from aflc_gym.harness.benchmark import dataset, pipeline

ROOT = Path(__file__).resolve().parents[1]
P = aflc_gym.MuscleParams.cat_soleus()
L0 = P.reference_mt_length()


def _trial(n=None, steps=50):
    t = np.arange(steps) * 1e-3
    lmt = L0 + 0.002 * np.sin(2 * np.pi * 3 * t)
    act = 0.3 + 0.2 * np.sin(2 * np.pi * 2 * t)
    if n is not None:
        lmt, act = np.tile(lmt[:, None], (1, n)), np.tile(act[:, None], (1, n))
    return lmt, act


# -- 1. the data ship with the package -----------------------------------------


def test_shipped_data_are_found_through_the_package():
    folder = dataset.shipped_data()
    assert (folder / "manifest.json").is_file()
    assert (folder / "real" / "PROVENANCE.md").is_file()
    assert len(list((folder / "real").glob("LICENSE-*.txt"))) == 2
    manifest, recordings = dataset.load(folder)
    assert manifest["synthetic"] is True and len(recordings) == 18


@pytest.mark.slow  # builds a wheel
def test_wheel_runs_the_benchmark_outside_the_source_tree(tmp_path):
    """Build a wheel, install it with --no-deps into a fresh venv on top of the
    tested stack, and run the main job from an unrelated folder."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "aflc_gym", src / "aflc_gym", ignore=ignore)
    shutil.copytree(ROOT / "data", src / "data", ignore=ignore)
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(src)],
        check=True,
        capture_output=True,
    )
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    site = Path(
        subprocess.run(
            [str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    # The tested stack, without this checkout's editable install (a .pth in
    # an added folder is not executed, so its import hook stays out).
    (site / "tested_stack.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    wheel = next(wheels.glob("aflc_gym-*.whl"))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(venv / "bin" / "python"),
            "install",
            "-q",
            "--no-deps",
            str(wheel),
        ],
        check=True,
        capture_output=True,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "HOME": str(tmp_path), "MPLBACKEND": "Agg"}
    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import aflc_gym; print(aflc_gym.__file__)"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert str(site) in where and str(ROOT) not in where
    preset = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import aflc_gym; aflc_gym.MuscleParams.cat_soleus_scott1996()"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
    )
    assert preset.returncode == 0, preset.stderr[-2000:]
    run = subprocess.run(
        [str(venv / "bin" / "aflc-gym"), "benchmark", "--out", "out"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "SYNTHETIC" in run.stdout
    assert (elsewhere / "out" / "rmse.csv").is_file() and (elsewhere / "out" / "gamma.png").is_file()


# -- 2. a batch of one stays a batch --------------------------------------------


@pytest.mark.parametrize("model", ["millard", "millard-rigid", "aflc1", "aflc2"])
def test_a_batch_of_one_keeps_its_shape(model):
    lmt1, act1 = _trial(1)
    lmt2, act2 = _trial(2)
    lmt, act = _trial()
    one = aflc_gym.simulate(model, lmt1, act1, dt=1e-3)
    two = aflc_gym.simulate(model, lmt2, act2, dt=1e-3)
    flat = aflc_gym.simulate(model, lmt, act, dt=1e-3)
    for name in one._fields:
        a = getattr(one, name)
        assert a.shape == ((50,) if name == "time" else (50, 1)), name
        assert getattr(flat, name).shape == (50,), name
        if name != "time":
            torch.testing.assert_close(a[:, 0], getattr(two, name)[:, 0])
            torch.testing.assert_close(a[:, 0], getattr(flat, name))


def test_a_batch_of_one_from_any_input_keeps_its_shape():
    lmt, act = _trial()
    lmt1, act1 = _trial(1)
    assert aflc_gym.simulate("millard", lmt, act1, dt=1e-3).force.shape == (50, 1)
    assert aflc_gym.simulate("millard", lmt1, act, dt=1e-3).force.shape == (50, 1)
    assert aflc_gym.simulate("millard", lmt, excitation=act1, dt=1e-3).activation.shape == (50, 1)
    p1 = P.replace(max_isometric_force=torch.tensor([22.0]))
    assert aflc_gym.simulate("millard", lmt, act, dt=1e-3, params=p1).force.shape == (50, 1)
    assert aflc_gym.simulate("aflc1", lmt, act, dt=1e-3, gamma=torch.tensor([0.2])).force.shape == (50, 1)


def test_pipeline_with_a_single_moving_trial_matches_the_batch():
    t = np.arange(201) * 1e-3
    recs = []
    for rate in (10.0, 20.0):
        for d in (0.0, 8.0):
            lmt = L0 + 1e-3 * d * np.sin(2 * np.pi * 2 * t)
            force = aflc_gym.simulate("aflc1", lmt, np.full(len(t), rate / 40), dt=1e-3, gamma=0.3).force.numpy()
            recs.append(dataset.Recording(f"d{d}_{rate}", d, "constant", rate, t, lmt, force, np.zeros(len(t))))
    both = {(r, m, src): e for _, _, r, m, src, e, _ in pipeline.run(recs, P).rmse}
    one = {(r, m, src): e for _, _, r, m, src, e, _ in pipeline.run(recs[:2], P).rmse}
    assert len(one) == 3 * 2
    for key, e in one.items():
        assert e == pytest.approx(both[key], rel=1e-9), key


@pytest.mark.skipif(not oracle.available(), reason="needs opensim==4.6")
@pytest.mark.slow  # an OpenSim sweep
def test_accuracy_with_one_trial_reports_the_same_order_as_with_two(capsys, tmp_path):
    cells = {}
    for n in (1, 2):
        accuracy.main(["--trials", str(n), "--steps-ms", "1", "--iterations", "2", "--out", str(tmp_path)])
        out = capsys.readouterr().out
        row = next(line for line in out.splitlines() if line.startswith("| millard | 1 |"))
        cells[n] = float(re.search(r"\| ([0-9.]+) \(", row).group(1))
    assert cells[1] < 0.01 and cells[2] < 0.01  # % of f_o; broadcasting gave ~48 %


# -- 3. OpenSim is optional ----------------------------------------------------


@pytest.mark.slow  # an OpenSim sweep
def test_without_opensim_accuracy_says_what_to_install_and_speed_falls_back(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "opensim", None)  # import opensim now raises ImportError
    assert not oracle.available()
    with pytest.raises(SystemExit, match=r"pip install 'aflc-gym\[oracle\]'"):
        accuracy.main(["--trials", "1"])
    speed.main(
        [
            "--models",
            "millard",
            "--sizes",
            "1",
            "--steps",
            "5",
            "--repeats",
            "1",
            "--backends",
            "eager",
            "--out",
            str(tmp_path),
        ]
    )
    out = capsys.readouterr().out
    assert "Skipping the OpenSim comparison" in out and "| millard | cpu | eager |" in out
    with pytest.raises(ModuleNotFoundError, match="opensim==4.6"):
        oracle.opensim_trial("millard", np.full(3, L0), np.full(3, 0.5), dt=1e-3)


# -- 4. --out is checked before the work ----------------------------------------


def test_unwritable_out_fails_before_any_work(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setattr(pipeline, "run", lambda *a, **k: pytest.fail("benchmarked before checking --out"))
    monkeypatch.setattr(bench_cli, "generate", lambda *a, **k: pytest.fail("generated before checking --out"))
    with pytest.raises(SystemExit, match="is not a writable folder"):
        bench_cli.benchmark_main(["--out", str(blocker / "sub")])
    with pytest.raises(SystemExit, match="is not a writable folder"):
        bench_cli.generate_main(["--out", str(blocker)])
    assert results.writable_dir(tmp_path / "a" / "b").is_dir()


def test_a_bad_data_folder_fails_before_out_is_made(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match="manifest.json: not found"):
        bench_cli.benchmark_main(["--data", str(tmp_path / "missing"), "--out", str(out)])
    assert not out.exists()


# -- 6. dtypes -----------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_is_refused_clearly(dtype):
    lmt, act = _trial()
    with pytest.raises(TypeError, match="float32 or float64"):
        aflc_gym.simulate("millard", torch.tensor(lmt, dtype=dtype), act, dt=1e-3)
    with pytest.raises(TypeError, match="float32 or float64"):
        curves.active_force_length(torch.ones(3, dtype=dtype))


def test_integer_and_float32_inputs_work():
    lmt, act = _trial()
    f32 = aflc_gym.simulate("millard", torch.tensor(lmt, dtype=torch.float32), act, dt=1e-3).force
    f64 = aflc_gym.simulate("millard", lmt, act, dt=1e-3).force
    assert f32.dtype == torch.float32
    torch.testing.assert_close(f32.double(), f64, atol=1e-3, rtol=0)


# -- 9. manifest messages --------------------------------------------------------


def _dataset(tmp_path, **entry_changes):
    name = "d0mm_constant_10hz.csv"
    manifest = json.loads((dataset.shipped_data() / "manifest.json").read_text())
    manifest["trials"] = [dict(t, **entry_changes) for t in manifest["trials"] if t["file"] == name]
    shutil.copy(dataset.shipped_data() / name, tmp_path / name)
    return manifest


def _load(tmp_path, manifest):
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    return dataset.load(tmp_path)


@pytest.mark.parametrize(
    "change,match",
    [
        (
            lambda m: m["trials"][0].update(rate_hz="ten"),
            r"trials\[0\]\.rate_hz: must be a non-negative number, got 'ten'",
        ),
        (lambda m: m["trials"][0].update(displacement_mm=None), r"trials\[0\]\.displacement_mm"),
        (lambda m: m.update(muscle={"f_o": 30}), r"muscle: unknown field\(s\) f_o"),
        (
            lambda m: m.update(muscle={"max_isometric_force": -3}),
            r"muscle: max_isometric_force must be in \(0, inf\) N, got -3",
        ),
        (lambda m: m.update(muscle=[1]), r"'muscle' must be an object"),
        (lambda m: m.update(trials={"file": "x.csv"}), r"'trials' must be a non-empty list"),
        (lambda m: m.update(trials=["x.csv"]), r"trials\[0\]: expected an object"),
        (lambda m: m.update(synthetic="yes"), r"'synthetic' must be true or false"),
    ],
)
def test_manifest_errors_are_one_line_naming_file_and_field(tmp_path, change, match):
    manifest = _dataset(tmp_path)
    change(manifest)
    with pytest.raises(dataset.DataError, match=match) as info:
        _load(tmp_path, manifest)
    assert "manifest.json" in str(info.value) and "\n" not in str(info.value)


def test_a_trial_file_that_is_a_folder_is_named(tmp_path):
    manifest = _dataset(tmp_path, file="folder.csv")
    (tmp_path / "folder.csv").mkdir()
    with pytest.raises(
        dataset.DataError, match=r"folder.csv: listed in the manifest \(trials\[0\]\.file\) but is not a file"
    ):
        _load(tmp_path, manifest)


def test_manifest_muscle_reaches_the_models(tmp_path):
    manifest = _dataset(tmp_path)
    manifest["muscle"] = {"max_isometric_force": 30.0, "tendon_force_length": {"stiffness_at_one_norm_force": 40.0}}
    loaded, _ = _load(tmp_path, manifest)
    p = dataset.muscle_params(loaded)
    assert p.max_isometric_force == 30.0 and p.tendon_force_length.stiffness_at_one_norm_force == 40.0
    assert p.optimal_fiber_length == P.optimal_fiber_length  # the rest stays the cat-soleus preset


# -- 10. input types -----------------------------------------------------------


def test_numpy_and_tensor_scalars_are_accepted():
    lmt, act = _trial()
    ref = aflc_gym.simulate("aflc1", lmt, act, dt=1e-3, gamma=0.2).force
    for dt in (np.float32(1e-3), np.float64(1e-3), torch.tensor(1e-3)):
        torch.testing.assert_close(
            aflc_gym.simulate("aflc1", lmt, act, dt=dt, gamma=0.2).force, ref, rtol=1e-6, atol=1e-6
        )
    torch.testing.assert_close(aflc_gym.simulate("aflc1", lmt, act, dt=1e-3, gamma=np.float64(0.2)).force, ref)
    p = aflc_gym.MuscleParams.cat_soleus(
        max_isometric_force=np.float64(22.0), optimal_fiber_length=np.array([0.038, 0.04])
    )
    assert isinstance(p.max_isometric_force, float)
    assert isinstance(p.optimal_fiber_length, torch.Tensor) and p.batch_size() == 2
    assert aflc_gym.simulate("millard", lmt, act, dt=1e-3, params=p).force.shape == (50, 2)


@pytest.mark.parametrize(
    "kwargs,exc,match",
    [
        (dict(lmt=np.zeros(0), activation=np.zeros(0)), ValueError, r"lmt has no samples: a trial needs T >= 1"),
        (dict(gamma="0.1"), TypeError, r"gamma must be a number or a tensor of shape \(N,\), got '0.1'"),
        (dict(dt="1e-3"), ValueError, "dt must be a positive number of seconds, got '1e-3'"),
        (dict(dt=True), ValueError, "dt must be a positive number of seconds, got True"),
        (dict(dt=torch.tensor([1e-3, 1e-3])), ValueError, "dt must be a positive number of seconds"),
    ],
)
def test_bad_types_are_refused_with_the_value_shown(kwargs, exc, match):
    lmt, act = _trial()
    kwargs = {"lmt": lmt, "activation": act, "dt": 1e-3, **kwargs}
    with pytest.raises(exc, match=match):
        aflc_gym.simulate("aflc1", **kwargs)


def test_pennation_error_shows_both_values():
    with pytest.raises(
        ValueError, match=r"pennation_angle \(1.2 rad\) must be smaller than maximum_pennation_angle \(1 rad\)"
    ):
        aflc_gym.MuscleParams.cat_soleus(pennation_angle=1.2, maximum_pennation_angle=1.0)


def test_muscle_params_json_round_trip(tmp_path):
    p = aflc_gym.MuscleParams.cat_soleus(
        optimal_fiber_length=torch.tensor([0.038, 0.041]),
        active_force_length=curves.ActiveForceLengthCurve(minimum_value=0.0),
    )
    p.save(tmp_path / "p.json")
    q = aflc_gym.MuscleParams.load(tmp_path / "p.json")
    assert q.to_dict() == p.to_dict()
    lmt, act = _trial(2)
    torch.testing.assert_close(
        aflc_gym.simulate("millard", lmt, act, dt=1e-3, params=q).force,
        aflc_gym.simulate("millard", lmt, act, dt=1e-3, params=p).force,
    )
    assert json.loads((tmp_path / "p.json").read_text())["units"]["max_isometric_force"] == "N"
    (tmp_path / "bad.json").write_text('{"max_isometric_force": 22, "f_o": 1}')
    with pytest.raises(ValueError, match=r"bad.json: unknown field\(s\) f_o"):
        aflc_gym.MuscleParams.load(tmp_path / "bad.json")


# -- 11. the first call is fast --------------------------------------------------


def test_curve_tables_meet_their_tolerance_with_fresh_parameters():
    """Tables are built anew (parameters never seen before) and still meet
    the stated error bounds against the exact Bezier curve."""
    c = curves.ActiveForceLengthCurve(min_active_norm_fiber_length=0.45 + 1e-4 * np.random.default_rng().random())
    table, x0, inv_h, _ = c._build_table()
    x = torch.linspace(*c.x_range, 20001, dtype=torch.float64)
    value, slope = c.value_and_slope(x)
    exact_value, exact_slope = c.exact(x)
    assert (value - exact_value).abs().max() < 1e-9
    assert (slope - exact_slope).abs().max() < 1e-6


def test_exact_curve_solve_converges_everywhere():
    for c in (
        curves.ActiveForceLengthCurve(minimum_value=0.0),
        curves.ForceVelocityCurve(),
        curves.TendonForceLengthCurve(),
    ):
        x = torch.linspace(*c.x_range, 50001, dtype=torch.float64)
        value, slope = c.exact(x)
        # At the knots the curve passes through its corner points exactly.
        knots_x = c._px[:, 0]
        kv, _ = c.exact(knots_x)
        torch.testing.assert_close(kv, c._py[:, 0], atol=1e-13, rtol=0)
        assert torch.isfinite(value).all() and torch.isfinite(slope).all()


# -- 12. the command line --------------------------------------------------------


def test_unknown_command_and_version(capsys):
    assert cli.main(["bogus"]) == 2
    assert "unknown command 'bogus'" in capsys.readouterr().err
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"aflc-gym {aflc_gym.__version__}"


@pytest.mark.parametrize(
    "command", ["benchmark", "generate-data", "accuracy", "speed", "env-speed", "validate", "fit-many", "fit-fatigue"]
)
def test_every_option_has_help(command, capsys):
    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    lines = capsys.readouterr().out.splitlines()
    starts = [i for i, line in enumerate(lines) if re.match(r"^  --?[a-z]", line)]
    assert starts
    for i in starts:
        first = lines[i].strip()
        # argparse puts the help two spaces after the option, or on the next line.
        helped = len(re.split(r"\s{2,}", first)) > 1 or (i + 1 < len(lines) and lines[i + 1].startswith(" " * 8))
        assert helped, f"{command}: {first} has no help text"


# -- 8. env edges ------------------------------------------------------------------


def test_stepping_after_truncation_asks_for_reset():
    import gymnasium as gym

    env = gym.make("aflc_gym/ForceTracking-v0", episode_steps=3, disable_env_checker=True).unwrapped
    env.reset(seed=0)
    for _ in range(3):
        *_, truncated, _ = env.step(np.array([0.3], np.float32))
    assert truncated
    with pytest.raises(RuntimeError, match=r"episode ended .*call reset\(\)"):
        env.step(np.array([0.3], np.float32))
    env.reset()
    env.step(np.array([0.3], np.float32))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_every_non_finite_action_is_refused_alike(bad):
    venv = aflc_gym.ForceTrackingVectorEnv(3)
    venv.reset(seed=0)
    before = venv.state
    with pytest.raises(ValueError, match="NaN or inf; the environment state was left unchanged"):
        venv.step(np.array([[0.2], [bad], [0.4]], np.float32))
    assert venv.state is before


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(effort_weight=float("inf")), r"effort_weight must be a finite number"),
        (dict(effort_weight=float("nan")), r"effort_weight must be a finite number"),
        (dict(control_dt="0.01"), r"control_dt must be a positive number of seconds"),
    ],
)
def test_env_constants_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        aflc_gym.ForceTrackingVectorEnv(2, **kwargs)


def test_a_single_target_kind_may_be_a_string():
    venv = aflc_gym.ForceTrackingVectorEnv(2, targets="step")
    assert venv.config.targets == ("step",)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message where CUDA is missing")
def test_cuda_without_cuda_fails_at_construction():
    with pytest.raises(ValueError, match="device 'cuda': CUDA is not available"):
        aflc_gym.ForceTrackingVectorEnv(2, device="cuda")
    with pytest.raises(ValueError, match="'banana' is not a torch device"):
        aflc_gym.ForceTrackingVectorEnv(2, device="banana")


def test_make_vec_renders_rgb_arrays():
    import gymnasium as gym

    venv = gym.make_vec(
        "aflc_gym/ForceTracking-v0",
        num_envs=4,
        vectorization_mode="vector_entry_point",
        render_mode="rgb_array",
        episode_steps=5,
    )
    venv.reset(seed=0)
    for _ in range(7):  # crosses an autoreset
        venv.step(np.full((4, 1), 0.5, np.float32))
    (frame,) = venv.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert len(venv.unwrapped._history) == 3  # the new episode: reset + 2 steps
