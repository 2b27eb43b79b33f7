"""The speed command's peers (issue 11): OpenSim in one integrate call, MuJoCo's muscle actuator."""

import platform

import numpy as np
import pytest

from aflc_gym.harness import env_speed, oracle, speed
from aflc_gym.params import MuscleParams

L0 = MuscleParams.cat_soleus().reference_mt_length()
needs_opensim = pytest.mark.skipif(not oracle.available(), reason="needs opensim==4.6")
needs_mujoco = pytest.mark.skipif(not speed._mujoco_available(), reason="needs mujoco")


@needs_opensim
def test_opensim_in_one_call_reports_its_own_steps_and_agrees_with_the_per_sample_run():
    lmt, act = speed._trial(200)
    one = oracle.opensim_one_call("millard", lmt, act, dt=speed.DT, accuracy=1e-7)
    t = one["time"]
    assert t[0] == 0.0 and np.isclose(t[-1], 0.199) and np.all(np.diff(t) > 0)
    # Its own steps, not the 200 samples: the point of the one-call mode.
    assert 2 < len(t) < 200 and one["seconds"] > 0
    stopped = oracle.opensim_trial("millard", lmt, act, dt=speed.DT, accuracy=1e-9, at=t)
    np.testing.assert_allclose(one["force"], stopped["force"], atol=1e-2)  # N, of ~10 N
    np.testing.assert_allclose(stopped["time"], t)


@needs_opensim
@pytest.mark.slow  # times peers, or compiles
def test_opensim_sweep_gets_more_accurate_as_the_accuracy_tightens():
    rows, ours, per_sample = speed.opensim_speed(100, 1, accuracies=(1e-3, 1e-8))
    (_, _, loose), (_, _, tight) = rows
    assert tight < 1e-2 * loose
    assert 0 < ours < 0.05  # N: float32 at dt = 1 ms against OpenSim at 1e-9
    assert per_sample > 0


@needs_mujoco
def test_mujoco_layouts_step_every_muscle():
    from mujoco import rollout

    runs = speed.mujoco_runs(32, 10, layouts=(1, 16, 64))
    assert list(runs) == [1, 16]  # 64 muscles per model > N is skipped
    for k, run in runs.items():
        state, _ = run()
        assert run.args[0].nu == k and state.shape[:2] == (32 // k, 10)  # models x steps
        # Every call writes the same buffer, as a loop reusing it would.
        assert state is run.keywords["state"]
    rollout.shutdown_persistent_pool()


def test_rounds_call_everything_once_first_then_time_each_round_side_by_side():
    calls = []
    first, seconds = speed.rounds({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, 3, "test")
    assert calls == ["a", "b"] * 4  # the untimed first calls, then 3 rounds of both
    assert set(first) == set(seconds) == {"a", "b"} and all(v >= 0 for v in (*first.values(), *seconds.values()))


@needs_mujoco
def test_mujoco_muscles_respond_to_the_excitation():
    import mujoco

    model = speed._mujoco_model(2, MuscleParams.cat_soleus())
    data = mujoco.MjData(model)
    data.ctrl[:] = [0.0, 1.0]
    for _ in range(200):
        mujoco.mj_step(model, data)
    assert data.act[0] < 0.05 < 0.9 < data.act[1]
    assert abs(data.actuator_force[1]) > 10 * abs(data.actuator_force[0])


@pytest.mark.slow  # times peers, or compiles
def test_speed_prints_the_peers_side_by_side(capsys, tmp_path):
    speed.main(
        [
            "--models",
            "millard",
            "--sizes",
            "1",
            "16",
            "--steps",
            "20",
            "--repeats",
            "1",
            "--backends",
            "eager",
            "--out",
            str(tmp_path),
        ]
    )
    out = capsys.readouterr().out
    assert (tmp_path / "tables" / "rates.md").read_text() in out  # what it printed is what it kept
    assert "| millard | cpu | eager |" in out
    assert "N=16, each muscle on a random trial of its own" in out and "- cpu, eager:" in out
    assert "N=16, each call writing into the Trajectory of the call before (simulate(out=...))" in out
    assert "x the table's)" in out
    if platform.libc_ver()[0] == "glibc":
        assert "N=16, cpu, in a process whose allocator keeps the memory a call frees" in out
        assert "MALLOC_MMAP_THRESHOLD_=1073741824 MALLOC_TRIM_THRESHOLD_=4294967296" in out
    assert out.count("- cpu, eager:") == 2 + (platform.libc_ver()[0] == "glibc")
    if oracle.available():
        assert "integrated in one Manager.integrate call" in out and "x OpenSim at matched accuracy" in out
        assert "stopping at every sample instead" in out
    if speed._mujoco_available():
        assert "| 16 | 1 |" in out and "MuJoCo's best layout" in out
        assert "cpu, eager, out=:" in out
        if platform.libc_ver()[0] == "glibc":
            assert "cpu, eager, freed memory kept:" in out


def test_speed_prints_a_vexat_steps_cost_in_millard_steps(capsys, tmp_path):
    argv = "--models millard vexat --sizes 1 3 --steps 5 --repeats 1".split() + ["--out", str(tmp_path)]
    speed.main([*argv, "--backends", "eager", "--long-steps", "0", "--no-opensim", "--no-mujoco"])
    out = capsys.readouterr().out
    assert "| vexat | cpu | eager |" in out
    (line,) = [x for x in out.splitlines() if x.startswith("- cpu: N=1: ")]
    assert line.count("x") == 2 and ", N=3: " in line
    assert list(speed.core_runs(["vexat"], [2], 3, ["eager", "compile"], ["cpu"])) == [("vexat", "cpu", "eager", 2)]
    with pytest.raises(SystemExit):
        speed.main([*argv, "--baseline", "HEAD"])


def test_reused_runs_write_into_the_last_calls_trajectory():
    ((key, run),) = speed.reused_runs(3, 20, ["eager"], ["cpu"]).items()
    assert key == ("millard", "cpu", "eager", 3)
    first = run()
    where = first.force.data_ptr()
    assert run() is first and first.force.data_ptr() == where and first.force.shape == (20, 3)


def test_mixed_runs_give_each_muscle_its_own_trial():
    ((key, run),) = speed.mixed_runs(3, 20, ["eager"], ["cpu"]).items()
    assert key == ("millard", "cpu", "eager", 3)
    _, lmt, act = run.__wrapped__.args  # a partial under torch.no_grad
    assert lmt.shape == act.shape == (20, 3)
    assert not any(lmt[:, i].equal(lmt[:, j]) or act[:, i].equal(act[:, j]) for i, j in ((0, 1), (0, 2), (1, 2)))
    assert run().force.shape == (20, 3)


def test_speed_refuses_cuda_without_cuda(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(SystemExit):
        speed.main(["--devices", "cuda", "--no-opensim", "--no-mujoco", "--out", str(tmp_path)])


@pytest.mark.slow  # times peers, or compiles
def test_env_speed_times_every_env_in_rounds_and_a_single_env_within_its_episode():
    import gymnasium as gym

    from aflc_gym.envs.force_tracking import ForceTrackingVectorEnv

    steps = {}

    def counted(env, key):
        step = env.step

        def counting(action):
            steps[key] = steps.get(key, 0) + 1
            return step(action)

        env.step = counting
        return env

    jobs = {
        ("single", 1): (lambda n: counted(gym.make("aflc_gym/ForceTracking-v0"), "single"), False, False),
        ("random", 1): (lambda n: counted(gym.make("aflc_gym/ForceTracking-v0"), "random"), False, True),
        ("vector", 3): (lambda n: counted(ForceTrackingVectorEnv(n), "vector"), True, False),
    }
    # A first timing and two rounds, of a whole episode each for the single
    # env: it is reset before each (it refuses a step past its episode).
    rates, first = env_speed._rates(jobs, 4, 2, steps_one=env_speed.EPISODE_STEPS)
    assert steps == {"single": 3 * env_speed.EPISODE_STEPS, "random": 3 * env_speed.EPISODE_STEPS, "vector": 3 * 4}
    assert set(rates) == set(first) == set(jobs)
    assert all(v > 0 for v in (*rates.values(), *first.values()))
    for flag in ("--steps", "--steps-one"):
        with pytest.raises(SystemExit):
            env_speed.main([flag, str(env_speed.EPISODE_STEPS + 1)])


def test_a_baseline_and_this_tree_take_turns_going_first(monkeypatch):
    import subprocess

    order = []
    run = subprocess.run

    def recorded(argv, **kwargs):
        if argv[1:2] == ["-c"]:
            order.append(argv[3])
        return run(argv, **kwargs)

    monkeypatch.setattr(subprocess, "run", recorded)
    child = "import sys; print('{\"rate\": %d}' % len(sys.argv[1]))"
    ours, base = speed.against_baseline("HEAD", child, {}, 4, "test")
    trees = sorted(set(order), key=order.index)
    assert len(trees) == 2 and order == [trees[0], trees[1], trees[1], trees[0]] * 2
    assert ours["rate"] > 0 and base["rate"] > 0


@pytest.mark.slow  # a fresh process steps two single envs through a whole episode
def test_the_baselines_timing_process_takes_a_whole_episode_of_one_env():
    """``env-speed --baseline``'s child, on this tree, at the largest --steps-one it accepts."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    tree = str(Path(env_speed.__file__).resolve().parents[2])
    config = {"sizes": [2], "steps": 2, "steps_one": env_speed.EPISODE_STEPS}
    run = subprocess.run(
        [sys.executable, "-c", env_speed._BASELINE_CHILD, tree, json.dumps(config)], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr[-2000:]
    rates = json.loads(run.stdout.strip().splitlines()[-1])
    single = {"single env, gym.make", "single env, gym.make, random actions"}
    assert {"ready, s", "native vector env, numpy, num_envs=2"} | single <= set(rates)
    assert all(v > 0 for v in rates.values())


@pytest.mark.slow  # times peers, or compiles
def test_myosuite_peer_runs_in_the_interpreter_it_is_given_and_is_printed_beside_ours(tmp_path, capsys):
    import argparse
    import json
    import stat

    # A stand-in interpreter: MyoSuite lives in its own venv, absent here.
    fake = tmp_path / "python"
    peer = {
        "env_id": env_speed.MYOSUITE_ENV,
        "rate": 2000.0,
        "rate_random": 2500.0,
        "muscles": 6,
        "substeps": 10,
        "timestep_s": 0.002,
        "dofs": 1,
        "myosuite": "3.0.0",
        "mujoco": "4.0.1",
    }
    fake.write_text(f"#!/bin/sh\necho \"$@\" > {tmp_path}/argv\necho 'MyoSuite banner'\necho '{json.dumps(peer)}'\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    args = argparse.Namespace(myosuite_python=str(fake), steps=3, steps_one=7, repeats=2)
    kept = {}
    env_speed._myosuite_peer(
        args,
        {("single env, gym.make, compiled step", 1): 3000.0, ("single env, gym.make, random actions", 1): 500.0},
        lambda section, text: (print(text), kept.setdefault(section, []).append(text)),
    )
    out = capsys.readouterr().out
    assert "\n".join(kept["peer"]) in out
    assert "2e+03 env-steps/s" in out and "6 MuJoCo muscle actuators" in out
    assert "single env, gym.make, compiled step: 1.5x MyoSuite's env-steps/s (the same kind of actions)" in out
    assert "random actions: 2.5e+03 env-steps/s" in out
    assert "single env, gym.make, random actions: 0.2x MyoSuite's env-steps/s (the same kind of actions)" in out
    argv = (tmp_path / "argv").read_text().split()
    assert argv[0].endswith("myosuite_rate.py") and argv[1:] == [env_speed.MYOSUITE_ENV, "7", "2"]
    fake.write_text("#!/bin/sh\necho 'No module named myosuite' >&2\nexit 1\n")
    with pytest.raises(SystemExit, match="No module named myosuite"):
        env_speed._myosuite_peer(args, {}, lambda section, text: None)


@pytest.mark.parametrize("empty_cache", [False, True])
@pytest.mark.slow  # times peers, or compiles
def test_first_call_is_timed_in_a_fresh_process(empty_cache):
    assert 0 < speed.first_call_seconds(empty_cache) < 60


def test_tables_time_their_build_and_their_load():
    build, load = speed.table_seconds()
    assert build > 0 and load > 0


@pytest.mark.slow  # two fresh processes and a git worktree
def test_baseline_times_this_tree_and_a_commit_in_processes_of_their_own(capsys):
    rates = speed.baseline_speed("HEAD", ["millard"], [1, 3], steps=20, repeats=1)
    assert set(rates) == {("millard", 1), ("millard", 3)}
    assert all(ours > 0 and base > 0 for ours, base in rates.values())
    with pytest.raises(SystemExit, match="not a commit"):
        speed.baseline_speed("no-such-ref", ["millard"], [1], steps=20, repeats=1)


@pytest.mark.slow  # times fresh processes of two trees
def test_baseline_runs_this_tree_beside_a_commit(capsys, tmp_path):
    """speed and env-speed --baseline: one row per configuration, both trees timed, and their ratio."""
    speed.main(
        [
            "--baseline",
            "HEAD",
            "--models",
            "millard",
            "--sizes",
            "1",
            "--steps",
            "5",
            "--repeats",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    env_speed.main(
        [
            "--baseline",
            "HEAD",
            "--sizes",
            "1",
            "2",
            "--steps",
            "2",
            "--steps-one",
            "2",
            "--repeats",
            "1",
            "--out",
            str(tmp_path / "env"),
        ]
    )
    out = capsys.readouterr().out
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| ") and line.endswith("x |")]
    assert [r[0] for r in rows] == [
        "| millard",
        "| ready, s",
        "| single env, gym.make",
        "| single env, gym.make, random actions",
        "| stimulation: single env, gym.make",
        "| native vector env, numpy, num_envs=2",
        "| stimulation: native vector env, numpy, num_envs=2",
    ]
    assert all(float(r[-2]) > 0 and float(r[-3]) > 0 for r in rows)
