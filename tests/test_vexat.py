"""The VEXAT model (aflc_gym.vexat): rest is the Hill balance and stays put, the Jacobian is
the derivative's, TR-BDF2 matches a float64 Radau reference, gradients flow, bad input is refused."""

import math

import numpy as np
import pytest
import torch

from aflc_gym import vexat
from aflc_gym.trials import random_trial

TENDONS = vexat.TENDONS


def params(tendon):
    return vexat.VexatParams.cat_soleus(tendon)


def path_lengths(p, fibers, tendon_strain=0.02):
    """Path lengths (m) that put the fibre near ``fibers`` (l_opt) with the tendon about this strained."""
    fibers = torch.as_tensor(fibers, dtype=torch.float64)
    along = torch.sqrt(fibers**2 - math.sin(p.pennation_angle) ** 2)
    return p.optimal_fiber_length * along + p.tendon_slack_length * (1 + tendon_strain)


@pytest.mark.parametrize("tendon", TENDONS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_rest_is_the_hill_balance(tendon, dtype):
    # At rest the XE sits at its isometric strain and titin's segments share one force, so the
    # tendon carries cos α (a f_L(l̃) + f_PE(l̃)) of the fibre length (the calibrated f_L); the
    # low-activation term, exp(−(a/0.05)²), moves it by ~1e-8 f_o at a = 0.2.
    p = params(tendon)
    active, _, passive, _ = p.curves()
    fibers = torch.linspace(0.6, 1.6, 11)
    for a in (0.2, 0.5, 1.0):
        lmt = path_lengths(p, fibers).to(dtype)
        act = torch.full_like(lmt, a)
        state, out = vexat.equilibrium(lmt, act, p, tendon)
        lce = (out.fiber_length / p.optimal_fiber_length).double()
        hill = (a * active.exact(lce)[0] + passive.exact(lce)[0]) * torch.cos(out.pennation_angle.double())
        err = (out.tendon_force.double() / p.max_isometric_force - hill).abs().max()
        assert err < (1e-7 if dtype == torch.float64 else 1e-5), (a, float(err))
        rate, _ = vexat.derivative(state, lmt, torch.zeros_like(lmt), act, p, tendon)
        # The residual as a force: the XE force's rate over 1 ms, in f_o.
        assert float(rate.abs().max()) * 1e-3 < (1e-9 if dtype == torch.float64 else 1e-3)


@pytest.mark.parametrize("tendon", TENDONS)
def test_the_hill_muscle_at_rest_is_vexat_at_rest(tendon):
    from aflc_gym import equilibrium

    p = params(tendon)
    lmt = path_lengths(p, torch.linspace(0.6, 1.6, 21)).repeat(3)
    act = torch.tensor([0.0, 0.2, 1.0], dtype=torch.float64).repeat_interleave(21)  # a = 0, and the gate closed
    hill = equilibrium("millard" if tendon == "elastic" else "millard-rigid", lmt, act, params=p.at_rest_hill())
    _, out = vexat.equilibrium(lmt, act, p, tendon)
    assert float((hill.force - out.tendon_force).abs().max()) < 1e-6 * p.max_isometric_force
    assert float((hill.fiber_length - out.fiber_length).abs().max()) < 1e-6 * p.optimal_fiber_length


def test_the_equilibrium_newton_step_is_the_least_norm_step():
    # LU, with a unit pivot where a component is decoupled and free (a slack titin segment or
    # musculotendon), and lstsq where J is singular otherwise: lstsq's least-norm step on every row.
    gen = torch.Generator().manual_seed(3)
    J = torch.randn(5, 4, 4, generator=gen, dtype=torch.float64)
    rate = torch.randn(5, 4, generator=gen, dtype=torch.float64)
    J[1, 3, :], J[1, :, 3], rate[1, 3] = 0.0, 0.0, 0.0  # titin free
    J[2, [0, 3], :], J[2, :, [0, 3]], rate[2, [0, 3]] = 0.0, 0.0, 0.0  # titin and fibre free
    J[3, 1], rate[3, 1] = J[3, 2], rate[3, 2]  # singular, not decoupled: least squares
    least_norm = torch.linalg.lstsq(J, rate[..., None], driver="gelsd").solution[..., 0]
    step = vexat._newton_step(J, rate)
    assert torch.allclose(step, least_norm, rtol=0.0, atol=1e-12), (step - least_norm).abs().max()
    assert float(step[1, 3]) == 0.0 and float(step[2, 0]) == 0.0 and float(step[2, 3]) == 0.0


@pytest.mark.parametrize("tendon", TENDONS)
def test_rest_stays_at_rest_for_a_second(tendon):
    p = params(tendon)
    lmt = path_lengths(p, [0.8, 1.0, 1.2]).float()
    act = torch.tensor([0.0, 0.3, 1.0])
    steps = 501  # 1 s at 2 ms
    trial = vexat.simulate(lmt.repeat(steps, 1), act.repeat(steps, 1), dt=0.002, params=p, tendon=tendon)
    drift = (trial.force - trial.force[0]).abs().max() / p.max_isometric_force
    assert drift < 1e-4, float(drift)


@pytest.mark.parametrize("size", [3, 4])
def test_a_stage_matrix_inverse_is_linalgs(size):
    """The single steps' Newton matrix, inverted entry by entry (its
    adjugate over its determinant, ``vexat._factor``), is torch.linalg's
    inverse of I − beta J within 1e-10 of its largest entry, for random J."""
    gen = torch.Generator().manual_seed(1)
    J = 3.0 * torch.randn(256, size, size, generator=gen, dtype=torch.float64)
    inverse = vexat._factor(0.5, J).permute(2, 0, 1)
    expected = torch.linalg.inv(torch.eye(size, dtype=torch.float64) - 0.5 * J)
    error = (inverse - expected).abs().amax((1, 2)) / expected.abs().amax((1, 2))
    assert float(error.max()) <= 1e-10


@pytest.mark.parametrize("tendon", TENDONS)
@pytest.mark.parametrize("batched", [False, True])
def test_jacobian_is_the_derivatives_by_finite_differences(tendon, batched):
    """Batched: every numeric parameter its own per muscle (±10 %), for as
    many muscles as the state has components, where a per-muscle constant
    against a row's last dimension would broadcast silently."""
    p = params(tendon)
    gen = torch.Generator().manual_seed(0)
    n = 4 if batched else 32
    lmt = path_lengths(p, 0.7 + 0.8 * torch.rand(n, generator=gen, dtype=torch.float64), 0.03)
    if batched:
        spread = lambda: 1.0 + 0.2 * (torch.rand(n, generator=gen, dtype=torch.float64) - 0.5)  # noqa: E731
        p = p.replace(**{f: float(getattr(p, f)) * spread() for f in p.numeric_fields()})
    act = torch.rand(n, generator=gen, dtype=torch.float64)
    act[:3] = torch.tensor([0.0, 0.04, 1.0], dtype=torch.float64)
    velocity = 0.2 * (torch.rand(n, generator=gen, dtype=torch.float64) - 0.5)
    state, _ = vexat.equilibrium(lmt, act, p, tendon)
    spread = torch.tensor([0.02, 0.3, 0.002, 0.01][4 - state.shape[1] :], dtype=torch.float64)
    state = state + spread * torch.randn(state.shape, generator=gen, dtype=torch.float64)
    J = vexat.jacobian(state, lmt, velocity, act, p, tendon)
    h = 1e-7 * torch.tensor([1.0, 1.0, 0.01, 0.1][4 - state.shape[1] :], dtype=torch.float64)
    columns = []
    for i in range(state.shape[1]):
        e = torch.zeros_like(state)
        e[:, i] = h[i]
        up, _ = vexat.derivative(state + e, lmt, velocity, act, p, tendon)
        down, _ = vexat.derivative(state - e, lmt, velocity, act, p, tendon)
        columns.append((up - down) / (2 * h[i]))
    fd = torch.stack(columns, -1)
    rel = (J - fd).abs() / fd.abs().amax(-1, keepdim=True).clamp_min(1e-12)
    assert float(rel.max()) < 1e-6, float(rel.max())


def test_tendon_and_fibre_carry_one_force_along_the_tendon():
    # The fibre velocity's closed form is the force balance at the junction, solved: the tendon's
    # force (spring and damper) equals the fibre's (XE, titin, ECM and their dampers) times cos α,
    # at any state and path velocity.
    p = params("elastic")
    gen = torch.Generator().manual_seed(2)
    n = 256
    lmt = path_lengths(p, 0.7 + 0.8 * torch.rand(n, generator=gen, dtype=torch.float64), 0.03)
    act = torch.rand(n, generator=gen, dtype=torch.float64)
    velocity = 0.3 * (torch.rand(n, generator=gen, dtype=torch.float64) - 0.5)
    state, _ = vexat.equilibrium(lmt, act, p)
    state = state + torch.tensor([0.02, 0.3, 0.002, 0.01], dtype=torch.float64) * torch.randn(
        state.shape, generator=gen, dtype=torch.float64
    )
    rate, out = vexat.derivative(state, lmt, velocity, act, p)
    fiber, v_slide, strain, titin1 = state.unbind(-1)
    active, _, passive, _ = p.curves()
    kx_max, bx_max, lam = p.crossbridge_stiffness, p.crossbridge_damping, p.ecm_fraction
    attached = act * active.exact(fiber - 2 * strain + 2 / kx_max)[0]
    xe = attached * (kx_max * strain + bx_max * (0.5 * rate[:, 0] - v_slide))
    w2 = p.titin_shares[1]
    slack2 = w2 * (0.5 - vexat.T12 - vexat.HALF_MYOSIN)
    titin2 = 0.5 * fiber - titin1 - (vexat.T12 + vexat.HALF_MYOSIN)
    f2 = (1 - lam) * passive.exact(1 + 2 * (titin2 - slack2) / w2)[0]
    ecm = lam * passive.exact(fiber)[0] + p.numerical_damping * 0.5 * rate[:, 0]
    fiber_force = (xe + f2 + ecm) * torch.cos(out.pennation_angle) * p.max_isometric_force
    assert torch.allclose(out.tendon_force, fiber_force, rtol=0, atol=1e-6 * p.max_isometric_force)


def test_steady_shortening_follows_the_force_velocity_curve():
    # Under a constant fibre velocity the attachment slides with the fibre, and the XE force
    # settles at a f_L f_V (to τ β_C v̂ ~ 1e-3 f_o): the Hill model VEXAT tracks at long range.
    # Shortening from 0.95 l_opt, where titin and the ECM are slack: lengthening stretches
    # titin's distal segment while its bond holds the proximal one, which is the model's point.
    p = params("rigid")
    active, velocity_curve, _, _ = p.curves()
    dt, steps = 5e-4, 241
    speeds = torch.tensor([-0.6, -0.3, -0.1], dtype=torch.float64)  # v_max
    lopt, vmax = p.optimal_fiber_length, p.max_contraction_velocity
    t = torch.arange(steps, dtype=torch.float64)[:, None] * dt
    cos = math.cos(p.pennation_angle)  # the path moves by about cos α times the fibre
    lmt = path_lengths(p, torch.full_like(speeds, 0.95), 0.0) + cos * speeds * vmax * lopt * t
    trial = vexat.simulate(lmt, torch.full_like(lmt, 0.8), dt=dt, params=p, tendon="rigid")
    fiber = trial.fiber_length[-1] / lopt
    fv = velocity_curve.exact(trial.fiber_velocity[-1] / (vmax * lopt))[0]
    hill = 0.8 * active.exact(fiber)[0] * fv * torch.cos(trial.pennation_angle[-1]) * p.max_isometric_force
    assert (trial.force[-1] - hill).abs().max() < 0.02 * p.max_isometric_force, (trial.force[-1], hill)


def _trials(p, steps, dt):
    """Three trials (T, 3): an isometric activation step, a 3 mm stretch at 30 mm/s under
    activation, a 35 + 90 Hz length perturbation of 1.2 mm at a = 0.25."""
    t = torch.arange(steps, dtype=torch.float64) * dt
    l0 = float(path_lengths(p, [1.0]))
    ramp = 0.003 * torch.clamp((t - 0.05) / 0.1, 0, 1)
    wobble = 0.0008 * torch.sin(2 * math.pi * 35 * t) + 0.0004 * torch.sin(2 * math.pi * 90 * t + 1.0)
    lmt = torch.stack([torch.full_like(t, l0), l0 + ramp, l0 + wobble], 1)
    act = torch.stack([0.05 + 0.9 * (t > 0.02), torch.full_like(t, 0.6), torch.full_like(t, 0.25)], 1)
    return lmt, act


@pytest.mark.slow  # Radau in float64, ~1 min
@pytest.mark.parametrize("tendon", TENDONS)
def test_tr_bdf2_at_half_a_millisecond_matches_a_float64_radau_reference(tendon):
    pytest.importorskip("scipy")
    from aflc_gym.harness.vexat_oracle import radau_trial

    p, dt = params(tendon), 5e-4
    lmt, act = _trials(p, 401, dt)
    reference = radau_trial(lmt.numpy(), act.numpy(), dt=dt, params=p, tendon=tendon)
    for dtype in (torch.float64, torch.float32):
        force = vexat.simulate(lmt.to(dtype), act.to(dtype), dt=dt, params=p, tendon=tendon).force
        rms = np.sqrt(((force.double().numpy() - reference) ** 2).mean(0)) / p.max_isometric_force
        assert (rms < 1e-3).all(), (dtype, rms)


def test_gradients_flow_to_activation_and_tensor_parameters():
    base = params("elastic")
    stiffness = torch.tensor([47.9, 30.0], dtype=torch.float64, requires_grad=True)
    p = vexat.VexatParams(crossbridge_stiffness=stiffness)
    lmt, act = _trials(base, 201, 1e-3)
    act = act[:, 1:].clone().requires_grad_(True)
    force = vexat.simulate(lmt[:, 1:], act, dt=1e-3, params=p).force
    force.sum().backward()
    assert torch.isfinite(stiffness.grad).all() and (stiffness.grad != 0).all()
    assert torch.isfinite(act.grad).all() and act.grad.abs().sum() > 0


def _step_by_step(monkeypatch):
    """No batch is solved a window at a time: every step by itself, as large batches are."""
    monkeypatch.setattr(vexat, "WINDOWED_MUSCLES", 0)


@pytest.mark.parametrize("tendon", TENDONS)
@pytest.mark.parametrize("dtype, within", [(torch.float64, 1e-6), (torch.float32, 1e-4)])
def test_windows_and_single_steps_solve_the_same_equations(tendon, dtype, within, monkeypatch):
    """Four muscles on random trials of their own, 0.4 s: the forces of the
    windows (the solve of small batches) and of single steps agree within
    the stages' tolerance in float64 (measured 3e-7 f_o) and float32's
    round-off (4e-5 f_o; each 1e-5 f_o RMS from the float64 solve), and
    every step of these trials is a window's."""
    rng = np.random.default_rng(3)
    p = params(tendon)
    trials = [random_trial(rng, 400, 1e-3, p.reference_mt_length(), 0.004) for _ in range(4)]
    lmt, act = (torch.tensor(np.stack(x, 1), dtype=dtype) for x in zip(*trials))
    with monkeypatch.context() as patch:
        patch.setattr(vexat, "_step", None)  # a window that left a step unsolved would call it
        windows = vexat.simulate(lmt, act, dt=1e-3, params=p, tendon=tendon).force
    _step_by_step(monkeypatch)
    steps = vexat.simulate(lmt, act, dt=1e-3, params=p, tendon=tendon).force
    assert float(steps.amax()) > 0.3 * p.max_isometric_force  # it was driven
    assert float((windows - steps).abs().max()) <= within * p.max_isometric_force


def test_a_windows_width_changes_its_cost_not_its_forces(monkeypatch):
    """16 muscles on random trials of their own, 0.4 s, float64: windows of
    32 steps (the default for 16 muscles), 8 and 64 solve every step (none
    is left to single steps) to the same forces within 1e-8 f_o (measured
    4e-9 and 2e-11: Newton converges past the stages' tolerance, to 2e-11
    f_o of single steps solved to 1e-12, where single steps at the
    tolerance are 1e-6 f_o from it)."""
    rng = np.random.default_rng(3)
    p = params("elastic")
    trials = [random_trial(rng, 400, 1e-3, p.reference_mt_length(), 0.004) for _ in range(16)]
    lmt, act = (torch.tensor(np.stack(x, 1), dtype=torch.float64) for x in zip(*trials))
    monkeypatch.setattr(vexat, "_step", None)  # a window that left a step unsolved would call it
    forces = {}
    for width in (None, 8, 64):
        with monkeypatch.context() as patch:
            if width:
                patch.setattr(vexat, "WINDOW_STEPS", (width, width))
            forces[width] = vexat.simulate(lmt, act, dt=1e-3, params=p).force
    assert float(forces[None].amax()) > 0.3 * p.max_isometric_force  # it was driven
    for width in (8, 64):
        assert float((forces[width] - forces[None]).abs().max()) <= 1e-8 * p.max_isometric_force


@pytest.mark.parametrize("solve", ["windows", "steps"])
@pytest.mark.parametrize("tendon", TENDONS)
def test_gradients_are_the_solved_steps_derivatives(tendon, solve, monkeypatch):
    """d force / d parameter, float64, against central differences of the
    simulation over 0.3 s of random length and activation, solved a window
    at a time (as small batches are) or step by step (as large ones are).
    Both carry the implicit function theorem's gradient: within 5e-6 (the
    solves' tolerance sets the differences' own error, ~1e-6); the
    derivative of the frozen-matrix iterations was 3e-5 off. The values are
    those of a call without gradients."""
    if solve == "steps":
        _step_by_step(monkeypatch)
    rng = np.random.default_rng(0)
    trials = [random_trial(rng, 300, 1e-3, params(tendon).reference_mt_length(), 0.004) for _ in range(2)]
    lmt, act = (torch.tensor(np.stack(x, 1), dtype=torch.float64) for x in zip(*trials))

    def loss(stiffness):
        p = vexat.VexatParams.cat_soleus(tendon, crossbridge_stiffness=stiffness)
        return vexat.simulate(lmt, act, dt=1e-3, params=p, tendon=tendon).force.sum()

    k = torch.tensor([47.9, 30.0], dtype=torch.float64, requires_grad=True)
    value = loss(k)
    (grad,) = torch.autograd.grad(value, k)
    h = 1e-4
    with torch.no_grad():
        assert torch.equal(value, loss(k))  # the gradient leaves the values as they are
        numeric = torch.stack([(loss(k + h * e) - loss(k - h * e)) / (2 * h) for e in torch.eye(2, dtype=k.dtype)])
    assert (numeric.abs() > 1.0).all()
    assert torch.allclose(grad, numeric, rtol=5e-6, atol=0.0), (grad, numeric)


def test_gradients_stay_finite_through_ten_thousand_steps():  # forward and back: ~0.4 GB
    rng = np.random.default_rng(0)
    trials = [random_trial(rng, 10_000, 1e-3, params("elastic").reference_mt_length(), 0.004) for _ in range(2)]
    lmt, act = (torch.tensor(np.stack(x, 1), dtype=torch.float32) for x in zip(*trials))
    act.requires_grad_(True)
    stiffness = torch.tensor([47.9, 30.0], requires_grad=True)
    p = vexat.VexatParams.cat_soleus(crossbridge_stiffness=stiffness)
    vexat.simulate(lmt, act, dt=1e-3, params=p).force.sum().backward()
    assert torch.isfinite(stiffness.grad).all() and (stiffness.grad != 0).all()
    assert torch.isfinite(act.grad).all() and (act.grad[-1000:] != 0).any()  # the last second still reaches the loss


def _input_box(tendon, n=4096):
    """States and inputs over the box: zero to full activation, slack to taut tendon, short to
    long fibres, fast shortening and lengthening (float64)."""
    p = params(tendon)
    gen = torch.Generator().manual_seed(1)
    fibers = 0.3 + 1.7 * torch.rand(n, generator=gen, dtype=torch.float64)
    lmt = path_lengths(p, fibers, 0.0) + p.tendon_slack_length * 0.08 * (torch.rand(n, generator=gen) - 0.3)
    speed = 2 * p.max_contraction_velocity * p.optimal_fiber_length
    velocity = speed * (2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1)
    act = torch.rand(n, generator=gen, dtype=torch.float64)
    act[::7] = 0.0
    v_slide = 0.5 * p.max_contraction_velocity * (2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1)
    strain = 0.05 * (torch.rand(n, generator=gen, dtype=torch.float64) - 0.5)
    titin1 = 0.3 * torch.rand(n, generator=gen, dtype=torch.float64)
    parts = [fibers, v_slide, strain, titin1] if tendon == "elastic" else [v_slide, strain, titin1]
    return torch.stack(parts, 1), lmt, velocity, act


@pytest.mark.parametrize("tendon", TENDONS)
def test_derivative_is_finite_over_the_input_box(tendon):
    p = params(tendon)
    inputs = _input_box(tendon)
    for dtype in (torch.float64, torch.float32):
        state, lmt, velocity, act = (x.to(dtype) for x in inputs)
        rate, out = vexat.derivative(state, lmt, velocity, act, p, tendon)
        J = vexat.jacobian(state, lmt, velocity, act, p, tendon)
        assert torch.isfinite(rate).all() and torch.isfinite(J).all()
        assert all(torch.isfinite(x).all() for x in [*out[:5], *out.power])


@pytest.mark.parametrize("tendon", TENDONS)
def test_power_balances_and_the_stored_energy_is_the_springs_work(tendon):
    # Path power = stored + XE spring + dissipated + crossbridge work at every state of the box, and
    # the stored energy's rate along the derivative is its power term (central difference).
    p = params(tendon)
    state, lmt, velocity, act = _input_box(tendon)
    rate, out = vexat.derivative(state, lmt, velocity, act, p, tendon)
    path, *parts = out.power
    size = path.abs() + sum(x.abs() for x in parts)  # round-off is relative to the terms summed
    assert ((path - sum(parts)).abs() <= 1e-10 * size).all()
    scale = p.max_isometric_force * p.optimal_fiber_length * p.max_contraction_velocity  # W
    assert (out.power.dissipated >= 0).all()
    h = 1e-6 / (1.0 + rate.abs().max(-1).values / 100.0)  # s: the box's fastest states move far in 1 µs
    up = vexat.stored_energy(state + h[:, None] * rate, lmt + h * velocity, p, tendon)
    down = vexat.stored_energy(state - h[:, None] * rate, lmt - h * velocity, p, tendon)
    err = ((up - down) / (2 * h) - out.power.passive_elastic).abs()
    assert (err <= 1e-3 * out.power.passive_elastic.abs() + 1e-5 * scale).all(), float(err.max())
    assert (vexat.stored_energy(state, lmt, p, tendon) >= 0).all()


@pytest.mark.parametrize("tendon", TENDONS)
def test_energy_balances_over_a_ten_second_random_trial(tendon):
    # The work the path does equals the change of the springs' stored energy plus the XE spring's,
    # the dampers' and the crossbridges' work, each integrated (trapezoid) over the float32 steps:
    # within 1e-3 f_o l_opt of a path work of ~0.4 f_o l_opt (measured: 9e-5 elastic, 2e-6 rigid).
    p, dt = params(tendon), 2e-3
    rng = np.random.default_rng(0)
    trials = [random_trial(rng, 5_001, dt, p.reference_mt_length(), 0.004) for _ in range(2)]
    lmt, act = (torch.tensor(np.stack(x, 1), dtype=torch.float32) for x in zip(*trials))
    with torch.no_grad():
        states = vexat.integrate(lmt, act, dt=dt, params=p, tendon=tendon)
        velocity = (lmt[1:] - lmt[:-1]) / dt  # the path's, over each step
        ends = [
            vexat.derivative(states[k], lmt[k], velocity, act[k], p, tendon)[1].power for k in (np.s_[:-1], np.s_[1:])
        ]
    path, *parts = (0.5 * dt * (a.double() + b.double()).sum(0) for a, b in zip(*ends))
    energy = vexat.stored_energy(states[[0, -1]].double(), lmt[[0, -1]].double(), p, tendon)
    unit = p.max_isometric_force * p.optimal_fiber_length
    balance = (path - (energy[1] - energy[0]) - sum(parts[1:])) / unit
    assert (path / unit > 0.1).all()  # the trial does work on the muscle
    assert (balance.abs() < 1e-3).all(), balance


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(tendon="stiff"), ValueError, "tendon must be one of elastic, rigid"),
        (dict(activation=np.full(5, 1.5)), ValueError, r"activation must be in \[0, 1\]"),
        (dict(activation=np.full(4, 0.5)), ValueError, "must have one shape"),
        (dict(lmt=-np.ones(5)), ValueError, "lmt must be positive"),
        (dict(params=object()), TypeError, "params must be a VexatParams"),
        (dict(dt=0.0), ValueError, "dt must be a positive number of seconds"),
    ],
)
def test_bad_input_is_refused(kwargs, error, match):
    call = dict(lmt=np.full(5, float(path_lengths(params("elastic"), [1.0]))), activation=np.full(5, 0.5), dt=1e-3)
    call.update(kwargs)
    with pytest.raises(error, match=match):
        vexat.simulate(call.pop("lmt"), call.pop("activation"), **call)


def test_reference_length_puts_the_fibre_at_optimum_and_needs_one_muscle():
    p = params("elastic")
    lmt = p.reference_mt_length()
    assert lmt == pytest.approx(float(path_lengths(p, [1.0], tendon_strain=0.03)), rel=1e-12)
    with pytest.raises(ValueError, match="single muscle"):
        vexat.VexatParams(optimal_fiber_length=torch.tensor([0.04, 0.05])).reference_mt_length()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_a_batch_can_mix_titin_bond_points(dtype):
    # The bond point Q sets the titin segments' shares; as an (N,) tensor each muscle gets its own,
    # in the state's dtype, as with a float per muscle run alone.
    p = params("elastic")
    t = torch.arange(300, dtype=torch.float64)[:, None] * 1e-3
    lmt = (p.reference_mt_length() + 3e-3 * torch.clamp((t - 0.1) * 10, 0, 1)).expand(-1, 3).to(dtype)
    act = torch.full_like(lmt, 0.8)
    points = [0.2, 0.5, 0.9]
    batch = vexat.simulate(
        lmt, act, dt=1e-3, params=vexat.VexatParams.cat_soleus(titin_bond_point=torch.tensor(points))
    )
    assert batch.force.dtype == dtype
    forces = []
    for i, q in enumerate(points):
        alone = vexat.simulate(lmt[:, i], act[:, i], dt=1e-3, params=vexat.VexatParams.cat_soleus(titin_bond_point=q))
        forces.append(float(alone.force[-1]))
        torch.testing.assert_close(batch.force[:, i], alone.force, rtol=1e-5, atol=1e-4)
    assert forces[2] > forces[0] + 1.0  # the stretch's force depends on Q: the comparison is not of equals


def test_the_fitted_preset_is_a_set_of_valid_parameters():
    preset = vexat.PRESETS["fitted"]
    fitted = vexat.VexatParams.cat_soleus(**preset)
    assert all(getattr(fitted, k) == x for k, x in preset.items())
    assert fitted.sliding_time_constant == vexat.VexatParams.cat_soleus().sliding_time_constant


@pytest.mark.parametrize("model", list(vexat.NAMES))
def test_the_core_entry_points_run_vexat(model):
    import aflc_gym

    tendon = vexat.NAMES[model]
    p = params(tendon)
    lmt, act = _trials(p, 41, 1e-3)
    trial = aflc_gym.simulate(model, lmt, act, dt=1e-3, params=p)
    direct = vexat.simulate(lmt, act, dt=1e-3, params=p, tendon=tendon)
    assert all(torch.equal(a, b) for a, b in zip(trial, direct))
    rest = aflc_gym.equilibrium(model, lmt[0], 0.5, params=p)  # the activation broadcasts
    _, out = vexat.equilibrium(lmt[0], torch.full_like(lmt[0], 0.5), p, tendon)
    assert torch.equal(rest.force, out.tendon_force) and torch.equal(rest.fiber_length, out.fiber_length)
    a = aflc_gym.inverse_activation(model, rest.force, lmt[0], p)
    assert torch.allclose(a, torch.full_like(a, 0.5), atol=1e-9)
    with pytest.raises(ValueError, match="lmt must be positive"):
        aflc_gym.equilibrium(model, -lmt[0], 0.5, params=p)
    with pytest.raises(ValueError, match="has no coupling coefficients; got gamma"):
        aflc_gym.equilibrium(model, lmt[0], 0.5, params=p, gamma=0.1)


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(excitation=np.full(5, 0.5), activation=None), ValueError, "takes activation=.*; not excitation"),
        (dict(backend="compile"), ValueError, "on the eager backend; not compile"),
        (dict(gamma=0.1), ValueError, "not gamma"),
        (dict(params=vexat.VexatParams.cat_soleus().at_rest_hill()), TypeError, "params must be a VexatParams"),
    ],
)
def test_simulate_refuses_what_vexat_does_not_take(kwargs, error, match):
    import aflc_gym

    call = {"activation": np.full(5, 0.5), "dt": 1e-3, **kwargs}
    with pytest.raises(error, match=match):
        aflc_gym.simulate("vexat", np.full(5, params("elastic").reference_mt_length()), **call)


def test_params_round_trip_through_json_and_bad_files_name_the_field(tmp_path):
    p = vexat.VexatParams.cat_soleus("rigid", crossbridge_stiffness=torch.tensor([40.0, 55.0]), titin_bond_point=0.7)
    p.save(tmp_path / "p.json")
    back = vexat.VexatParams.load(tmp_path / "p.json")
    assert torch.equal(back.crossbridge_stiffness, p.crossbridge_stiffness)
    assert back.replace(crossbridge_stiffness=1.0) == p.replace(crossbridge_stiffness=1.0)  # every other field
    (tmp_path / "bad.json").write_text('{"crossbridge_stifness": 40}')
    with pytest.raises(ValueError, match="bad.json: unknown field.*crossbridge_stifness; the fields are"):
        vexat.VexatParams.load(tmp_path / "bad.json")
    (tmp_path / "neg.json").write_text('{"crossbridge_stiffness": -1}')
    with pytest.raises(ValueError, match="neg.json: VexatParams.crossbridge_stiffness must be"):
        vexat.VexatParams.load(tmp_path / "neg.json")
    (tmp_path / "broken.json").write_text('{"crossbridge_stiffness": }')
    with pytest.raises(ValueError, match="broken.json, line 1, column"):
        vexat.VexatParams.load(tmp_path / "broken.json")
