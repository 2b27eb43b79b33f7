"""Property-based: no NaN, inf or negative force anywhere in the valid input space."""

import math

import numpy as np
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import aflc_gym

muscles = st.fixed_dictionaries(
    {
        "max_isometric_force": st.floats(1.0, 3000.0),
        "optimal_fiber_length": st.floats(0.005, 0.3),
        "tendon_slack_length": st.floats(0.002, 0.5),
        "pennation_angle": st.floats(0.0, 0.6),
        "max_contraction_velocity": st.floats(2.0, 15.0),
    }
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    model=st.sampled_from(list(aflc_gym.MODELS)),
    muscle=muscles,
    seed=st.integers(0, 2**31 - 1),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    gamma=st.floats(0.0, 0.5),
)
def test_outputs_are_finite_and_forces_nonnegative(model, muscle, seed, dtype, gamma):
    params = aflc_gym.MuscleParams(**muscle)
    lopt, ls, pen = muscle["optimal_fiber_length"], muscle["tendon_slack_length"], muscle["pennation_angle"]
    rng = np.random.default_rng(seed)
    # From a slack tendon with the fiber below its minimum length to a long
    # stretch (fiber at 1.9 l_opt and tendon at 1.08 l_s), with jumps between
    # random levels, activations from 0 to 1 (0 included), at 1 kHz.
    shortest = 0.3 * lopt * math.cos(pen) + 0.9 * ls
    longest = 1.9 * lopt + 1.08 * ls
    levels = rng.uniform(shortest, longest, size=6)
    levels[rng.integers(6)] = shortest
    lmt = np.repeat(levels, 40)
    act = np.repeat(rng.choice([0.0, 1.0, rng.uniform()], size=6), 40)
    act[rng.integers(len(act))] = 0.0
    coeffs = {"gamma": gamma} if model.startswith("aflc") else {}
    out = aflc_gym.simulate(
        model, torch.tensor(lmt, dtype=dtype), torch.tensor(act, dtype=dtype), dt=1e-3, params=params, **coeffs
    )
    for name in out._fields:
        assert torch.isfinite(getattr(out, name)).all(), name
    assert (out.force >= 0).all()
    lmin = float(params.active_force_length.min_active_norm_fiber_length) * lopt
    assert (out.fiber_length >= lmin * (1 - 1e-6)).all()
    # At the minimum length pennation is at its maximum, where asin's slope is 10.
    assert (out.pennation_angle <= params.maximum_pennation_angle + 100 * torch.finfo(dtype).eps).all()
