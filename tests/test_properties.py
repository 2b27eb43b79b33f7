"""Property-based: no NaN, inf or negative force anywhere in the valid input space."""

import math

import numpy as np
import pytest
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


def _vexat_fuzz(tendon, dtype, n=32, steps=600):
    """A batch of VEXAT muscles with random crossbridges and titin bond points, each on its own
    trial: from the reference length to random levels between a slack tendon with the fibre at
    0.3 l_opt and a fibre at 1.9 l_opt with the tendon at 1.06 l_s, at up to 2 v_max, with
    activation jumps from 0 to 1 (0 included), at 1 kHz. The params, MT lengths and activations."""
    from aflc_gym import vexat

    rng = np.random.default_rng(7)
    p = vexat.VexatParams.cat_soleus(
        tendon,
        crossbridge_stiffness=torch.tensor(rng.uniform(20.0, 100.0, n)),
        crossbridge_damping=torch.tensor(rng.uniform(0.1, 1.0, n)),
        titin_bond_point=torch.tensor(rng.uniform(0.0, 1.0, n)),
    )
    lopt, ls, pen = p.optimal_fiber_length, p.tendon_slack_length, p.pennation_angle
    shortest = 0.3 * lopt * math.cos(pen) + 0.9 * ls
    longest = 1.9 * lopt + 1.06 * ls
    fastest = 2.0 * p.max_contraction_velocity * lopt * 1e-3  # m per 1 ms step
    lmt = np.empty((steps, n))
    for j in range(n):
        x = [p.reference_mt_length()]
        while len(x) < steps:
            level = rng.uniform(shortest, longest)
            moves = int(abs(level - x[-1]) / (rng.uniform(0.25, 1.0) * fastest)) + 1
            x += list(np.linspace(x[-1], level, moves + 1)[1:]) + [level] * 10
        lmt[:, j] = x[:steps]
    act = np.repeat(rng.choice([0.0, 1.0, 0.03, 0.5], size=(steps // 30, n)), 30, axis=0)
    act[0] = rng.uniform(0.0, 1.0, n)
    return p, torch.tensor(lmt, dtype=dtype), torch.tensor(act, dtype=dtype)


@pytest.mark.parametrize("tendon", ["elastic", "rigid"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_vexat_outputs_are_finite(tendon, dtype):
    from aflc_gym import vexat

    p, lmt, act = _vexat_fuzz(tendon, dtype)
    out = vexat.simulate(lmt, act, dt=1e-3, params=p, tendon=tendon)
    for name in out._fields:
        assert torch.isfinite(getattr(out, name)).all(), name
    lopt = p.optimal_fiber_length
    assert float(out.fiber_length.min()) < 0.45 * lopt and float(out.fiber_length.max()) > 1.7 * lopt  # the range


def test_vexat_halves_a_diverging_step(monkeypatch):
    # Muscles of the fuzz batch meet transients whose full steps diverge (forces swinging to
    # -33 N within 3 ms; before the halving, to 1e20 N). Halved, the first of them stays within
    # 1 ms steps' error of steps 4 times shorter (measured: 0.6 % f_o RMS).
    from aflc_gym import vexat

    p, lmt, act = _vexat_fuzz("elastic", torch.float64)
    with monkeypatch.context() as patch:
        patch.setattr(vexat, "MAX_HALVINGS", 0)
        with pytest.raises(vexat.NotConverged, match=r"muscle \d+'s TR-BDF2 stages did not converge") as error:
            vexat.simulate(lmt, act, dt=1e-3, params=p)
        # After a halving, the muscle named is the batch's: alone, it fails there too.
        patch.setattr(vexat, "MAX_HALVINGS", 1)
        with pytest.raises(vexat.NotConverged) as halved:
            vexat.simulate(lmt, act, dt=1e-3, params=p)
        k = halved.value.muscle
        one = p.replace(**{f: v[k : k + 1] for f in p.numeric_fields() if isinstance(v := getattr(p, f), torch.Tensor)})
        with pytest.raises(vexat.NotConverged, match="muscle 0's"):
            vexat.simulate(lmt[:, k : k + 1], act[:, k : k + 1], dt=1e-3, params=one)
    j = error.value.muscle
    force = vexat.simulate(lmt, act, dt=1e-3, params=p).force[:, j]
    alone = vexat.VexatParams.cat_soleus(
        crossbridge_stiffness=float(p.crossbridge_stiffness[j]),
        crossbridge_damping=float(p.crossbridge_damping[j]),
        titin_bond_point=float(p.titin_bond_point[j]),
    )
    t, fine = np.arange(len(lmt)) * 1e-3, np.arange(4 * len(lmt) - 3) * 2.5e-4
    lmt_fine, act_fine = (torch.tensor(np.interp(fine, t, x[:, j].numpy())) for x in (lmt, act))
    reference = vexat.simulate(lmt_fine, act_fine, dt=2.5e-4, params=alone).force[::4]
    assert float(((force - reference) ** 2).mean().sqrt()) < 0.02 * p.max_isometric_force
