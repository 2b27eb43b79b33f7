"""VEXAT as the force-tracking task's plant (``model="vexat"``, ``"vexat-rigid"``)."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from aflc_gym import models, vexat
from aflc_gym.envs import Plant, StimulationConfig, TaskConfig, plants, task
from aflc_gym.params import MuscleParams


@pytest.mark.parametrize("model", ["vexat", "vexat-rigid"])
def test_the_task_steps_a_vexat_plant_as_vexat_simulate_does(model):
    """Random excitations under an 8 mm length change, float64: the task's
    forces at its control instants are vexat.simulate's on the same inputs,
    the activation from the excitation by the activation dynamics of the
    muscle's τ_act and τ_deact, and the path linear between control instants."""
    cfg = TaskConfig(model=model, displacement_mm=8.0, episode_steps=30)
    assert cfg.params == vexat.VexatParams.cat_soleus(vexat.NAMES[model])
    n, dt, sub = 3, cfg.physics_dt, cfg.substeps
    s = task.reset(cfg, torch.Generator().manual_seed(0), n, "cpu", torch.float64)
    m = s.plant[0]
    excitation = torch.rand(cfg.episode_steps, n, 1, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    activation, forces, a = [s.drive[None]], [], s.drive
    for k in range(cfg.episode_steps):
        activation.append(models.activation_steps(a, excitation[k, :, 0], dt, m, sub))
        a = activation[-1][-1]
        s = task.step(cfg, s, excitation[k])[0]
        forces.append(s.force)
    lmt = s.mt_length.T  # (steps + 1, N), at the control instants
    share = torch.arange(1, sub + 1, dtype=torch.float64)[:, None] / sub
    path = torch.cat([lmt[:1], *(lmt[k] + (lmt[k + 1] - lmt[k]) * share for k in range(cfg.episode_steps))])
    trajectory = vexat.simulate(path, torch.cat(activation), dt=dt, params=cfg.params, tendon=vexat.NAMES[model])
    expected = trajectory.force[sub::sub]
    assert float(expected.amax()) > 0.3 * cfg.params.max_isometric_force  # it was driven
    # The task solves a control step's steps as one window, simulate the trial's: each to the stages'
    # tolerance, which leaves them ~1e-8 apart.
    torch.testing.assert_close(torch.stack(forces), expected, rtol=1e-7, atol=1e-7 * cfg.params.max_isometric_force)


def test_a_vexat_plants_one_millisecond_step_is_near_shorter_ones():
    """The default physics step (1 ms) against 0.25 ms in float64, under
    random excitations and an 8 mm length change: float32 at 1 ms stays
    within 1e-4 f_o RMS (measured 1.6e-5) and 1e-3 f_o at worst (2.1e-4)."""

    def forces(physics_dt, dtype):
        cfg = TaskConfig(model="vexat", displacement_mm=8.0, physics_dt=physics_dt, episode_steps=100)
        s = task.reset(cfg, torch.Generator().manual_seed(1), 8, "cpu", dtype)
        gen, out = torch.Generator().manual_seed(2), []
        for k in range(cfg.episode_steps):
            if k % 10 == 0:
                action = torch.rand(8, 1, generator=gen).to(dtype)
            s = task.step(cfg, s, action)[0]
            out.append(s.force.double())
        return torch.stack(out), cfg.params.max_isometric_force

    reference, fo = forces(2.5e-4, torch.float64)
    default, _ = forces(1e-3, torch.float32)
    error = (default - reference) / fo
    assert float(error.square().mean().sqrt()) < 1e-4
    assert float(error.abs().max()) < 1e-3


def test_gym_make_and_make_vec_take_vexat():
    env = gym.make("aflc_gym/ForceTracking-v0", model="vexat", episode_steps=5)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for _ in range(5):
        obs, reward, terminated, truncated, _ = env.step(np.array([0.8], np.float32))
    assert truncated and np.isfinite(reward) and obs[0] > 0.05  # force / f_o: it contracted
    venv = gym.make_vec(
        "aflc_gym/ForceTracking-v0", num_envs=3, vectorization_mode="vector_entry_point", model="vexat-rigid"
    )
    obs, _ = venv.reset(seed=0)
    obs, reward, *_ = venv.step(np.full((3, 1), 0.5, np.float32))
    assert obs.shape == (3, venv.unwrapped.config.observation_size) and np.isfinite(reward).all()


def test_a_randomised_vexat_plant_keeps_each_environments_muscle_through_take_and_concat():
    """Each environment its own f_o, l_opt, l_s and v_max; take and concat
    carry the per-env parameters and constants with the state (the curve
    tables are shared), so a subset steps as the same rows of the batch."""
    cfg = TaskConfig(model="vexat", randomize=0.2, displacement_mm=4.0)
    s = task.reset(cfg, torch.Generator().manual_seed(3), 4, "cpu", torch.float64)
    m = s.plant[0]
    assert isinstance(m, plants.VexatPlant) and m.params.max_isometric_force.shape == (4,)
    assert float(m.params.max_isometric_force.std()) > 0
    index = torch.tensor([2, 0])
    part = task.take(s, index)
    assert torch.equal(part.plant[0].params.optimal_fiber_length, m.params.optimal_fiber_length[index])
    assert part.plant[0].muscle.bank is m.muscle.bank
    joined = task.concat([part, part])
    action = torch.full((4, 1), 0.7, dtype=torch.float64)
    for _ in range(5):
        s = task.step(cfg, s, action)[0]
        joined = task.step(cfg, joined, action)[0]
    fo = float(m.params.max_isometric_force.max())
    torch.testing.assert_close(joined.force, s.force[index].repeat(2), rtol=0, atol=1e-6 * fo)


def test_a_vexat_plant_under_a_hill_task():
    """A controller trained on a Hill muscle, tested on VEXAT: targets and
    observation scales are the nominal model's, the force VEXAT's."""
    hill = TaskConfig(displacement_mm=1.0)
    other = TaskConfig(displacement_mm=1.0, plant=Plant("vexat", vexat.VexatParams.cat_soleus()))
    a, b = (task.reset(cfg, torch.Generator().manual_seed(4), 2, "cpu") for cfg in (hill, other))
    assert torch.equal(a.target, b.target)
    action = torch.full((2, 1), 0.5)
    for _ in range(20):
        a, b = task.step(hill, a, action)[0], task.step(other, b, action)[0]
    assert isinstance(b.muscle, plants.VexatMuscle) and torch.isfinite(b.force).all()
    assert not torch.allclose(a.force, b.force, rtol=0.05)


@pytest.mark.parametrize(
    "make,error,match",
    [
        (lambda: TaskConfig(model="vexat", backend="compile"), ValueError, "does not run 'vexat'; it runs on eager"),
        (lambda: TaskConfig(model="vexat", params=MuscleParams.cat_soleus()), ValueError, "single-muscle VexatParams"),
        (lambda: TaskConfig(model="vexat", coefficients={"gamma": 0.2}), ValueError, "takes no coupling coefficients"),
        (
            lambda: TaskConfig(plant=Plant("vexat", vexat.VexatParams.cat_soleus()), backend="compile"),
            ValueError,
            "eager",
        ),
        (lambda: Plant("vexat", MuscleParams.cat_soleus()), TypeError, "must be a VexatParams"),
        (lambda: Plant("millard", vexat.VexatParams.cat_soleus()), TypeError, "must be a MuscleParams"),
        (lambda: StimulationConfig(model="vexat"), ValueError, "model must be one of hatze"),
        (lambda: TaskConfig(model="vexatt"), ValueError, "unknown model 'vexatt'.*vexat-rigid"),
        (
            lambda: TaskConfig(model="vexat", params=vexat.VexatParams(max_isometric_force=torch.tensor([20.0, 21.0]))),
            ValueError,
            "single-muscle",
        ),
    ],
)
def test_a_vexat_task_refuses_what_it_cannot_run(make, error, match):
    with pytest.raises(error, match=match):
        make()


def test_mpc_plans_through_a_vexat_plant():
    """What the model-predictive baseline shoots through: the gradient of
    VEXAT's force after two control steps in their excitations matches
    central differences."""
    cfg = TaskConfig(model="vexat", displacement_mm=1.0, episode_steps=5)
    s = task.reset(cfg, torch.Generator().manual_seed(5), 2, "cpu", torch.float64)
    plant = task.nominal_plant(cfg, 2, "cpu", torch.float64)
    lengths = s.mt_length[:, :3].T

    def force(plan):
        return task.predict(cfg, "vexat", s.muscle, s.drive, plan, lengths, plant)[2][-1].sum()

    plan = torch.full((2, 2, 1), 0.4, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(force(plan), plan)
    h = 1e-5
    for k in range(2):
        bump = torch.zeros_like(plan)
        bump[k] = h
        with torch.no_grad():
            numeric = (force(plan + bump) - force(plan - bump)) / (2 * h)
        torch.testing.assert_close(grad[k].sum(), numeric, rtol=1e-4, atol=1e-8)
    assert bool((grad > 0).all())  # more excitation at either step, more force at the end
