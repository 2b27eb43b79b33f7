"""The stimulation-tracking task: checkers, determinism, bad actions, and the plant's physiology
(pulse timing, twitch fusion, the force-length shift at low rates, fatigue and recovery)."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

import aflc_gym
from aflc_gym import drives, models
from aflc_gym.envs import StimulationConfig, task

ID = "aflc_gym/StimulationTracking-v0"
# Force sampled at every physics step: control step = physics step.
FINE = dict(control_dt=0.0025, physics_dt=0.0025)


def drive(env, action, steps):
    """(steps, N) tendon force, N, under a constant (N, 2) action."""
    out = []
    for _ in range(steps):
        env.step(action)
        out.append(env.state.force.clone())
    return torch.stack(out)


def test_checkers_pass():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded Box and [0, 1] actions are warned about, by design
        env = gym.make(ID, render_mode="rgb_array", episode_steps=20)
        check_env(env.unwrapped)
        sb3_check_env(aflc_gym.StimulationTrackingEnv(episode_steps=20))
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([0.5, 0.7], np.float32))
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3


def test_spaces_vector_env_and_sb3_adapter():
    env = gym.make_vec(ID, num_envs=4, vectorization_mode="vector_entry_point", episode_steps=3)
    assert env.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, _ = env.reset(seed=1)
    cfg = env.unwrapped.config
    assert obs.shape == (4, cfg.observation_size) == (4, 4 + cfg.preview_steps + 2)
    assert env.action_space.shape == (4, 2)
    for _ in range(3):
        obs, reward, term, trunc, info = env.step(np.full((4, 2), 0.5, np.float32))
    assert trunc.all() and "final_obs" in info
    # The last action is observed; fatigue is not.
    np.testing.assert_array_equal(info["final_obs"][:, -2:], 0.5)
    sb3 = aflc_gym.make_sb3_vec_env(3, task="stimulation", episode_steps=4)
    assert sb3.reset().shape == (3, cfg.observation_size) and sb3.action_space.shape == (2,)
    with pytest.raises(ValueError, match="task must be one of force, stimulation"):
        aflc_gym.make_sb3_vec_env(1, task="fes")


def test_determinism_and_single_env_equals_vector_env_of_one():
    def run(env, seed):
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for k in range(25):
            out.append(env.step(np.array([0.3 + 0.02 * k, 0.6], np.float32).reshape(env.action_space.shape))[0])
        return np.array(out)

    kw = dict(displacement_mm=1.0, randomize=0.2)
    single = gym.make(ID, **kw)
    vec = gym.make_vec(ID, num_envs=1, vectorization_mode="vector_entry_point", **kw)
    a, b, c = run(single, 4), run(single, 4), run(single, 5)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[:, 1], c[:, 1])
    np.testing.assert_array_equal(a, run(vec, 4)[:, 0])


def test_bad_actions_raise_and_leave_the_state_alone():
    env = aflc_gym.StimulationTrackingVectorEnv(2)
    env.reset(seed=0)
    before = env.state
    for bad, match in [
        (np.full((2, 1), 0.5), r"shape \(2, 2\)"),
        (np.full((2,), 0.5), r"shape \(2, 2\)"),
        (np.array([[0.5, np.nan], [0.5, 0.5]]), "NaN or inf"),
    ]:
        with pytest.raises(ValueError, match=match):
            env.step(bad)
        assert env.state is before
    single = aflc_gym.StimulationTrackingEnv()
    single.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        single.step(np.array([0.5], np.float32))
    # Out of range is clipped: 2 is the maximum rate, -1 no recruitment.
    a, b = aflc_gym.StimulationTrackingVectorEnv(1), aflc_gym.StimulationTrackingVectorEnv(1)
    a.reset(seed=3), b.reset(seed=3)
    np.testing.assert_array_equal(a.step(np.array([[2.0, -1.0]]))[0], b.step(np.array([[1.0, 0.0]]))[0])


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(model="aflc1"), "model must be one of hatze"),
        (dict(max_rate_hz=150.0, physics_dt=0.01), "more than one pulse per physics step"),
        (dict(release_s=0.001), "at least one physics step"),
        (dict(fatigue_rate=-0.1), "fatigue_rate must be a finite number"),
        (dict(coefficients={"recruitment": 0.5}), "set by the task's drive"),
        (dict(plant=aflc_gym.Plant("millard", aflc_gym.MuscleParams.cat_soleus())), "plant model must be one of hatze"),
    ],
)
def test_invalid_configuration_names_the_problem(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StimulationConfig(**kwargs)


@pytest.mark.parametrize("rate_hz", [7.3, 10.0, 23.7, 50.0])
def test_pulses_honour_any_rate_within_one_pulse(rate_hz):
    # The pulse train alone: phase accumulator and calcium, no muscle.
    cfg = StimulationConfig()
    dt, seconds = cfg.physics_dt, 3.0
    p = drives.PulseParams(cfg.max_rate_hz, cfg.release_s, cfg.calcium_rate, torch.zeros(1, 1), torch.zeros(1, 1))
    state = drives._stimulation_initial(None, 1, "cpu", torch.float64)
    action = torch.tensor([[rate_hz / cfg.max_rate_hz, 1.0]], dtype=torch.float64)
    state, _ = drives._stimulation_control(state, action, {}, p, cfg.control_dt)
    pulses, calcium = 0, []
    for _ in range(round(seconds / dt)):
        new = drives._stimulation_substep(state, action, dt, p)
        pulses += int(new.phase[0] < state.phase[0])
        state = new
        calcium.append(float(new.calcium[0, 0]))
    assert abs(pulses - rate_hz * seconds) <= 1
    # Calcium stays in [0, 1] and rises with every pulse.
    assert 0 < min(calcium[len(calcium) // 2 :]) and max(calcium) < 1


def test_force_fuses_between_10_and_30_hz():
    rates = torch.tensor([5.0, 10.0, 20.0, 30.0, 50.0])
    env = aflc_gym.StimulationTrackingVectorEnv(len(rates), episode_steps=700, **FINE)
    env.reset(seed=0)
    force = drive(env, torch.stack([rates / 50.0, torch.ones_like(rates)], 1), 600)[-200:]  # the last 0.5 s
    mean = force.mean(0)
    ripple = (force.max(0).values - force.min(0).values) / mean
    relative = mean / mean[-1]
    assert ripple[1] > 0.5 and ripple[3] < 0.05  # unfused at 10 Hz, fused at 30 Hz
    assert (relative.diff() > 0).all()  # force rises with rate...
    assert relative[1] < 0.5 and relative[3] > 0.85  # ...mostly between 10 and 30 Hz


def test_force_length_optimum_moves_to_longer_lengths_at_low_rate():
    env = aflc_gym.StimulationTrackingVectorEnv(2, episode_steps=10, **FINE)
    ref = env.config.reference_length
    lengths = ref + torch.arange(-12.0, 16.5, 1.5) * 1e-3
    n = len(lengths)
    env = aflc_gym.StimulationTrackingVectorEnv(2 * n, episode_steps=700, **FINE)
    env.reset(seed=0)
    held = torch.cat([lengths, lengths])
    env.state = env.state._replace(mt_length=held[:, None].expand(-1, 701).contiguous())
    passive = drive(env, torch.zeros(2 * n, 2), 200)[-1]
    rates = torch.cat([torch.full((n,), 10.0), torch.full((n,), 50.0)])
    active = drive(env, torch.stack([rates / 50.0, torch.ones(2 * n)], 1), 400)[-200:].mean(0) - passive
    low, high = int(active[:n].argmax()), int(active[n:].argmax())
    assert 0 < low < n - 1 and 0 < high < n - 1  # both optima inside the sweep
    assert lengths[low] - lengths[high] >= 4e-3  # 10 Hz peaks at least 4 mm longer


def test_fatigue_builds_with_pulses_and_recovers_at_rest():
    # Fast fatigue so that the test takes seconds: F = 0.1/s, R = 0.02/s.
    env = aflc_gym.StimulationTrackingVectorEnv(
        2, control_dt=0.1, physics_dt=0.01, episode_steps=400, fatigue_rate=0.1, recovery_rate=0.02
    )
    env.reset(seed=0)
    full = torch.ones(2, 2)
    force = drive(env, full, 100)  # 10 s at 50 Hz, all units
    assert float(force[-1, 0]) < 0.6 * float(force[5, 0])  # falls over the train
    np.testing.assert_allclose(
        env.state.drive.fitness, 0.02 / 0.12 + (1 - 0.02 / 0.12) * math.exp(-0.12 * 10), rtol=1e-4
    )
    tired = float(force[-1, 1])
    rest = torch.tensor([[1.0, 1.0], [0.0, 0.0]])
    drive(env, rest, 150)  # env 1 rests 15 s; env 0 goes on
    again = drive(env, full, 10)[-1]
    assert float(again[1]) > 1.25 * tired  # rested muscle recovered part of its force
    assert float(again[1]) > 1.5 * float(again[0])  # and beats the one that kept going
    # Only stimulated fibers fatigue: at half recruitment, the other half stays fresh.
    env.reset(seed=0)
    drive(env, torch.tensor([[1.0, 0.5], [1.0, 0.5]]), 50)
    fitness = env.state.drive.fitness[0]
    assert (fitness[:5] < 0.8).all() and (fitness[5:] == 1).all()


def test_reward_charges_delivered_charge():
    a, b = (
        aflc_gym.StimulationTrackingVectorEnv(1, effort_weight=0.0),
        aflc_gym.StimulationTrackingVectorEnv(1, effort_weight=1.0),
    )
    a.reset(seed=2), b.reset(seed=2)
    action = np.array([[0.5, 0.4]], np.float32)
    ra, rb = a.step(action)[1], b.step(action)[1]
    np.testing.assert_allclose(ra - rb, 0.5 * 0.4, rtol=1e-6)


def test_default_physics_step_is_close_to_a_fine_one():
    def forces(physics_dt):
        env = aflc_gym.StimulationTrackingVectorEnv(16, physics_dt=physics_dt, episode_steps=100, output="torch")
        env.reset(seed=3)
        gen = torch.Generator().manual_seed(0)  # the same random actions at both steps
        out = []
        for _ in range(100):
            env.step(torch.rand(16, 2, generator=gen))
            out.append(env.state.force.clone())
        return torch.stack(out)

    fo = StimulationConfig().params.max_isometric_force
    rms = float(((forces(StimulationConfig().physics_dt) - forces(0.0005)) / fo).pow(2).mean().sqrt())
    assert rms < 3e-3


def test_the_compiled_steps_newton_iterations_converge_under_pulses_and_length_changes(monkeypatch):
    """The compiled step's fixed iterations (task._stepped_muscle, here looped
    eagerly: the same arithmetic) leave environments to take again eagerly.
    With the excitation drive's 4 the stimulation plant moved by 8 mm leaves
    many; with the stimulation drive's own, few."""
    import dataclasses

    import baselines

    n = 32
    env = aflc_gym.StimulationTrackingVectorEnv(n, displacement_mm=8.0, output="torch")
    obs, _ = env.reset(seed=101)
    # The gains this was measured with (the rate PID's before its re-tuning under evoked fatigue):
    # with its re-tuned gains (full recruitment) the counts are 40 against 127 of 1920 env-steps.
    controller = baselines.StimPID(kp=4.0, ki=0.5, kd=0.02, recruitment=0.6)
    controller.reset(n, env.config)
    stepped = task._stepped_muscle(task._loop)
    model = models.get_model(env.config.plant_spec.model)
    own = drives.DRIVES["stimulation"]
    fewer = dataclasses.replace(own, newton_iterations=models.COMPILED_NEWTON_ITERATIONS)
    unconverged = {own.newton_iterations: 0, fewer.newton_iterations: 0}
    for _ in range(60):
        action = torch.from_numpy(controller(obs.numpy()))
        for drive in (own, fewer):
            monkeypatch.setitem(drives.DRIVES, "stimulation", drive)
            unconverged[drive.newton_iterations] += int(
                task._step(env.config, model, env.state, action, stepped)[-1].sum()
            )
        monkeypatch.setitem(drives.DRIVES, "stimulation", own)
        obs, *_ = env.step(action)
    assert own.newton_iterations > models.COMPILED_NEWTON_ITERATIONS
    assert unconverged[models.COMPILED_NEWTON_ITERATIONS] > 5 * max(1, unconverged[own.newton_iterations])


def _env_trial(cfg, n, steps, seed=0):
    """The env's actions, each held over its physics steps (steps * substeps
    + 1, N, 2), its measured forces (steps + 1, N) and the MT length (steps *
    substeps + 1, N) its physics steps see."""
    gen = torch.Generator().manual_seed(seed)
    s = task.reset(cfg, gen, n, "cpu")
    # On a grid of 1/1024: the rate in Hz and back to a fraction of the maximum are exact.
    actions = torch.randint(0, 1025, (steps, n, 2), generator=gen).float() / 1024
    forces = [s.force]
    for a in actions:
        s, *_ = task.step(cfg, s, a)
        forces.append(s.force)
    k = cfg.substeps
    fractions = torch.arange(1, k + 1, dtype=torch.float32)[:, None] / k  # as the control step interpolates
    l0, l1 = s.mt_length[:, :steps].T, s.mt_length[:, 1 : steps + 1].T
    inner = (l0[:, None] + (l1 - l0)[:, None] * fractions).reshape(steps * k, n)
    # simulate reads the command at sample t over the step to t + 1: the last sample's is not used.
    commands = torch.cat([actions.repeat_interleave(k, dim=0), actions[-1:]])
    return commands, torch.stack(forces), torch.cat([s.mt_length[:, :1].T, inner])


def test_simulate_runs_the_stimulation_envs_pulse_train():
    # One physics step per control step: the env's control step is then one of simulate's steps.
    # The env solves each as its own window, simulate the trial's steps in windows, each to the
    # solver's tolerance: 1.3e-5 f_o apart (float32), where a recruitment one step off is 0.07 f_o.
    cfg = StimulationConfig(**FINE, episode_steps=400, displacement_mm=4.0, fatigue_rate=0.5)
    actions, forces, lmt = _env_trial(cfg, 3, 400)
    sim = aflc_gym.simulate(
        "hatze",
        lmt,
        stimulation=(actions[..., 0] * cfg.max_rate_hz, actions[..., 1]),
        dt=cfg.physics_dt,
        stimulator=cfg.stimulator(),
    )
    fo = cfg.params.max_isometric_force
    assert float((sim.force - forces).abs().max()) < 5e-5 * fo
    assert float(forces.max()) > 0.3 * fo  # the train made force


@pytest.mark.parametrize(
    "rates, tolerance",
    [(dict(fatigue_rate=0.0), 3e-5), (drives.FATIGUE_PRESETS["voluntary"], 2e-4), ({}, 1e-3)],
    ids=["no fatigue", "voluntary", "evoked (default)"],
)
def test_simulate_holding_the_command_matches_the_default_stimulation_env(rates, tolerance):
    # The env holds a command over 8 physics steps and updates fatigue once per
    # control step; simulate updates it every step, and solves the trial in windows.
    # Without fatigue the two differ by ~1e-5 f_o (float32); with fatigue by
    # the fitness's change within a control step: ~7e-5 f_o (voluntary) and
    # ~5e-4 f_o (evoked, the default: F × 20 ms ≈ 1e-3 of the fibers a step).
    cfg = StimulationConfig(episode_steps=100, displacement_mm=4.0, **rates)
    held, forces, lmt = _env_trial(cfg, 2, 100, seed=1)
    sim = aflc_gym.simulate(
        "hatze",
        lmt,
        stimulation=(held[..., 0] * cfg.max_rate_hz, held[..., 1]),
        dt=cfg.physics_dt,
        stimulator=cfg.stimulator(),
    )
    fo = cfg.params.max_isometric_force
    error = (sim.force[:: cfg.substeps] - forces).abs().max() / fo
    assert error < tolerance, float(error)


def test_simulate_stimulation_gradients_are_the_trials_derivatives():
    # Through the pulse train's per-step recruitment into the windows' implicit-function
    # gradient: d Σ force / d fatigue rate and / d recruitment against central differences.
    t = torch.arange(161, dtype=torch.float64) * 0.0025
    ref = aflc_gym.MuscleParams.cat_soleus().reference_mt_length()
    lmt = torch.stack([ref + 0.003 * torch.sin(6 * t), ref - 0.002 * torch.sin(4 * t)], 1)
    rate = torch.full_like(lmt, 40.0)

    def total(fatigue, recruitment):
        stimulator = aflc_gym.Stimulator(fatigue_rate=fatigue)
        sim = aflc_gym.simulate("hatze", lmt, stimulation=(rate, recruitment), dt=0.0025, stimulator=stimulator)
        return sim.force.sum()

    fatigue = torch.tensor([2.0, 5.0], dtype=torch.float64, requires_grad=True)
    recruitment = torch.full_like(lmt, 0.63).requires_grad_(True)
    total(fatigue, recruitment).backward()
    h = 1e-5
    with torch.no_grad():
        for i in range(2):
            e = torch.zeros(2, dtype=torch.float64)
            e[i] = h
            fd = (total(fatigue + e, recruitment) - total(fatigue - e, recruitment)) / (2 * h)
            assert float(fatigue.grad[i]) == pytest.approx(float(fd), rel=1e-6)
        e = torch.zeros_like(recruitment)
        e[50:, 0] = h  # the first muscle's recruitment from step 50 on
        fd = (total(fatigue, recruitment + e) - total(fatigue, recruitment - e)) / (2 * h)
        assert float(recruitment.grad[50:, 0].sum()) == pytest.approx(float(fd), rel=1e-6)


def test_simulate_stimulation_fatigues_and_batches_heterogeneous_rates():
    t = torch.arange(4001, dtype=torch.float64) * 0.0025  # 10 s of 40 Hz at full recruitment
    lmt = torch.full_like(t, aflc_gym.MuscleParams.cat_soleus().reference_mt_length())
    fatigue = torch.tensor([0.0, 0.2])
    sim = aflc_gym.simulate(
        "hatze",
        lmt,
        stimulation=(torch.full_like(t, 40.0), torch.ones_like(t)),
        dt=0.0025,
        stimulator=aflc_gym.Stimulator(fatigue_rate=fatigue),
    )
    assert sim.force.shape == (4001, 2)
    late = sim.force[-400:].mean(0)
    # μ after 10 s of activity 0.8 at F = 0.2: R/(R+Fx) + Fx/(R+Fx) e^(−(R+Fx) t) ≈ 0.22
    assert 0.15 < float(late[1] / late[0]) < 0.3
    assert 0.0 <= float(sim.activation.min()) and float(sim.activation.max()) <= 1.0


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(model="millard"), ValueError, "stimulation= drives 'hatze'"),
        (dict(recruitment=0.5), ValueError, "recruitment is set by the stimulation"),
        (dict(backend="compile"), ValueError, "eager backend only"),
        (dict(rate=60.0), ValueError, r"rate must be in \[0, 50.0\] Hz"),
        (dict(dt=0.05), ValueError, "more than one pulse per physics step"),
        (dict(activation=np.full(10, 0.5)), ValueError, "exactly one of"),
        (dict(stimulation=np.ones(10)), TypeError, "must be a pair"),
        (dict(stimulator=dict(max_rate_hz=50)), TypeError, "must be an aflc_gym.Stimulator"),
    ],
)
def test_simulate_stimulation_refuses_bad_calls(kwargs, error, match):
    lmt = np.full(10, aflc_gym.MuscleParams.cat_soleus().reference_mt_length())
    call = dict(model="hatze", dt=0.0025, stimulation=(np.full(10, kwargs.pop("rate", 20.0)), np.ones(10)))
    call.update(kwargs)
    with pytest.raises(error, match=match):
        aflc_gym.simulate(call.pop("model"), lmt, **call)


def test_stimulator_without_stimulation_and_bad_constants_are_refused():
    lmt = np.full(10, aflc_gym.MuscleParams.cat_soleus().reference_mt_length())
    with pytest.raises(ValueError, match="with stimulation= only"):
        aflc_gym.simulate("hatze", lmt, np.full(10, 0.5), dt=0.001, stimulator=aflc_gym.Stimulator())
    with pytest.raises(ValueError, match=r"fatigue_rate must be a finite number in \[0.0, 10.0\]"):
        aflc_gym.Stimulator(fatigue_rate=torch.tensor([0.1, float("nan")]))


@pytest.mark.slow  # two 60 s episodes, ~30 s
def test_the_evoked_fatigue_preset_bites_within_an_episode_and_the_voluntary_one_is_kept():
    # Constant 50 Hz at full recruitment for a default 60 s episode, length held still.
    left = {}
    for name in ("evoked", "voluntary"):
        env = aflc_gym.StimulationTrackingVectorEnv(1, displacement_mm=0.0, **drives.FATIGUE_PRESETS[name])
        env.reset(seed=0)
        force = drive(env, torch.ones(1, 2), env.config.episode_steps - 1)[:, 0]  # the last step resets
        left[name] = float(force[-1] / force.max())
    assert StimulationConfig().fatigue_rate == drives.FATIGUE_PRESETS["evoked"]["fatigue_rate"]
    assert left["evoked"] < 0.7  # the bar: at least 30 % lost in one episode
    assert left["voluntary"] > 0.75  # mild, as before
