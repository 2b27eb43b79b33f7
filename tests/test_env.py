"""The force-tracking environments: checkers, spaces, batching, seeding, autoreset, bad input, learning."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

import aflc_gym
from aflc_gym import models
from aflc_gym.envs import Plant, StimulationConfig, TaskConfig, plants, task
from aflc_gym.simulation import _tensors

SHORT = dict(episode_steps=6)


def observations(env, seed, actions):
    """The observations from a reset with ``seed`` and then after each of ``actions``."""
    obs, _ = env.reset(seed=seed)
    return np.array([obs] + [env.step(a)[0] for a in actions])


def rollout(env, seed, steps, action=0.4):
    return observations(env, seed, np.full((steps, *env.action_space.shape), action, np.float32))


def test_checkers_pass():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded Box and [0, 1] actions are warned about, by design
        check_env(gym.make("aflc_gym/ForceTracking-v0", render_mode="rgb_array").unwrapped)
        sb3_check_env(aflc_gym.ForceTrackingEnv())


def test_vector_env_spaces_and_batching():
    env = gym.make_vec("aflc_gym/ForceTracking-v0", num_envs=4, vectorization_mode="vector_entry_point")
    assert env.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, info = env.reset(seed=3)
    assert obs.shape == (4, env.unwrapped.config.observation_size) and obs.dtype == np.float32
    assert obs in env.observation_space and env.action_space.shape == (4, 1)
    obs, reward, term, trunc, _ = env.step(np.full((4, 1), 0.5, np.float32))
    assert obs in env.observation_space
    assert reward.shape == term.shape == trunc.shape == (4,)
    # Environments are independent: changing env 0's action leaves the others alone.
    a = gym.make_vec("aflc_gym/ForceTracking-v0", num_envs=4, vectorization_mode="vector_entry_point")
    b = gym.make_vec("aflc_gym/ForceTracking-v0", num_envs=4, vectorization_mode="vector_entry_point")
    a.reset(seed=9), b.reset(seed=9)
    oa = a.step(np.array([[0.1], [0.5], [0.5], [0.5]], np.float32))[0]
    ob = b.step(np.array([[0.9], [0.5], [0.5], [0.5]], np.float32))[0]
    assert not np.allclose(oa[0], ob[0])
    np.testing.assert_array_equal(oa[1:], ob[1:])


def test_seeding():
    env = aflc_gym.ForceTrackingVectorEnv(8, displacement_mm=8.0)
    r1, r2, r3 = rollout(env, 1, 20), rollout(env, 1, 20), rollout(env, 2, 20)
    np.testing.assert_array_equal(r1, r2)
    assert not np.allclose(r1[:, :, 1], r3[:, :, 1])  # targets differ
    assert not np.allclose(r1[:, :, -3], r3[:, :, -3])  # MT length perturbations differ
    # Within one batch, environments draw different episodes.
    assert len({round(float(x), 6) for x in r1[0, :, 1]}) == 8


def test_single_env_equals_vector_env_of_one():
    single = gym.make("aflc_gym/ForceTracking-v0", displacement_mm=1.0)
    vec = gym.make_vec(
        "aflc_gym/ForceTracking-v0", num_envs=1, vectorization_mode="vector_entry_point", displacement_mm=1.0
    )
    rs = rollout(single, 11, 30)
    rv = rollout(vec, 11, 30)[:, 0]
    np.testing.assert_array_equal(rs, rv)


def test_same_step_autoreset():
    env = aflc_gym.ForceTrackingVectorEnv(3, **SHORT)
    env.reset(seed=5)
    act = np.full((3, 1), 0.3, np.float32)
    for i in range(5):
        obs, _, term, trunc, info = env.step(act)
        assert not trunc.any() and "final_obs" not in info
    last_state = env.state
    obs, _, term, trunc, info = env.step(act)
    assert trunc.all() and not term.any()
    assert info["_final_obs"].all()
    # The final observation belongs to the finished episode, the returned one to the next.
    final_target = last_state.target[:, 6].numpy() / env.config.params.max_isometric_force
    np.testing.assert_allclose(info["final_obs"][:, 1], final_target, rtol=1e-6)
    assert (env.state.step == 0).all()
    assert not np.allclose(obs[:, 1], info["final_obs"][:, 1])
    np.testing.assert_allclose(obs[:, -1], 0.0)  # a new episode starts with no previous action


def test_partial_reset_with_mask():
    env = aflc_gym.ForceTrackingVectorEnv(4)
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.full((4, 1), 0.5, np.float32))
    before = env.state.target.clone()
    env.reset(options={"reset_mask": np.array([True, False, False, True])})
    assert env.state.step.tolist() == [0, 3, 3, 0]
    assert torch.equal(env.state.target[1:3], before[1:3])
    assert not torch.equal(env.state.target[0], before[0])


def test_bad_actions():
    env = aflc_gym.ForceTrackingVectorEnv(2)
    env.reset(seed=0)
    before = env.state
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([[0.5], [np.nan]], np.float32))
    assert env.state is before
    with pytest.raises(ValueError, match=r"shape \(2, 1\)"):
        env.step(np.zeros((3, 1), np.float32))
    single = aflc_gym.ForceTrackingEnv()
    single.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(1,\)"):
        single.step(np.zeros((2,), np.float32))
    with pytest.raises(ValueError, match="NaN or inf"):  # a few values: checked in Python floats
        single.step(np.array([np.inf], np.float32))
    many = aflc_gym.ForceTrackingVectorEnv(32)  # more: checked by numpy
    many.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        many.step(np.where(np.arange(32)[:, None] == 17, np.nan, 0.5).astype(np.float32))
    # Out-of-range actions are clipped to [0, 1].
    a, b = aflc_gym.ForceTrackingVectorEnv(2), aflc_gym.ForceTrackingVectorEnv(2)
    a.reset(seed=1), b.reset(seed=1)
    np.testing.assert_array_equal(
        a.step(np.array([[2.0], [-1.0]], np.float32))[0], b.step(np.array([[1.0], [0.0]], np.float32))[0]
    )


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(model="hill"), "model"),
        (dict(model="millard-rigid"), "model must be one of millard, aflc1, aflc2"),
        (dict(control_dt=0.0105), "control_dt .* whole multiple of physics_dt"),
        (dict(physics_dt=-1.0), "physics_dt"),
        (dict(episode_steps=0), "episode_steps"),
        (dict(preview_steps=-1), "preview_steps"),
        (dict(targets=("square",)), "targets"),
        (dict(displacement_mm=-1.0), "displacement_mm"),
        (dict(randomize=0.9), "randomize"),
        (dict(backend="jax"), "backend"),
        (dict(coefficients={"gamma": 5.0}), "gamma"),
    ],
)
def test_invalid_constructor_arguments_name_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        aflc_gym.ForceTrackingVectorEnv(2, **kwargs)


def test_constructor_type_errors():
    with pytest.raises(ValueError, match="num_envs"):
        aflc_gym.ForceTrackingVectorEnv(0)
    with pytest.raises(ValueError, match="output"):
        aflc_gym.ForceTrackingVectorEnv(2, output="jax")
    with pytest.raises(
        TypeError, match="ForceTrackingVectorEnv: unknown keyword 'gamma'; valid keywords: model, params"
    ):
        aflc_gym.ForceTrackingVectorEnv(2, gamma=0.1)


@pytest.mark.parametrize("vector_env", [aflc_gym.ForceTrackingVectorEnv, aflc_gym.StimulationTrackingVectorEnv])
@pytest.mark.slow  # compiles
def test_compiled_step_matches_eager(vector_env, monkeypatch):
    # Two Newton iterations in the graph, not all of them, leave some
    # environments unconverged under random actions, so the eager rerun of
    # those is tested too.
    monkeypatch.setattr(models, "MAX_NEWTON_ITERATIONS", 2)
    reruns = []
    eager_step = task._eager_step
    monkeypatch.setattr(task, "_eager_step", lambda *args: reruns.append(args[3].shape[0]) or eager_step(*args))
    kw = dict(episode_steps=12, num_envs=16, displacement_mm=8.0)
    eager = vector_env(**kw)
    fused = vector_env(backend="compile", **kw)
    actions = np.random.default_rng(0).uniform(0, 1, (12, 16, eager.single_action_space.shape[0])).astype(np.float32)
    a, b = (observations(env, 3, actions) for env in (eager, fused))
    assert reruns and all(n < 16 for n in reruns)  # only the unconverged environments ran again
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
    # The scan carries the stimulation bins bin-major; the state comes back in
    # the layout it went in, which the next step's compiled graph expects.
    state, *_ = task.step(fused.config, fused.state, torch.as_tensor(actions[0]))
    assert all(t.is_contiguous() for t in _tensors(state))
    assert not np.allclose(a[1], a[3])  # the force moved: the comparison is not of constants


@pytest.mark.parametrize("env_class", [aflc_gym.ForceTrackingEnv, aflc_gym.StimulationTrackingEnv])
@pytest.mark.slow  # compiles
def test_compiled_single_env_matches_eager(env_class):
    """One environment compiles apart from a batch (ahead of time, its
    physics steps unrolled, not a scan), and matches eager within the force
    balance both hold, over a reset's new parameters and later steps. Three
    physics steps per control step, not the default 10 or 8: the unrolled
    graph, and its compile time, grow with them."""
    kw = dict(episode_steps=8, displacement_mm=8.0, control_dt=3 * env_class.vector_class.config_class.physics_dt)
    eager, fused = env_class(**kw), env_class(backend="compile", **kw)
    actions = np.random.default_rng(1).uniform(0, 1, (8, eager.action_space.shape[0])).astype(np.float32)
    a, b = (observations(env, 4, actions) for env in (eager, fused))
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
    assert not np.allclose(a[1], a[4])  # the force moved


def test_a_state_past_its_episode_repeats_its_last_step():
    # The compiled step's gathers are not bounds-checked, so task.step holds
    # the step index inside the episode instead of reading past it.
    cfg = task.TaskConfig(**SHORT)
    s = task.reset(cfg, torch.Generator().manual_seed(0), 2, "cpu")
    action = torch.full((2, 1), 0.4)
    for _ in range(cfg.episode_steps):
        s, *_ = task.step(cfg, s, action)
    last, obs, reward, truncated = task.step(cfg, s, action)
    again, obs2, reward2, truncated2 = task.step(cfg, last, action)
    assert bool(truncated.all()) and bool(truncated2.all())
    assert torch.equal(last.step, s.step) and torch.equal(again.step, s.step)
    assert torch.isfinite(obs).all() and torch.isfinite(reward).all()


def test_torch_output():
    env = gym.make_vec(
        "aflc_gym/ForceTracking-v0", num_envs=3, vectorization_mode="vector_entry_point", output="torch", device="cpu"
    )
    obs, _ = env.reset(seed=0)
    assert isinstance(obs, torch.Tensor) and obs.dtype == torch.float32 and obs.shape == (3, 10)
    obs, reward, _, trunc, _ = env.step(torch.full((3, 1), 0.5))
    assert isinstance(reward, torch.Tensor) and trunc.dtype == torch.bool


def test_render_rgb_array():
    env = aflc_gym.ForceTrackingEnv(render_mode="rgb_array", **SHORT)
    env.reset(seed=0)
    env.step(np.array([0.7], np.float32))
    image = env.render()
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    assert image.std() > 0


def test_plant_and_domain_randomisation():
    nominal = aflc_gym.ForceTrackingVectorEnv(2)
    other = aflc_gym.ForceTrackingVectorEnv(
        2, plant=Plant("millard", aflc_gym.MuscleParams.cat_soleus(max_isometric_force=30.0))
    )
    rn, ro = rollout(nominal, 4, 10), rollout(other, 4, 10)
    np.testing.assert_array_equal(rn[:, :, 1], ro[:, :, 1])  # same targets
    assert not np.allclose(rn[:, :, 0], ro[:, :, 0])  # different force
    rand = aflc_gym.ForceTrackingVectorEnv(64, randomize=0.2, randomize_coefficients=0.5)
    rand.reset(seed=0)
    m, coeffs, _ = rand.state.plant
    assert m.max_isometric_force.shape == (64,) and m.max_isometric_force.std() > 0
    assert coeffs["gamma"].shape == (64,) and coeffs["gamma"].std() > 0


@pytest.mark.parametrize("config", [task.TaskConfig, task.StimulationConfig])
@pytest.mark.parametrize("randomize", [0.0, 0.2])
def test_a_reset_starts_where_a_fresh_solve_does(config, randomize, monkeypatch):
    """Without randomisation every episode starts from the same rest state,
    kept from the config's first reset (a copy each time); with it each
    reset solves its own."""
    import dataclasses

    cfg = config(randomize=randomize, displacement_mm=4.0)
    task.reset(cfg, torch.Generator().manual_seed(0), 4, "cpu")
    solves = []
    monkeypatch.setattr(plants, "at_rest", lambda *a: solves.append(1) or models.at_rest(*a))
    for seed in (1, 2, 3):
        solves.clear()
        kept = task.reset(cfg, torch.Generator().manual_seed(seed), 4, "cpu")
        assert len(solves) == (1 if randomize else 0)
        fresh = task.reset(dataclasses.replace(cfg), torch.Generator().manual_seed(seed), 4, "cpu")
        for a, b in zip((*kept.muscle, kept.force), (*fresh.muscle, fresh.force)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        kept.muscle.fiber_length.add_(1.0)  # in place: the next episode must not see it


def _mean_error(policy, seed=123, n=64):
    env = aflc_gym.ForceTrackingVectorEnv(n)
    obs, _ = env.reset(seed=seed)
    errors = []
    for _ in range(env.config.episode_steps):
        obs, _, _, _, info = env.step(policy(obs))
        last = info.get("final_obs", obs)
        errors.append(np.abs(last[:, 0] - last[:, 1]))
    return float(np.mean(errors))


@pytest.mark.slow  # trains
def test_short_ppo_run_learns():
    from stable_baselines3 import PPO

    torch.manual_seed(0)
    model = PPO(
        "MlpPolicy",
        aflc_gym.make_sb3_vec_env(64),
        n_steps=32,
        batch_size=512,
        n_epochs=5,
        learning_rate=1e-3,
        seed=0,
        device="cpu",
    )
    model.learn(8192)
    zero = _mean_error(lambda o: np.zeros((len(o), 1), np.float32))
    learned = _mean_error(lambda o: model.predict(o, deterministic=True)[0])
    assert learned < 0.7 * zero, f"PPO error {learned:.3f} f_o vs zero stimulation {zero:.3f} f_o"


def test_configs_and_parameters_are_frozen():
    """The compiled single env holds a config's values, so none changes in place."""
    import dataclasses

    coefficients = {"gamma": 0.2}
    cfg = task.TaskConfig(
        coefficients=coefficients, plant=Plant("aflc2", aflc_gym.MuscleParams.cat_soleus(), coefficients)
    )
    coefficients["gamma"] = 0.9  # the caller's dict is not the config's
    assert cfg.coefficients == {"gamma": 0.2} and cfg.plant.coefficients == {"gamma": 0.2}
    for obj, name, value in (
        (cfg, "effort_weight", 1.0),
        (cfg.plant, "model", "millard"),
        (cfg.params, "max_isometric_force", 30.0),
        (cfg.params.tendon_force_length, "curviness", 0.9),
    ):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(obj, name, value)
    assert cfg.params.replace(max_isometric_force=30.0).max_isometric_force == 30.0
    assert dataclasses.replace(cfg, effort_weight=1.0).effort_weight == 1.0


@pytest.mark.parametrize(
    "env_class,config_class",
    [
        (aflc_gym.ForceTrackingEnv, TaskConfig),
        (aflc_gym.ForceTrackingVectorEnv, TaskConfig),
        (aflc_gym.StimulationTrackingEnv, StimulationConfig),
        (aflc_gym.StimulationTrackingVectorEnv, StimulationConfig),
    ],
)
def test_env_signatures_show_the_task_keywords(env_class, config_class):
    """help() and IDEs show every task keyword with its default, not **task_kwargs."""
    import dataclasses
    import inspect

    parameters = inspect.signature(env_class).parameters
    assert "task_kwargs" not in parameters and "render_mode" in parameters
    for f in dataclasses.fields(config_class):
        if f.init:
            assert parameters[f.name].kind is inspect.Parameter.KEYWORD_ONLY
    assert parameters["model"].default == config_class().model


@pytest.mark.parametrize("env", [aflc_gym.ForceTrackingVectorEnv, aflc_gym.StimulationTrackingVectorEnv])
@pytest.mark.parametrize("preview_steps", [0, 3])
def test_observation_layout_names_each_quantity(env, preview_steps):
    env = env(3, preview_steps=preview_steps, displacement_mm=8.0, output="torch")
    env.reset(seed=4)
    cfg, at = env.config, env.config.observation_layout
    obs, *_ = env.step(torch.full((3, len(cfg.drive.action_names)), 0.7))
    s, p = env.state, cfg.params
    fo = p.max_isometric_force
    torch.testing.assert_close(obs[:, at["force"]], (s.force / fo).float())
    torch.testing.assert_close(obs[:, at["target"]], (s.target[:, 1] / fo).float())
    torch.testing.assert_close(obs[:, at["targets"]], (s.target[:, 1 : 2 + preview_steps] / fo).float())
    torch.testing.assert_close(
        obs[:, at["mt_length"]], ((s.mt_length[:, 1] - cfg.reference_length) / task.LENGTH_SCALE).float()
    )
    velocity = (s.mt_length[:, 2] - s.mt_length[:, 1]) / cfg.control_dt
    torch.testing.assert_close(
        obs[:, at["mt_velocity"]], (velocity / (p.max_contraction_velocity * p.optimal_fiber_length)).float()
    )
    torch.testing.assert_close(obs[:, at["previous_action"]], torch.full((3, len(cfg.drive.action_names)), 0.7))
    assert obs.shape[1] == cfg.observation_size == at["previous_action"].stop


def test_concat_and_take_keep_the_batch_curve_tables_whatever_the_batch_size():
    """Batches of 4 envs (as many as a curve bank has curves): concat joins
    the per-env state and keeps the shared tables, and the joined batch
    steps each part's episodes (to float32 round-off: kernels of other
    sizes round apart)."""
    cfg = TaskConfig(displacement_mm=8.0)
    parts = [task.reset(cfg, torch.Generator().manual_seed(seed), 4, "cpu") for seed in (1, 2)]
    joined = task.concat(parts)
    m = joined.plant[0]
    assert m.bank is parts[0].plant[0].bank and m.bank.scale.shape[0] == 4
    assert torch.equal(joined.target, torch.cat([p.target for p in parts]))
    action = torch.full((8, 1), 0.6)
    for _ in range(5):
        joined = task.step(cfg, joined, action)[0]
        parts = [task.step(cfg, p, action[:4])[0] for p in parts]
    assert torch.allclose(joined.force, torch.cat([p.force for p in parts]), atol=1e-4)
    assert torch.equal(task.take(joined, torch.arange(4, 8)).target, parts[1].target)
    with pytest.raises(ValueError, match="one size"):
        task.concat([parts[0], task.take(parts[1], torch.arange(3))])
