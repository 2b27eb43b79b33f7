"""Bad input is refused with a message a user can act on."""

import math

import numpy as np
import pytest
import torch

import aflc_gym

LMT = np.full(10, 0.065)
ACT = np.full(10, 0.5)


def test_unknown_model_lists_valid_names():
    with pytest.raises(ValueError, match="millard, millard-equilibrium, millard-rigid, aflc1, aflc2"):
        aflc_gym.simulate("hill", LMT, ACT, dt=1e-3)


@pytest.mark.parametrize(
    "kwargs,exc,match",
    [
        (dict(lmt=np.full((10, 3), 0.065), activation=np.full((10, 2), 0.5)), ValueError, "batch sizes do not match"),
        (dict(lmt=LMT, activation=np.full(9, 0.5)), ValueError, "10 samples but activation has 9"),
        (dict(lmt=np.full((10, 2, 2), 0.065), activation=ACT), ValueError, r"shape \(T,\) or \(T, N\)"),
        (dict(lmt=np.r_[LMT[:-1], np.nan], activation=ACT), ValueError, "lmt contains NaN or inf"),
        (dict(lmt=LMT, activation=np.r_[ACT[:-1], np.inf]), ValueError, "activation contains NaN or inf"),
        (dict(lmt=-LMT, activation=ACT), ValueError, "lmt must be positive"),
        (dict(lmt=LMT, activation=ACT + 1), ValueError, r"activation must be in \[0, 1\]"),
        (dict(lmt=LMT, activation=ACT, dt=0.0), ValueError, "dt must be a positive"),
        (dict(lmt=LMT, activation=ACT, dt=-1e-3), ValueError, "dt must be a positive"),
        (dict(lmt=LMT), ValueError, "exactly one of activation=, excitation= or stimulation="),
        (dict(lmt=LMT, activation=ACT, excitation=ACT), ValueError, "exactly one"),
        (dict(lmt=["a"] * 10, activation=ACT), TypeError, "lmt must be numeric"),
        (dict(lmt=LMT, activation=ACT, params="soleus"), TypeError, "params must be a MuscleParams"),
        (dict(lmt=LMT, activation=ACT, backend="jax"), ValueError, "valid backends are eager, compile"),
    ],
)
def test_simulate_refuses_bad_input(kwargs, exc, match):
    kwargs = {"dt": 1e-3, **kwargs}
    with pytest.raises(exc, match=match):
        aflc_gym.simulate("millard", **kwargs)


def test_coupling_coefficients_are_checked():
    with pytest.raises(TypeError, match="takes no coefficient gamma"):
        aflc_gym.simulate("millard", LMT, ACT, dt=1e-3, gamma=0.1)
    with pytest.raises(TypeError, match="its coefficients: gamma"):
        aflc_gym.simulate("aflc1", LMT, ACT, dt=1e-3, gama=0.1)
    with pytest.raises(ValueError, match=r"gamma .* must be in \[0.0, 3.0\]"):
        aflc_gym.simulate("aflc1", LMT, ACT, dt=1e-3, gamma=-0.1)
    with pytest.raises(ValueError, match="slack_shift_ratio"):
        aflc_gym.simulate("aflc2", LMT, ACT, dt=1e-3, slack_shift_ratio=2.0)


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("max_isometric_force", 0.0, r"max_isometric_force must be in \(0, inf\) N, got 0"),
        ("optimal_fiber_length", -0.01, r"optimal_fiber_length must be in \(0, inf\) m"),
        ("tendon_slack_length", float("nan"), "tendon_slack_length"),
        ("pennation_angle", math.pi / 2, r"pennation_angle must be in \[0, 1.5708\) rad"),
        ("pennation_angle", torch.tensor([0.1, 2.0]), "pennation_angle .* got 2"),
        ("max_contraction_velocity", 0.0, "max_contraction_velocity"),
        ("activation_time_constant", -1.0, "activation_time_constant"),
    ],
)
def test_muscle_params_refuse_invalid_values(field, value, match):
    kw = dict(max_isometric_force=1.0, optimal_fiber_length=0.1, tendon_slack_length=0.2)
    kw[field] = value
    with pytest.raises(ValueError, match=match):
        aflc_gym.MuscleParams(**kw)


def test_muscle_params_type_and_shape_errors():
    with pytest.raises(TypeError, match="max_isometric_force must be a number, a NumPy array or a torch.Tensor"):
        aflc_gym.MuscleParams("big", 0.1, 0.2)
    with pytest.raises(ValueError, match=r"shape \(N,\)"):
        aflc_gym.MuscleParams(torch.ones(2, 2), 0.1, 0.2)
    with pytest.raises(ValueError, match="different batch sizes"):
        aflc_gym.MuscleParams(torch.ones(2), torch.full((3,), 0.1), 0.2).batch_size()


def test_outputs_follow_input_dtype_and_shape():
    out = aflc_gym.simulate("aflc2", torch.tensor(LMT, dtype=torch.float32), ACT, dt=1e-3)
    assert out.force.dtype == torch.float32 and out.force.shape == (10,)
    out = aflc_gym.simulate("millard", np.full((10, 4), 0.065), ACT, dt=1e-3)
    assert out.force.dtype == torch.float64 and out.force.shape == (10, 4)
    p = aflc_gym.MuscleParams.cat_soleus(max_isometric_force=torch.tensor([10.0, 20.0, 30.0]))
    out = aflc_gym.simulate("millard", LMT, ACT, dt=1e-3, params=p)
    assert out.force.shape == (10, 3)
    torch.testing.assert_close(out.force[:, 1], 2 * out.force[:, 0])
