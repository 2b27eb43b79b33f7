"""agents/: baselines hold a constant target, evaluate.py on a tiny suite, train.py --resume."""

import csv
import dataclasses
import json
import signal
import pickle

import numpy as np
import pytest
import torch
from tqdm import tqdm


import aflc_gym
import baselines
import evaluate
import train


def hold(controller, level=0.4, steps=200, n=4, env=aflc_gym.ForceTrackingVectorEnv, **env_kwargs):
    """Track a constant target of ``level`` × the reachable force; mean |error| / f_o over the last half."""
    env = env(n, episode_steps=steps, **env_kwargs)
    obs, _ = env.reset(seed=0)
    target = torch.full_like(env.state.target, level * env.state.target.max().item() / 0.8)
    env.state = env.state._replace(target=target)
    obs = aflc_gym.envs.task.observe(env.config, env.state).numpy()
    controller.reset(n, env.config, env.state)
    errors = []
    for _ in range(steps - 1):
        obs = env.step(controller(obs))[0]
        errors.append(np.abs(obs[:, 0] - obs[:, 1]))
    return float(np.mean(errors[steps // 2 :]))


@pytest.mark.parametrize(
    "controller,bound",
    [
        (baselines.PID(), 0.01),
        (baselines.FeedforwardPI(), 0.01),
        (baselines.MPC(), 0.001),  # measured 2e-6
        (baselines.OracleMPC(), 0.001),
    ],
)
def test_feedback_controllers_hold_a_constant_target(controller, bound):
    assert hold(controller) < bound  # within 1 % of f_o once settled


def test_the_mpc_plans_beyond_the_preview_on_the_last_target_seen():
    assert hold(baselines.MPC(horizon=3), preview_steps=1) < 0.001
    assert hold(baselines.MPC(), preview_steps=0) < 0.001


@pytest.mark.parametrize("controller", [baselines.StimPID(), baselines.StimFeedforwardPI()])
def test_stimulation_feedback_controllers_hold_a_constant_target(controller):
    # Held by the rate, force ripples: at the 14-18 Hz this target needs, twitches
    # are not fused, so the error cannot fall to the excitation task's 1 %.
    error = hold(controller, steps=100, env=aflc_gym.StimulationTrackingVectorEnv)  # 2 s
    assert error < 0.1
    assert hold(baselines.StimConstant(0.0, 0.0), steps=100, env=aflc_gym.StimulationTrackingVectorEnv) > 3 * error


def test_recruitment_pid_at_a_fused_rate_holds_a_constant_target_closer_than_the_rate_pid():
    # At a fused rate the force hardly ripples, and it is nearly proportional to the recruited fraction.
    stim = dict(steps=100, env=aflc_gym.StimulationTrackingVectorEnv)
    error = hold(baselines.StimRecruitmentPID(), **stim)
    assert error < 0.03 and error < 0.5 * hold(baselines.StimPID(), **stim)
    controller, cfg = baselines.StimRecruitmentPID(), aflc_gym.envs.StimulationConfig()
    controller.reset(3, cfg)
    assert (controller(np.zeros((3, cfg.observation_size), np.float32))[:, 0] == controller.rate).all()


@pytest.mark.parametrize("controller", [baselines.StimMPC(), baselines.StimOracleMPC()])
def test_stimulation_mpcs_hold_a_constant_target(controller):
    error = hold(controller, steps=100, env=aflc_gym.StimulationTrackingVectorEnv)
    assert error < 0.03  # as close as the recruitment PID's bound


def test_the_stimulation_oracle_knows_the_plants_fatigue_and_the_mpc_predicts_its_own():
    """Each stimulation MPC's drive state follows the stimulation the env
    applied: the oracle's is the plant's own (its randomised fatigue rates);
    the nominal MPC's fatigues at the nominal rates."""
    env = aflc_gym.StimulationTrackingVectorEnv(3, randomize=0.3)
    obs, _ = env.reset(seed=5)
    oracle, mpc = baselines.StimOracleMPC(), baselines.StimMPC()
    oracle.reset(3, env.config, env.state)
    mpc.reset(3, env.config)
    for _ in range(30):
        mpc(obs)
        obs = env.step(oracle(obs))[0]
    oracle(obs), mpc(obs)  # each takes the last applied step into its state
    fitness = env.state.drive.fitness
    assert float((oracle._drive.fitness - fitness).abs().max()) < 1e-6
    assert 1e-4 < float((mpc._drive.fitness - fitness).abs().max()) < 0.1
    assert float(fitness.min()) < 0.99  # it has fatigued


def test_rate_activation_map_is_monotone_from_rest_to_tetanus():
    rates, activation = baselines.rate_activation_map(1.0, rates=np.linspace(0, 1, 6), seconds=1.0)
    assert activation[0] < 0.05 and activation[-1] > 0.9
    assert (np.diff(activation) >= 0).all() and activation[2] > 0.5  # 20 Hz is most of the way: fusion


@pytest.mark.parametrize(
    "config,steps,low,h,smallest",
    [
        # The excitations move the force.
        (aflc_gym.envs.TaskConfig, 4, 0.1, 1e-6, (1e-2,)),
        # The stimulation drive: pulses (their timing moves with the rate), calcium and fatigue;
        # the rate moves the force less than the recruitment.
        (aflc_gym.envs.StimulationConfig, 3, 0.3, 1e-7, (1e-3, 1e-2)),
    ],
)
def test_the_mpcs_gradient_through_the_task_physics_matches_finite_differences(config, steps, low, h, smallest):
    """d loss / d plan through task.predict, float64, against central differences
    of the same loss: the gradient the MPC steps along."""
    cfg = config(displacement_mm=8.0)
    s = aflc_gym.envs.task.reset(cfg, torch.Generator().manual_seed(3), 3, "cpu", torch.float64)
    lengths = s.mt_length[:, : steps + 1].T
    targets = s.target[:, 1 : steps + 1].T
    size = len(cfg.drive.action_names)
    plan = torch.rand(steps, 3, size, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    plan = plan * (0.9 - low) + low

    def loss(actions):
        *_, force = aflc_gym.envs.task.predict(cfg, cfg.model, s.muscle, s.drive, actions, lengths, s.plant)
        return (((force - targets) / cfg.params.max_isometric_force) ** 2).sum()

    x = plan.clone().requires_grad_()
    (grad,) = torch.autograd.grad(loss(x), x)
    numeric = torch.zeros_like(plan)
    with torch.no_grad():
        for index in np.ndindex(*plan.shape):
            up, down = plan.clone(), plan.clone()
            up[index] += h
            down[index] -= h
            numeric[index] = (loss(up) - loss(down)) / (2 * h)
    assert (grad.abs().amax((0, 1)) > torch.tensor(smallest, dtype=grad.dtype)).all()
    assert torch.allclose(grad, numeric, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("config", [aflc_gym.envs.TaskConfig, aflc_gym.envs.StimulationConfig])
def test_the_mpcs_per_environment_jacobian_is_the_diagonal_of_the_full_one(config):
    """The rows the Gauss-Newton step uses, one backward pass per planned
    step, against autograd's whole Jacobian of the batch (forces of every
    environment in the plans of every environment), whose blocks between
    different environments are zero."""
    cfg = config(displacement_mm=8.0)
    s = aflc_gym.envs.task.reset(cfg, torch.Generator().manual_seed(3), 3, "cpu", torch.float64)
    steps, size = 2, len(cfg.drive.action_names)
    lengths = s.mt_length[:, : steps + 1].T
    plan = 0.2 + 0.6 * torch.rand(steps, 3, size, generator=torch.Generator().manual_seed(4), dtype=torch.float64)

    def forces(actions):
        return aflc_gym.envs.task.predict(cfg, cfg.model, s.muscle, s.drive, actions, lengths, s.plant)[-1]

    x = plan.clone().requires_grad_()
    rows = baselines.per_env_jacobian(forces(x), x)
    full = torch.autograd.functional.jacobian(forces, plan)  # (steps, N, steps, N, size)
    n = torch.arange(3)
    own = full[:, n, :, n, :].reshape(3, steps, steps * size)
    assert rows.shape == (3, steps, steps * size)
    assert torch.equal(rows, own) and own.abs().amax() > 1.0
    full[:, n, :, n, :] = 0.0
    assert (full == 0).all()  # nothing between environments
    assert (own.reshape(3, steps, steps, size)[:, 0, 1] == 0).all()  # no force before its excitation


def test_the_oracle_mpc_predicts_the_plants_force_and_the_mpc_only_its_model():
    """On a plant other than the task's model, each MPC's state is its model
    under the excitations the env applied: the oracle's (the plant) predicts
    the plant's force, the nominal MPC's (the task's aflc1) does not; its
    disturbance term is what keeps it on target."""
    env = aflc_gym.ForceTrackingVectorEnv(3, plant=evaluate.PLANTS["millard-variant"], displacement_mm=1.0)
    obs, _ = env.reset(seed=5)
    oracle, mpc = baselines.OracleMPC(), baselines.MPC()
    oracle.reset(3, env.config, env.state)
    mpc.reset(3, env.config)
    for _ in range(20):
        mpc(obs)  # its actions are not sent: its model follows the ones the env reports
        obs = env.step(oracle(obs))[0]
    sent = torch.as_tensor(obs[:, env.config.observation_layout["previous_action"]])[None]
    errors = []
    for c in (oracle, mpc):
        with torch.no_grad():
            *_, force = aflc_gym.envs.task.predict(
                env.config,
                c._model,
                c._muscle,
                c._drive,
                sent,
                torch.stack([c._length, env.state.mt_length[:, 20]]),
                c._plant,
            )
        errors.append(float((force[-1] - env.state.force).abs().max()))
    assert errors[0] < 1e-3 < 0.05 < errors[1]  # N, of f_o = 22 N
    assert (oracle._model, mpc._model) == ("millard", "aflc1")


def test_open_loop_baselines():
    obs = np.zeros((3, 10), np.float32)
    assert (baselines.Zero()(obs) == 0).all()
    assert np.allclose(baselines.Constant(0.3)(obs), 0.3)
    assert hold(baselines.Zero()) > 0.2


def test_force_effort_is_the_mean_squared_excitation(tmp_path):
    """A constant excitation u has effort u² (once, not squared again)."""
    rows = evaluate.evaluate(
        [baselines.Constant(0.4)],
        seeds=(7,),
        episodes=1,
        out=tmp_path,
        plants={"default": None},
        displacements=(0.0,),
        targets=("step",),
        backend="eager",
    )
    assert rows[0][-1] == pytest.approx(0.16, rel=1e-6)


def test_a_suite_batch_runs_each_rollouts_episodes():
    """Each (controller, condition, seed) of the batch has the episodes of its
    own rollout: the same targets, and under open-loop actions the same
    forces to float32 round-off (batched kernels round apart)."""
    controllers = [baselines.Constant(0.4), baselines.Constant(0.7)]
    conditions = [{"displacement_mm": d, "targets": (k,)} for d in (0.0, 8.0) for k in ("sine", "step")]
    seeds = (7, 8)
    r = evaluate.suite_batch(controllers, "force", conditions, seeds, 2, tqdm(disable=True), [(1, 1)], backend="eager")
    assert r["force"].shape == (200, 2, 4, 2, 2) and r["trace_1_1"].shape == (2, 199, 3 + 1)
    for i, c in enumerate(controllers):
        for k, condition in enumerate(conditions):
            for j, seed in enumerate(seeds):
                f, t, u = baselines.rollout(c, seed, 2, backend="eager", **condition)
                assert np.array_equal(t, r["target"][:, i, k, j])
                assert np.array_equal(u, r["effort"][:, i, k, j])
                assert np.abs(f - r["force"][:, i, k, j]).max() < 1e-3  # N, of f_o = 22 N
    f, _, _ = baselines.rollout(controllers[1], seeds[1], 2, backend="eager", **conditions[1])
    assert np.abs(r["trace_1_1"][1, :, 2] - f[:-1, 0]).max() < 1e-3  # the traced episode's force


@pytest.mark.slow  # trains or evaluates
def test_evaluate_on_a_tiny_suite(tmp_path):
    rows = evaluate.evaluate(
        [baselines.PID(), baselines.Zero(), baselines.OracleMPC()],
        seeds=(7,),
        episodes=2,
        out=tmp_path,
        plants={"default": None},
        displacements=(0.0, 8.0),
        targets=("sine",),
    )
    assert [(e, c, p, d) for e, c, p, d, *_ in rows] == [
        ("force", "pid", "default", 0.0),
        ("force", "pid", "default", 8.0),
        ("force", "zero", "default", 0.0),
        ("force", "zero", "default", 8.0),
        ("force", "oracle-mpc", "default", 0.0),
        ("force", "oracle-mpc", "default", 8.0),
    ]
    evaluate.write_csv(rows, tmp_path)
    header = (tmp_path / "eval.csv").read_text().splitlines()[0]
    assert header == "env,controller,plant,displacement_mm,period,rmse_percent,effort"
    rmse = {(c, d): r for _, c, _, d, _, r, _ in rows}
    assert rmse[("pid", 0.0)] < 0.5 * rmse[("zero", 0.0)]
    assert rmse[("oracle-mpc", 0.0)] < rmse[("pid", 0.0)]  # it knows the plant and the targets ahead
    assert {r[-1] for r in rows if r[1] == "zero"} == {0.0}
    assert (tmp_path / "episodes_pid.png").exists()
    assert "| pid |" in evaluate.table(rows)


def tiny_stimulation_suite(controllers, out):
    """The stimulation suite's rows on one seed, two episodes of 40 steps, the MT length held still."""
    return evaluate.evaluate_stimulation(
        controllers, seeds=(7,), episodes=2, out=out, displacements=(0.0,), backend="eager", episode_steps=40
    )


@pytest.mark.slow  # trains or evaluates
def test_stimulation_training_and_evaluation_on_a_tiny_suite(tmp_path):
    run = tmp_path / "run"
    train.main(TINY + ["--env", "stimulation", "--total_timesteps", "256", "--out", str(run)])
    learned = evaluate.Learned(run)
    assert learned.env == "stimulation" and learned.name == "stim-ppo"
    rows = tiny_stimulation_suite(
        [learned, baselines.StimPID(), baselines.StimConstant(0.0, 0.0), baselines.StimOracleMPC()], tmp_path
    )
    periods = [(c, period) for _, c, _, _, period, *_ in rows]
    assert periods == [
        (c, p)
        for c in ("stim-ppo", "stim-pid", "stim-constant", "stim-oracle-mpc")
        for p in ("episode", "first half", "second half")
    ]
    rmse = {(c, p): r for _, c, _, _, p, r, _ in rows}
    assert rmse[("stim-pid", "second half")] < 0.5 * rmse[("stim-constant", "second half")]
    assert rmse[("stim-oracle-mpc", "episode")] < rmse[("stim-pid", "episode")]  # it knows the plant and what is ahead
    charge = {(c, p): e for _, c, _, _, p, _, e in rows}
    assert charge[("stim-constant", "episode")] == 0.0 and charge[("stim-pid", "episode")] > 0
    assert (tmp_path / "episodes_stim-pid.png").exists() and (tmp_path / "episodes_learned_vs_best.png").exists()
    assert "| stim-pid |" in evaluate.stimulation_table(rows)


def test_a_frame_stacked_policy_is_evaluated_on_the_frames_sb3_trained_it_on(tmp_path):
    run = tmp_path / "run"
    train.main(TINY + ["--env", "stimulation", "--frame_stack", "3", "--total_timesteps", "256", "--out", str(run)])
    learned = evaluate.Learned(run)
    assert learned.name == "stim-ppo-stack3"
    # SB3's own stacker on a vector env, and the evaluator fed its newest frames.
    args = train.parse(TINY + ["--env", "stimulation", "--frame_stack", "3", "--out", str(tmp_path / "other")])
    stacker = train.make_env(args, training=False).venv
    size = aflc_gym.envs.StimulationConfig().observation_size
    stacked = stacker.reset()
    assert stacked.shape == (2, 3 * size)
    learned.reset(2, aflc_gym.envs.StimulationConfig())
    for step in range(5):
        ours = learned(stacked[:, -size:])
        np.testing.assert_array_equal(learned.frames, stacked)
        theirs = learned.model.predict(learned.norm.normalize_obs(stacked), deterministic=True)[0]
        np.testing.assert_array_equal(ours, theirs)
        stacked = stacker.step(np.full((2, 2), 0.3 + 0.1 * step, np.float32))[0]


def test_a_residual_policy_sees_its_baseline_and_correcting_nothing_is_that_baseline(tmp_path, monkeypatch):
    """--residual: the policy observes the baseline's action after the task's
    observation; a correction of zero sends that action, through episode ends
    (where the baseline starts again), in training and in evaluation."""
    cfg = aflc_gym.envs.StimulationConfig(episode_steps=4, backend="eager")
    size = cfg.observation_size
    venv = train.Residual(
        aflc_gym.make_sb3_vec_env(2, task="stimulation", episode_steps=4, backend="eager"),
        baselines.StimRecruitmentPID(),
        (0.0, 0.25),
        cfg,
    )
    pid = baselines.StimRecruitmentPID()
    pid.reset(2, cfg)
    seen = venv.reset()
    assert seen.shape == (2, size + 2) and venv.action_space.low.tolist() == [-1.0, -1.0]
    for step in range(6):  # across an episode's end
        np.testing.assert_array_equal(seen[:, size:], pid(seen[:, :size]))
        sent = train.corrected(seen[:, size:], np.ones((2, 2), np.float32), (0.0, 0.25))
        assert np.array_equal(sent[:, 0], seen[:, size]) and np.all(sent[:, 1] >= seen[:, size + 1])  # rate as is
        seen, _, done, infos = venv.step(np.zeros((2, 2), np.float32))
        if done.any():
            assert done.all() and step == 3
            last = np.stack([info["terminal_observation"] for info in infos])
            np.testing.assert_array_equal(last[:, size:], pid(last[:, :size]))
            pid.reset(2, cfg)  # the next episode's baseline starts afresh

    run = tmp_path / "run"
    train.main(
        TINY
        + ["--env", "stimulation", "--residual", "stim-recruitment-pid", "--total_timesteps", "256", "--out", str(run)]
    )
    learned = evaluate.Learned(run)
    assert learned.name == "stim-residual-ppo"
    monkeypatch.setattr(
        learned.model, "predict", lambda obs, state=None, **kw: (np.zeros((len(obs), 2), np.float32), state)
    )
    rows = tiny_stimulation_suite([learned, baselines.StimRecruitmentPID()], tmp_path)
    rmse = {(c, p): r for _, c, _, _, p, r, _ in rows}
    for period in ("episode", "first half", "second half"):
        assert abs(rmse[("stim-residual-ppo", period)] - rmse[("stim-recruitment-pid", period)]) < 1e-3


@pytest.mark.slow  # trains
def test_a_recurrent_policy_trains_resumes_and_is_evaluated_with_its_memory(tmp_path):
    run = tmp_path / "run"
    flags = TINY + ["--env", "stimulation", "--algo", "recurrent-ppo", "--lstm_hidden_size", "8", "--out", str(run)]
    train.main(flags + ["--total_timesteps", "256"])
    train.main(["--out", str(run), "--resume", "--total_timesteps", "512"])
    learned = evaluate.Learned(run)
    assert learned.name == "stim-recurrent-ppo" and learned.model.num_timesteps == 512
    cfg = aflc_gym.envs.StimulationConfig()
    obs = np.random.default_rng(0).uniform(0, 1, (6, 2, cfg.observation_size)).astype(np.float32)
    learned.reset(2, cfg)
    ours = [learned(o) for o in obs]
    # SB3's own recurrent predict, its state carried by hand from an episode start.
    state, start = None, np.ones(2, bool)
    for o, a in zip(obs, ours):
        theirs, state = learned.model.predict(
            learned.norm.normalize_obs(o), state=state, episode_start=start, deterministic=True
        )
        start = np.zeros(2, bool)
        np.testing.assert_array_equal(a, theirs)
    alone = learned.model.predict(
        learned.norm.normalize_obs(obs[-1]), episode_start=np.ones(2, bool), deterministic=True
    )
    assert not np.array_equal(ours[-1], alone[0])  # the memory changed the action
    learned.reset(2, cfg)
    np.testing.assert_array_equal(learned(obs[0]), ours[0])  # a reset starts from zeros again


@pytest.mark.slow  # trains or evaluates
def test_resume_continues_with_the_same_optimiser_and_normaliser(tmp_path):
    flags = [
        "--num_envs",
        "8",
        "--n_steps",
        "16",
        "--batch_size",
        "64",
        "--n_epochs",
        "1",
        "--checkpoint_every",
        "128",
        "--physics_backend",
        "eager",
        "--net_arch",
        "16",
        "16",
        "--out",
        str(tmp_path),
    ]
    args = train.parse(flags + ["--total_timesteps", "128"])
    env = train.make_env(args)
    model = train.new_model(args, env)
    model.learn(128)
    train.save_checkpoint(model, env, tmp_path)
    (tmp_path / "args.json").write_text(json.dumps(dataclasses.asdict(args)))
    # "Interrupt" here: a new process would start from the files alone.
    resumed, renv = train.load_checkpoint(args, tmp_path)
    assert resumed.num_timesteps == 128
    saved, loaded = model.policy.optimizer.state_dict(), resumed.policy.optimizer.state_dict()
    for key, state in saved["state"].items():
        for name, value in state.items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(loaded["state"][key][name])), name
    np.testing.assert_array_equal(renv.obs_rms.mean, env.obs_rms.mean)
    assert renv.obs_rms.count == env.obs_rms.count
    # The command line continues the same run to the new total.
    train.main(flags + ["--total_timesteps", "256", "--resume"])
    info = json.loads((tmp_path / "train_time.json").read_text())
    assert info["resumed_from"] == 128 and info["timesteps"] == 256
    after = pickle.loads((tmp_path / "vecnormalize.pkl").read_bytes())
    assert after.obs_rms.count > env.obs_rms.count


TINY = [
    "--num_envs",
    "2",
    "--n_steps",
    "128",
    "--batch_size",
    "64",
    "--n_epochs",
    "1",
    "--physics_backend",
    "eager",
    "--net_arch",
    "8",
    "--displacements_mm",
    "0",
]


def _progress(out):
    with open(out / "logs" / "progress.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow  # trains or evaluates
def test_resume_appends_logs_and_records_episodes(tmp_path):
    out = ["--out", str(tmp_path)]
    train.main(TINY + out + ["--total_timesteps", "512"])
    first = _progress(tmp_path)
    train.main(out + ["--total_timesteps", "1024", "--resume"])
    rows = _progress(tmp_path)
    assert rows[: len(first)] == first and len(rows) == 2 * len(first)
    iterations = [int(r["time/iterations"]) for r in rows]
    assert iterations == list(range(1, len(rows) + 1))
    # Episodes are 200 steps: with 2 envs, 512 steps end two of them.
    assert any(r.get("rollout/ep_rew_mean") for r in rows)
    assert (tmp_path / "previous" / "model.zip").exists()


def test_resume_refuses_conflicting_flags_and_new_runs_refuse_an_old_folder(tmp_path):
    out = ["--out", str(tmp_path)]
    train.main(TINY + out + ["--total_timesteps", "256"])
    with pytest.raises(SystemExit):
        train.parse(out + ["--resume", "--num_envs", "4"])
    args = train.parse(out + ["--resume", "--num_envs", "2", "--total_timesteps", "512"])
    assert args.num_envs == 2 and args.n_steps == 128 and args.total_timesteps == 512 and args.net_arch == (8,)
    with pytest.raises(SystemExit, match="already holds a run"):
        train.main(TINY + out + ["--total_timesteps", "256"])


@pytest.mark.parametrize(
    "flag,value",
    [
        ("--env_device", "banana"),
        ("--device", "cuda:7"),
        ("--model", "hill"),
        ("--physics_backend", "jax"),
        ("--algo", "dqn"),
        ("--residual", "stim-mpc"),
        ("--residual", "stim-pid"),  # a stimulation baseline, on the force task
        ("--residual_scale", "0"),
        ("--residual_scale", "0.1 0.2"),  # the force task has one action
    ],
)
def test_bad_arguments_are_refused_before_anything_is_written(tmp_path, flag, value, capsys):
    out = tmp_path / "run"
    with pytest.raises(SystemExit):
        train.main(["--out", str(out), flag, *value.split()])
    assert flag in capsys.readouterr().err
    assert not out.exists()


def test_env_device_reaches_the_env():
    args = train.parse(TINY + ["--env_device", "cpu"])
    env = train.make_env(args)
    assert env.venv.venv.env.device == torch.device("cpu")


@pytest.mark.slow  # trains or evaluates
def test_ctrl_c_saves_a_checkpoint_that_resumes(tmp_path, monkeypatch):
    real = train.Training._on_step

    def interrupted(self):
        if self.model.num_timesteps == 64:
            signal.raise_signal(signal.SIGINT)
        return real(self)

    monkeypatch.setattr(train.Training, "_on_step", interrupted)
    with pytest.raises(SystemExit) as info:
        train.main(TINY + ["--out", str(tmp_path), "--total_timesteps", "100000"])
    assert info.value.code == 130
    stopped = json.loads((tmp_path / "train_time.json").read_text())["timesteps"]
    assert 64 <= stopped < 1000
    monkeypatch.setattr(train.Training, "_on_step", real)
    model, _ = train.load_checkpoint(train.parse(["--out", str(tmp_path), "--resume"]), tmp_path)
    assert model.num_timesteps == stopped


@pytest.mark.parametrize("name", ["vecnormalize.pkl", "model.zip"])
def test_broken_checkpoint_files_are_named(tmp_path, name):
    out = ["--out", str(tmp_path)]
    train.main(TINY + out + ["--total_timesteps", "256", "--checkpoint_every", "128"])
    path = tmp_path / name
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(SystemExit, match=rf"cannot resume from .*{name}.*previous: copy its files"):
        train.load_checkpoint(train.parse(out + ["--resume"]), tmp_path)
    path.unlink()
    (tmp_path / "previous" / name).unlink()
    with pytest.raises(SystemExit, match=rf"cannot resume from .*{name}"):
        train.load_checkpoint(train.parse(out + ["--resume"]), tmp_path)


def test_every_training_flag_has_help_with_its_default(capsys):
    with pytest.raises(SystemExit):
        train.parse(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for f in dataclasses.fields(train.Args):
        assert f"--{f.name}" in text
    assert text.count("(default:") == len(dataclasses.fields(train.Args))


def test_baselines_help_does_not_start_the_grid_search(capsys):
    with pytest.raises(SystemExit) as info:
        baselines.main(["--help"])
    assert info.value.code == 0 and "--episodes" in capsys.readouterr().out


def test_the_stimulation_mpcs_run_only_when_named(tmp_path, monkeypatch):
    class Chosen(Exception):
        pass

    def capture(controllers, *a, **k):
        raise Chosen([c.name for c in controllers])

    monkeypatch.setattr(evaluate, "evaluate_stimulation", capture)
    suites = {}
    for given in ([], ["--baselines", "stim-pid", "stim-oracle-mpc"]):
        with pytest.raises(Chosen) as info:
            evaluate.main(["--checkpoint", "--env", "stimulation", "--out", str(tmp_path)] + given)
        suites[len(given)] = info.value.args[0]
    assert suites[0] == [name for name in evaluate.BASELINES["stimulation"] if name not in evaluate.OPT_IN]
    assert "stim-recruitment-pid" in suites[0] and not set(evaluate.OPT_IN) & set(suites[0])
    assert suites[3] == ["stim-pid", "stim-oracle-mpc"]


@pytest.mark.slow  # trains or evaluates
def test_evaluate_command_line_chooses_the_suite_and_shows_progress(tmp_path, capsys, monkeypatch):
    import matplotlib.figure

    titles = []
    real = matplotlib.figure.Figure.savefig
    monkeypatch.setattr(
        matplotlib.figure.Figure,
        "savefig",
        lambda self, *a, **k: (titles.append(self._suptitle.get_text()), real(self, *a, **k))[1],
    )
    episodes, calls = baselines.episodes, []
    monkeypatch.setattr(baselines, "episodes", lambda *a, **k: (calls.append(k), episodes(*a, **k))[1])
    rows = evaluate.main(
        [
            "--checkpoint",
            "--env",
            "force",
            "--seeds",
            "5",
            "--episodes",
            "1",
            "--plants",
            "millard-variant",
            "--displacements",
            "1",
            "--targets",
            "sine",
            "--backend",
            "eager",
            "--out",
            str(tmp_path),
            "--env-kwargs",
            '{"episode_steps": 60, "effort_weight": 0.02}',
        ]
    )
    assert {(e, p, d) for e, _, p, d, *_ in rows} == {("force", "millard-variant", 1.0)}
    assert calls and all(
        k["episode_steps"] == 60 and k["effort_weight"] == 0.02 for k in calls
    )  # --env-kwargs reach the env
    assert len(rows) == 6  # the six baselines
    err = capsys.readouterr().err
    assert "evaluate" in err and "60/60" in err  # the progress bar, in control steps
    assert titles and all("seed 5" in t and "millard-variant plant" in t for t in titles)


def test_evaluate_runs_the_baselines_it_is_given(tmp_path, capsys):
    flags = ["--checkpoint", "--env", "force", "--seeds", "5", "--episodes", "1", "--plants", "default"]
    flags += ["--displacements", "0", "--targets", "step", "--out", str(tmp_path)]
    rows = evaluate.main(flags + ["--baselines", "zero", "pid", "--env-kwargs", '{"episode_steps": 10}'])
    assert [r[1] for r in rows] == ["pid", "zero"]  # in the tables' order
    for extra, message in (
        (["--baselines", "stim-pid"], "not a baseline of --env force"),
        (["--baselines", "pid", "--no-baselines"], "give one"),
        (["--env", "force", "stimulation", "--baselines", "pid"], "nothing to evaluate on --env stimulation"),
    ):
        with pytest.raises(SystemExit):
            evaluate.main(flags + extra)
        assert message in capsys.readouterr().err


def test_every_shipped_checkpoint_loads_and_acts_on_its_task():
    for path in evaluate.CHECKPOINTS:
        policy = evaluate.Learned(path)
        config = (aflc_gym.envs.TaskConfig if policy.env == "force" else aflc_gym.envs.StimulationConfig)()
        policy.reset(3, config)
        action = policy(np.zeros((3, config.observation_size), np.float32))
        assert action.shape == (3, len(config.drive.action_names)) and np.isfinite(action).all()
    assert sorted(evaluate.Learned(p).name for p in evaluate.CHECKPOINTS) == [
        "ppo",
        "sac",
        "stim-ppo",
        "stim-ppo-stack4",
        "stim-recurrent-ppo",
        "stim-residual-ppo",
    ]


def test_two_runs_of_one_algorithm_are_told_apart_by_their_folders(tmp_path):
    for name in ("a", "b"):
        train.main(TINY + ["--total_timesteps", "128", "--out", str(tmp_path / name)])
    flags = ["--env", "force", "--seeds", "5", "--episodes", "1", "--plants", "default", "--displacements", "0"]
    rows = evaluate.main(
        ["--checkpoint", str(tmp_path / "a"), str(tmp_path / "b"), "--no-baselines", *flags]
        + ["--out", str(tmp_path / "eval"), "--env-kwargs", '{"episode_steps": 20}']
    )
    assert sorted({r[1] for r in rows}) == ["ppo (a)", "ppo (b)"]


def test_an_interrupted_evaluation_keeps_its_batches_and_resumes(tmp_path, monkeypatch, capsys):
    """Stopped in the second plant's batch: eval.csv of an earlier run is left
    as it was, and --resume runs only that batch, to the same rows as one
    uninterrupted run."""
    flags = [
        "--checkpoint",
        "--env",
        "force",
        "--seeds",
        "5",
        "--episodes",
        "1",
        "--displacements",
        "0",
        "--targets",
        "sine",
        "--backend",
        "eager",
        "--env-kwargs",
        '{"episode_steps": 20}',
    ]
    whole = evaluate.main(flags + ["--out", str(tmp_path / "whole")])
    out = tmp_path / "out"
    out.mkdir()
    (out / "eval.csv").write_text("an earlier result\n")
    batch, calls = evaluate.suite_batch, []

    def stopped_in_the_second(*a, **k):
        calls.append(repr(k["plant"]))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return batch(*a, **k)

    monkeypatch.setattr(evaluate, "suite_batch", stopped_in_the_second)
    with pytest.raises(SystemExit, match="interrupted: .* --resume"):
        evaluate.main(flags + ["--out", str(out)])
    assert (out / "eval.csv").read_text() == "an earlier result\n"
    assert len(list((out / "rollouts").glob("*.npz"))) == 1
    monkeypatch.setattr(evaluate, "suite_batch", lambda *a, **k: (calls.append(repr(k["plant"])), batch(*a, **k))[1])
    resumed = evaluate.main(flags + ["--out", str(out), "--resume"])
    plants = [repr(p) for p in evaluate.PLANTS.values()]
    assert calls == [plants[0], plants[1], plants[1]]  # the first plant's batch was not run again
    assert resumed == whole
    assert (out / "eval.csv").read_text() == (tmp_path / "whole" / "eval.csv").read_text()
    capsys.readouterr()
    changed = evaluate.main(flags[:-1] + ['{"episode_steps": 21}', "--out", str(out), "--resume"])
    assert len(calls) == 5 and changed != whole  # other settings: nothing is taken from the earlier batches
