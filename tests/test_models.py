"""Trajectories against OpenSim 4.6, AFLC coupling properties, batching, dtypes, gradients."""

import math

import numpy as np
import pytest
import torch

import aflc_gym
from aflc_gym import models, simulation
from aflc_gym.models import MODELS, get_model, muscle_step, muscle_tensors, static_equilibrium
from aflc_gym.harness.oracle import opensim_trial
from aflc_gym.simulation import coupling_coefficients
from conftest import DT


@pytest.mark.parametrize("model", ["millard", "millard-equilibrium", "millard-rigid"])
def test_trajectories_match_opensim(model, soleus, random_trials):
    lmt, act = random_trials
    ours = aflc_gym.simulate(model, lmt, act, dt=DT, params=soleus)  # all trials in one batch
    fo = soleus.max_isometric_force
    for i in range(lmt.shape[1]):
        ref = opensim_trial(model, lmt[:, i], act[:, i], dt=DT, params=soleus)
        rms = np.sqrt(np.mean((ours.force[:, i].numpy() - ref["force"]) ** 2)) / fo
        assert rms < 0.002, f"{model} trial {i}: RMS error {100 * rms:.3f} % of f_o"
        np.testing.assert_allclose(ours.fiber_length[:, i].numpy(), ref["fiber_length"], atol=2e-5)


def test_activation_dynamics_match_opensim(soleus):
    t = np.arange(1001) * DT
    lmt = np.full_like(t, soleus.reference_mt_length())
    u = np.where((t > 0.1) & (t < 0.4), 0.9, 0.05) + np.where(t > 0.6, 0.4 * np.sin(2 * np.pi * 3 * t) ** 2, 0)
    ours = aflc_gym.simulate("millard", lmt, excitation=u, dt=DT, params=soleus)
    ref = opensim_trial("millard", lmt, excitation=u, dt=DT, params=soleus)
    assert np.abs(ours.activation.numpy() - ref["activation"]).max() < 0.005
    rms = np.sqrt(np.mean((ours.force.numpy() - ref["force"]) ** 2)) / soleus.max_isometric_force
    assert rms < 0.002


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-9), (torch.float32, 2e-6)])
def test_held_excitation_activation_is_the_odes_solution(soleus, dtype, tol):
    """Every step of a held excitation, rising and falling, from a_min to 1
    and back, against scipy's Radau on the same ODE at 1e-12."""
    integrate = pytest.importorskip("scipy.integrate")
    m = muscle_tensors(soleus, get_model("millard"), dtype, "cpu")
    t_act, t_deact, a_min = (
        float(x) for x in (m.activation_time_constant, m.deactivation_time_constant, m.minimum_activation)
    )
    rng = np.random.default_rng(3)
    starts = np.concatenate([[a_min, 1.0, 0.3], rng.uniform(a_min, 1.0, 13)])
    held = np.concatenate([[1.0, a_min, 0.3], rng.uniform(a_min, 1.0, 13)])
    steps, dt = 20, 1e-3
    ours = models.activation_steps(torch.tensor(starts, dtype=dtype), torch.tensor(held, dtype=dtype), dt, m, steps)
    for i, (a0, u) in enumerate(zip(starts, held)):

        def rate(_, a, u=u):
            tau = t_act * (0.5 + 1.5 * a) if u > a0 else t_deact / (0.5 + 1.5 * a)
            return (u - a) / tau

        ref = integrate.solve_ivp(
            rate, (0, steps * dt), [a0], method="Radau", rtol=1e-12, atol=1e-14, t_eval=np.arange(1, steps + 1) * dt
        ).y[0]
        np.testing.assert_allclose(ours[:, i].numpy(), ref, atol=tol, rtol=0, err_msg=f"a0 {a0:.3f}, u {u:.3f}")


def test_activation_gradients_match_finite_differences_and_are_finite_where_u_is_a(soleus):
    m = muscle_tensors(soleus, get_model("millard"), torch.float64, "cpu")
    a = torch.tensor([0.05, 0.9, 0.4], dtype=torch.float64, requires_grad=True)
    u = torch.tensor([0.8, 0.2, 0.7], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, u: models.activation_steps(a, u, 1e-3, m, 10), (a, u))
    # u = a is the ODE's kink (τ switches there): one branch's gradient, finite
    held = torch.full((2,), 0.4, dtype=torch.float64, requires_grad=True)
    models.activation_steps(held, held.detach().clone().requires_grad_(), 1e-3, m, 10).sum().backward()
    assert torch.isfinite(held.grad).all()


def _worst_imbalance(name, lmt, act, params, dt):
    """Largest fiber-tendon force imbalance (units of f_o) over the steps of a
    trial, at the fiber length and velocity each step accepts."""
    model = get_model(name)
    m = muscle_tensors(params, model, torch.float64, "cpu")
    coeffs = coupling_coefficients(name, lmt.shape[1], torch.float64, "cpu")
    state = static_equilibrium(lmt[0], act[0], m, model, coeffs)
    worst = 0.0
    for t in range(1, lmt.shape[0]):
        state, out = muscle_step(state, lmt[t], None, act[t], dt, m, model, coeffs)
        lt = out.fiber_length / m.optimal_fiber_length
        cos = torch.sqrt(1 - (m.sin_pennation_at_optimal / lt) ** 2)
        v = out.fiber_velocity / (m.max_contraction_velocity * m.optimal_fiber_length)
        active, _ = models.active_force(lt, act[t], m, model, coeffs)
        fm = active * m.curves.force_velocity(v) + m.curves.passive_force_length(lt) + model.fiber_damping * v
        worst = max(worst, float((fm * cos - out.force / m.max_isometric_force).abs().max()))
    return worst


def test_newton_converges(soleus, random_trials):
    """Every step's fiber-tendon force imbalance is below 1e-4 f_o."""
    lmt, act = (torch.tensor(x) for x in random_trials)
    for name in ["millard", "millard-equilibrium", "aflc1", "aflc2"]:
        worst = _worst_imbalance(name, lmt, act, soleus, DT)
        assert worst < 1e-4, f"{name}: residual {worst:.2e} f_o"


@pytest.mark.parametrize("name", ["millard", "millard-equilibrium", "aflc1", "aflc2"])
def test_newton_slope_is_the_residuals_derivative(name):
    """The slope each Newton iteration divides by is the derivative of its
    residual (autograd, float64), with a pennated fiber. Nothing else would
    catch a wrong slope: it only slows Newton, and the bracketed solve then
    holds every step's force balance anyway."""
    params = aflc_gym.MuscleParams.cat_soleus(pennation_angle=0.4)
    model, n = get_model(name), 64
    m = muscle_tensors(params, model, torch.float64, "cpu")
    coeffs = coupling_coefficients(name, n, torch.float64, "cpu")
    rng = np.random.default_rng(3)
    lmt = torch.tensor(params.reference_mt_length() + rng.uniform(-0.004, 0.004, n))
    act = torch.tensor(rng.uniform(0.02, 1.0, n))
    state = static_equilibrium(lmt, act, m, model, coeffs)
    step = models._elastic(state, lmt + 2e-5, act, DT, m, model, coeffs)
    d = torch.tensor(rng.uniform(-2e-3, 2e-3, n), requires_grad=True)
    r, dr = step.residual(d)
    (expected,) = torch.autograd.grad(r.sum(), d)
    assert dr.abs().min() > 1.0  # units of f_o per unit l̃: the case has a slope to get wrong
    torch.testing.assert_close(dr, expected, rtol=1e-9, atol=1e-9)


def _abrupt_trial(soleus, n=64, steps=300, seed=0):
    """What an agent exploring at random does: excitation drawn anew every
    10 ms, turned into activation by the activation dynamics, with the MT
    length moving ±4 mm at up to 4 Hz, piecewise linear between 10 ms
    control steps."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * DT
    m = muscle_tensors(soleus, get_model("millard"), torch.float64, "cpu")
    u = torch.tensor(np.repeat(rng.uniform(0, 1, (steps // 10 + 1, n)), 10, axis=0)[:steps])
    act = [torch.full((n,), 0.05, dtype=torch.float64)]
    for k in range(1, steps):
        act.append(models.activation_step(act[-1], u[k], DT, m))
    phase = rng.uniform(0, 2 * np.pi, n)
    knots = soleus.reference_mt_length() + 0.004 * np.sin(2 * np.pi * 4 * t[::10, None] + phase)
    lmt = np.stack([np.interp(t, t[::10], knots[:, i]) for i in range(n)], 1)
    return torch.tensor(lmt), torch.stack(act)


def test_every_step_converges_under_abrupt_inputs(soleus, monkeypatch):
    """Under random excitation, two fixed Newton iterations leave force
    imbalances of a good part of f_o (the Newton iterates cycle across the
    knee of f_V); muscle_step iterates on and brackets until each step holds
    to ~1e-5 f_o."""
    lmt, act = _abrupt_trial(soleus)
    worst = _worst_imbalance("millard", lmt, act, soleus, DT)
    assert worst < 5e-5, f"residual {worst:.2e} f_o"
    monkeypatch.setattr(models, "MAX_NEWTON_ITERATIONS", 2)
    monkeypatch.setattr(models, "NEWTON_TOLERANCE", math.inf)
    assert _worst_imbalance("millard", lmt, act, soleus, DT) > 0.05  # the case is a hard one


@pytest.mark.slow  # compiles
@pytest.mark.xdist_group("one-muscle-compile")  # one worker compiles the one-muscle package, the others load it
def test_compiled_backend_matches_eager(soleus, monkeypatch):
    """backend="compile" scans compiled Newton steps over the trial (one
    muscle: over windows of time).
    On the abrupt trial some steps end unconverged; only those entries are
    solved again eagerly and scan on from there. It matches eager within
    the force balance both hold (5e-5 f_o; it differs by ~2e-5 f_o), for a
    batch of different muscles and for one muscle. Their arithmetic differs,
    not their iterations: both stop updating an entry once it has converged,
    the compiled step by a mask and eager by a mask and, once no entry is
    left, a break."""
    lmt, act = (x.float() for x in _abrupt_trial(soleus, n=6, steps=300))
    params = soleus.replace(
        optimal_fiber_length=torch.linspace(0.036, 0.040, 6), max_contraction_velocity=np.linspace(4, 6, 6)
    )
    from aflc_gym import compiled

    eager = aflc_gym.simulate("millard", lmt, act, dt=DT, params=params)
    redone = []
    solve = compiled.muscle_step
    monkeypatch.setattr(compiled, "muscle_step", lambda *a: redone.append(a[1].shape[0]) or solve(*a))
    fused = aflc_gym.simulate("millard", lmt, act, dt=DT, params=params, backend="compile")
    assert redone and max(redone) < 6, redone  # some steps were solved again, never the whole batch
    for field, atol in [("force", 5e-5 * soleus.max_isometric_force), ("fiber_length", 1e-7), ("fiber_velocity", 5e-5)]:
        torch.testing.assert_close(getattr(fused, field), getattr(eager, field), rtol=0, atol=atol)  # N, m, m/s
    redone.clear()
    # One muscle: unrolled windows, compiled ahead of time on CPU; after a
    # step solved again a window starts there, and the inputs are held a
    # window past the trial's end (300 steps are not whole windows).
    one = aflc_gym.simulate("millard", lmt[:, 0], act[:, 0], dt=DT, params=soleus, backend="compile")
    assert redone and 300 % compiled.ONE_WINDOW
    assert one.force.shape == (300,)
    # Each output in storage of its own: saving one saves it alone.
    assert all(
        getattr(one, f).untyped_storage().nbytes() == 300 * 4 for f in ("force", "fiber_length", "tendon_length")
    )
    torch.testing.assert_close(
        one.force,
        aflc_gym.simulate("millard", lmt[:, 0], act[:, 0], dt=DT, params=soleus).force,
        rtol=0,
        atol=5e-5 * soleus.max_isometric_force,
    )
    with pytest.raises(ValueError, match="does not differentiate"):
        aflc_gym.simulate(
            "aflc1", lmt, act, dt=DT, params=soleus, backend="compile", gamma=torch.tensor(0.1, requires_grad=True)
        )


@pytest.mark.slow  # compiles
def test_compiled_backend_runs_the_rigid_tendon(soleus):
    """The rigid tendon reads no curve before its first compiled step (no
    solve at rest), and reads the MT velocity, which no elastic model is
    given: compiled, it matches eager. (Until this test, compiling it
    failed: its tables were first resolved inside the scan.)"""
    lmt, act = (x.float() for x in _abrupt_trial(soleus, n=8, steps=200))
    fused = aflc_gym.simulate("millard-rigid", lmt, act, dt=DT, backend="compile")
    eager = aflc_gym.simulate("millard-rigid", lmt, act, dt=DT)
    assert float(eager.fiber_velocity.abs().max()) > 0.01  # m/s: the MT velocity reached the step
    for field in ("force", "fiber_length", "fiber_velocity"):
        torch.testing.assert_close(
            getattr(fused, field), getattr(eager, field), rtol=1e-5, atol=1e-6 * soleus.max_isometric_force
        )


@pytest.mark.slow  # compiles
@pytest.mark.xdist_group("one-muscle-compile")  # one worker compiles the one-muscle package, the others load it
def test_compiled_backend_matches_eager_where_many_muscles_are_solved_again(soleus):
    """Sixteen soleus muscles on the abrupt trial, several solved again at
    different steps, and one of them alone: every entry within the force
    balance of eager. (Until this test, the steps scanned on from a step
    solved again were written to a copy and lost: up to 0.8 f_o off.)"""
    lmt, act = (x.float() for x in _abrupt_trial(soleus, n=16, steps=300))
    fused = aflc_gym.simulate("millard", lmt, act, dt=DT, backend="compile")
    eager = aflc_gym.simulate("millard", lmt, act, dt=DT)
    torch.testing.assert_close(fused.force, eager.force, rtol=0, atol=5e-5 * soleus.max_isometric_force)
    torch.testing.assert_close(fused.fiber_length, eager.fiber_length, rtol=0, atol=1e-7)
    one = aflc_gym.simulate("millard", lmt[:, 11], act[:, 11], dt=DT, backend="compile")  # it was 0.8 f_o off alone too
    torch.testing.assert_close(one.force, eager.force[:, 11], rtol=0, atol=5e-5 * soleus.max_isometric_force)


@pytest.mark.slow  # compiles
def test_compiled_backend_solves_again_only_the_muscle_that_needs_it(soleus, monkeypatch):
    """In a batch where one muscle ends steps unconverged, that muscle alone
    is solved again, at each such step, and scans on; the muscles beside it
    keep their first pass, bit for bit what they give without it."""
    lmt, act = (x.float()[:, 5:6] for x in _abrupt_trial(soleus, n=16, steps=300))  # muscle 5: two such steps
    calm = torch.full((300, 2), float(soleus.reference_mt_length()), dtype=torch.float32), torch.full((300, 2), 0.3)
    from aflc_gym import compiled

    redone = []
    solve = compiled.muscle_step
    monkeypatch.setattr(compiled, "muscle_step", lambda *a: redone.append(a[1].shape[0]) or solve(*a))
    both = aflc_gym.simulate(
        "millard", torch.cat([lmt, calm[0]], 1), torch.cat([act, calm[1]], 1), dt=DT, backend="compile"
    )
    assert len(redone) > 1 and set(redone) == {1}, redone  # several steps, each of the one muscle
    redone.clear()
    alone = aflc_gym.simulate("millard", *calm, dt=DT, backend="compile")
    assert not redone
    for field in ("force", "fiber_length", "fiber_velocity", "pennation_angle", "tendon_length"):
        assert torch.equal(getattr(both, field)[:, 1:], getattr(alone, field)), field
    eager = aflc_gym.simulate("millard", lmt, act, dt=DT)
    torch.testing.assert_close(both.force[:, :1], eager.force, rtol=0, atol=5e-5 * soleus.max_isometric_force)


@pytest.mark.slow  # compiles
@pytest.mark.xdist_group("one-muscle-compile")  # one worker compiles the one-muscle package, the others load it
def test_out_is_written_in_place_bit_for_bit(soleus, monkeypatch):
    """simulate(out=) writes the result into the Trajectory given, in its
    own memory, and returns it: bit for bit the result without it, for
    each backend, a batch and one muscle. A batch compiled into ``out``
    scans windows of time (here 7 steps, crossing the steps solved again:
    each entry's first unconverged step is counted across windows)."""
    from aflc_gym import compiled

    monkeypatch.setattr(compiled, "WINDOW_BYTES", 16 * 4 * 7)
    lmt, act = (x.float() for x in _abrupt_trial(soleus, n=16, steps=300))
    redone = []
    solve = compiled.muscle_step
    monkeypatch.setattr(compiled, "muscle_step", lambda *a: redone.append(a[1].shape[0]) or solve(*a))
    for backend in ("compile", "eager"):
        for trial in ((lmt, act), (lmt[:, 11], act[:, 11])):  # muscle 11 alone is solved again too
            want = aflc_gym.simulate("millard", *trial, dt=DT, backend=backend)
            out = aflc_gym.Trajectory(*(torch.full_like(x, math.nan) for x in want))
            where = [x.data_ptr() for x in out]
            redone.clear()
            got = aflc_gym.simulate("millard", *trial, dt=DT, backend=backend, out=out)
            assert got is out and [x.data_ptr() for x in got] == where
            assert redone or backend == "eager"
            for field in aflc_gym.Trajectory._fields:
                assert torch.equal(getattr(got, field), getattr(want, field)), (backend, trial[0].shape, field)


def test_out_carries_gradients_and_refuses_what_it_cannot_hold(soleus):
    lmt, act = _abrupt_trial(soleus, n=3, steps=60)
    gamma = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
    want = aflc_gym.simulate("aflc1", lmt, act, dt=DT, gamma=gamma)
    out = aflc_gym.Trajectory(*(torch.zeros_like(x) for x in want))
    got = aflc_gym.simulate("aflc1", lmt, act, dt=DT, gamma=gamma, out=out)
    (g_out,) = torch.autograd.grad(got.force.sum(), gamma)
    (g_new,) = torch.autograd.grad(want.force.sum(), gamma)
    assert g_out == g_new != 0

    fresh = aflc_gym.simulate("millard", lmt, act, dt=DT)
    for bad, match in [
        (fresh._replace(force=fresh.force[:, :2]), r"out.force must be a torch.float64 tensor of shape \(60, 3\)"),
        (fresh._replace(tendon_length=fresh.tendon_length.float()), "out.tendon_length must be a torch.float64"),
        (fresh._replace(time=fresh.time[:59]), r"out.time .* shape \(60,\)"),
        (fresh._replace(fiber_length=fresh.fiber_length.t().contiguous().t()), "out.fiber_length must be contiguous"),
        (fresh._replace(fiber_velocity=fresh.force), "out.fiber_velocity shares memory"),
        (fresh._replace(activation=act), "out.activation shares memory"),
    ]:
        with pytest.raises(ValueError, match=match):
            aflc_gym.simulate("millard", lmt, act, dt=DT, out=bad)
    with pytest.raises(TypeError, match="out must be a Trajectory"):
        aflc_gym.simulate("millard", lmt, act, dt=DT, out=tuple(fresh))


def test_bracketed_steps_have_exact_gradients(soleus, monkeypatch):
    """Gradients through the steps that needed the bracketed solve match
    finite differences (the implicit-function derivative), step by step
    (the windowed solve's are tested in test_solver). With Newton capped at
    its fixed iterations, many steps of this trial go to the bracket."""
    monkeypatch.setattr(simulation, "windowed", lambda n: False)
    monkeypatch.setattr(models, "MAX_NEWTON_ITERATIONS", models.NEWTON_ITERATIONS)
    bracketed = []
    solve = models._bracketed
    monkeypatch.setattr(models, "_bracketed", lambda *a: bracketed.append(1) or solve(*a))
    lmt, act = _abrupt_trial(soleus, n=8, steps=120)
    gamma = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
    loss = lambda g: aflc_gym.simulate("aflc1", lmt, act, dt=DT, params=soleus, gamma=g).force.sum()  # noqa: E731
    (grad,) = torch.autograd.grad(loss(gamma), gamma)
    h = 1e-6
    with torch.no_grad():
        fd = (loss(gamma + h) - loss(gamma - h)) / (2 * h)
    assert bracketed, "the trial should need the bracketed solve"
    assert torch.isclose(grad, fd, rtol=1e-5), (float(grad), float(fd))


@pytest.mark.parametrize(
    "model,coeffs", [("aflc1", {"gamma": 0.0}), ("aflc2", {"gamma": 0.0, "slack_shift_ratio": 0.7})]
)
def test_aflc_with_zero_coupling_is_millard(model, coeffs, soleus, random_trials):
    lmt, act = random_trials
    ref = aflc_gym.simulate("millard", lmt, act, dt=DT, params=soleus)
    got = aflc_gym.simulate(model, lmt, act, dt=DT, params=soleus, **coeffs)
    assert torch.equal(ref.force, got.force)


def _coupled_active_curve(model, a, x, **coeffs):
    mdl = get_model(model)
    m = muscle_tensors(aflc_gym.MuscleParams.cat_soleus(), mdl, torch.float64, "cpu")
    coeffs = {k: torch.tensor(v, dtype=torch.float64) for k, v in coeffs.items()}
    active, _ = models.active_force(x, torch.tensor(a, dtype=torch.float64), m, mdl, coeffs)
    return active / a, m.curves.active_force_length


@pytest.mark.parametrize("model", ["aflc1", "aflc2"])
@pytest.mark.parametrize("a", [0.05, 0.3, 0.7])
def test_aflc_curves_peak_at_shifted_optimum(model, a):
    gamma = 0.15
    x = torch.linspace(0.3, 2.0, 170001, dtype=torch.float64)
    f, _ = _coupled_active_curve(model, a, x, gamma=gamma, **({"slack_shift_ratio": 0.5} if model == "aflc2" else {}))
    assert x[f.argmax()].item() == pytest.approx(1 + gamma * (1 - a), abs=2e-4)
    assert f.max().item() == pytest.approx(1.0, abs=1e-9)


def test_aflc2_keeps_max_length_and_moves_slack_less():
    gamma, ratio, a = 0.2, 0.5, 0.2
    x = torch.linspace(0.3, 2.0, 170001, dtype=torch.float64)
    f, curve = _coupled_active_curve("aflc2", a, x, gamma=gamma, slack_shift_ratio=ratio)
    f1, _ = _coupled_active_curve("aflc2", 1.0, x, gamma=gamma, slack_shift_ratio=ratio)
    active = x[f > 1e-12]
    active_full = x[f1 > 1e-12]
    # Maximum active length fixed; slack length moves by ratio × the optimum's shift.
    assert active[-1].item() == pytest.approx(active_full[-1].item(), abs=1e-4)
    slack_shift = active[0].item() - active_full[0].item()
    optimum_shift = x[f.argmax()].item() - x[f1.argmax()].item()
    assert slack_shift == pytest.approx(ratio * gamma * (1 - a), abs=2e-4)
    assert 0 < slack_shift < optimum_shift
    # AFLC 1 at the same activation moves the maximum length instead.
    g, _ = _coupled_active_curve("aflc1", a, x, gamma=gamma)
    assert x[g > 1e-12][-1].item() > active[-1].item() + 0.1


@pytest.mark.parametrize("model", list(MODELS))
def test_batch_of_different_muscles_equals_single_calls(model):
    rng = np.random.default_rng(5)
    n = 3
    params = aflc_gym.MuscleParams(
        max_isometric_force=torch.tensor([10.0, 22.0, 300.0], dtype=torch.float64),
        optimal_fiber_length=torch.tensor([0.03, 0.038, 0.1], dtype=torch.float64),
        tendon_slack_length=torch.tensor([0.02, 0.027, 0.25], dtype=torch.float64),
        pennation_angle=torch.tensor([0.0, 0.12, 0.4], dtype=torch.float64),
        max_contraction_velocity=torch.tensor([10.0, 4.65, 8.0], dtype=torch.float64),
    )
    from aflc_gym.trials import random_trial

    cols = [
        random_trial(
            rng,
            301,
            DT,
            float(
                params.optimal_fiber_length[i] * math.cos(params.pennation_angle[i])
                + 1.03 * params.tendon_slack_length[i]
            ),
            0.003,
        )
        for i in range(n)
    ]
    lmt, act = np.stack([c[0] for c in cols], 1), np.stack([c[1] for c in cols], 1)
    coeffs = {"gamma": torch.tensor([0.1, 0.15, 0.3], dtype=torch.float64)} if model.startswith("aflc") else {}
    if model == "millard-equilibrium":
        act = np.maximum(act, 0.05)
    batch = aflc_gym.simulate(model, lmt, act, dt=DT, params=params, **coeffs)
    for i in range(n):
        one = params.replace(
            **{
                f: getattr(params, f)[i].item()
                for f in [
                    "max_isometric_force",
                    "optimal_fiber_length",
                    "tendon_slack_length",
                    "pennation_angle",
                    "max_contraction_velocity",
                ]
            }
        )
        single = aflc_gym.simulate(
            model, lmt[:, i], act[:, i], dt=DT, params=one, **{k: v[i].item() for k, v in coeffs.items()}
        )
        # Each muscle's steps are solved alone, to the window's tolerance (1e-7 f_o).
        torch.testing.assert_close(batch.force[:, i], single.force, rtol=0, atol=1e-5)


@pytest.mark.parametrize("model", ["millard", "aflc2"])
def test_static_equilibrium_narrowed_to_the_open_entries_is_the_same(model, soleus, monkeypatch):
    # Entries near a flat residual (no activation, a short muscle) take the
    # most rounds: once most are solved, the root finder iterates the rest
    # alone. Each entry's rounds are its own, so every root is the same, bit
    # for bit, as when the whole batch iterates to the end.
    g = torch.Generator().manual_seed(3)
    shape = (8, 512)
    length = 0.3 + 1.5 * torch.rand(shape, generator=g, dtype=torch.float64)
    lmt = soleus.tendon_slack_length + soleus.optimal_fiber_length * length
    act = torch.rand(shape, generator=g, dtype=torch.float64) ** 2
    act[:, :64] = 0.0
    mdl = get_model(model)
    m = muscle_tensors(soleus, mdl, torch.float64, "cpu")
    coeffs = coupling_coefficients(model, None, torch.float64, "cpu")
    narrowed = []
    subset = models._Step.subset
    monkeypatch.setattr(models._Step, "subset", lambda self, pick: narrowed.append(1) or subset(self, pick))
    with torch.no_grad():
        fast = static_equilibrium(lmt, act, m, mdl, coeffs)
        assert narrowed, "the batch was never narrowed"
        monkeypatch.setattr(models, "NARROW_MIN", lmt.numel() + 1)
        whole = static_equilibrium(lmt, act, m, mdl, coeffs)
    assert torch.equal(fast.fiber_length, whole.fiber_length)


@pytest.mark.parametrize("model", list(MODELS))
def test_float32_agrees_with_float64(model, soleus, random_trials):
    lmt, act = (torch.tensor(x) for x in random_trials)
    f64 = aflc_gym.simulate(model, lmt, act, dt=DT, params=soleus)
    f32 = aflc_gym.simulate(model, lmt.float(), act.float(), dt=DT, params=soleus)
    assert f32.force.dtype == torch.float32
    err = (f32.force.double() - f64.force).abs().max().item() / soleus.max_isometric_force
    assert err < 1e-4, f"float32 differs by {err:.2e} f_o"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("model", list(MODELS))
def test_cuda_agrees_with_cpu(model, soleus, random_trials):
    lmt, act = (torch.tensor(x) for x in random_trials)
    cpu = aflc_gym.simulate(model, lmt, act, dt=DT, params=soleus)
    gpu = aflc_gym.simulate(model, lmt.cuda(), act.cuda(), dt=DT, params=soleus)
    assert gpu.force.is_cuda
    torch.testing.assert_close(gpu.force.cpu(), cpu.force, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("steps", [1, 2, 7])
def test_mt_velocity_is_torch_gradient_from_rest(steps):
    lmt = (0.06 + 0.01 * torch.rand(steps, 3, dtype=torch.float64)).requires_grad_()
    velocity = simulation._mt_velocity(lmt, DT)
    expected = torch.gradient(lmt, spacing=DT, dim=0)[0] if steps > 1 else torch.zeros_like(lmt)
    expected = torch.cat([torch.zeros_like(lmt[:1]), expected[1:]])
    assert velocity.shape == lmt.shape
    assert torch.allclose(velocity, expected, rtol=1e-12, atol=0)
    if steps > 1:  # the rigid tendon's force depends on it: it must carry gradients to lmt
        (grad,) = torch.autograd.grad(velocity[-1].sum(), lmt)
        assert torch.equal(grad[-1], torch.full((3,), 1 / DT, dtype=torch.float64))


def test_gradients_reach_parameters_coefficients_and_inputs(soleus, random_trials):
    lmt = torch.tensor(random_trials[0][:200, 0], requires_grad=True)
    act = torch.tensor(random_trials[1][:200, 0], requires_grad=True)
    lopt = torch.tensor([0.038], dtype=torch.float64, requires_grad=True)
    fo = torch.tensor([22.0], dtype=torch.float64, requires_grad=True)
    gamma = torch.tensor(0.15, dtype=torch.float64, requires_grad=True)
    params = soleus.replace(optimal_fiber_length=lopt, max_isometric_force=fo)
    out = aflc_gym.simulate("aflc1", lmt, act, dt=DT, params=params, gamma=gamma)
    out.force.sum().backward()
    for name, t in [
        ("lmt", lmt),
        ("activation", act),
        ("optimal_fiber_length", lopt),
        ("max_isometric_force", fo),
        ("gamma", gamma),
    ]:
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0, name

    # The gradient in gamma agrees with a central finite difference.
    def total(g):
        with torch.no_grad():
            return (
                aflc_gym.simulate("aflc1", lmt.detach(), act.detach(), dt=DT, params=soleus, gamma=g).force.sum().item()
            )

    fd = (total(0.15 + 1e-6) - total(0.15 - 1e-6)) / 2e-6
    gamma.grad = None
    aflc_gym.simulate("aflc1", lmt.detach(), act.detach(), dt=DT, params=soleus, gamma=gamma).force.sum().backward()
    assert gamma.grad.item() == pytest.approx(fd, rel=1e-4)


@pytest.mark.parametrize("model", list(MODELS))
def test_coupling_slopes_match_autograd(model):
    """Newton's Jacobian uses each coupling's analytic slopes of where f_L is read and what scales it."""
    mdl = get_model(model)
    m = muscle_tensors(aflc_gym.MuscleParams.cat_soleus(), mdl, torch.float64, "cpu")
    coeffs = coupling_coefficients(model, None, torch.float64, "cpu")
    x = torch.linspace(0.5, 1.75, 301, dtype=torch.float64, requires_grad=True)
    for a in (0.05, 0.4, 1.0):
        value, slope = models.active_force(x, torch.tensor(a, dtype=torch.float64), m, mdl, coeffs)
        (grad,) = torch.autograd.grad(value.sum(), x)
        torch.testing.assert_close(slope, grad, atol=1e-9, rtol=1e-9)


def test_hatze_coupling_moves_the_optimum_right_at_low_calcium():
    mdl = get_model("hatze")
    m = muscle_tensors(aflc_gym.MuscleParams.cat_soleus(), mdl, torch.float64, "cpu")
    coeffs = coupling_coefficients("hatze", None, torch.float64, "cpu")
    x = torch.linspace(0.5, 1.75, 12501, dtype=torch.float64)
    peaks = [
        x[models.active_force(x, torch.tensor(g, dtype=torch.float64), m, mdl, coeffs)[0].argmax()].item()
        for g in (0.05, 0.15, 1.0)
    ]
    assert peaks[0] > peaks[1] > peaks[2] >= 1.0


def test_stiff_relaxed_stretch_is_stable_at_large_steps(soleus):
    """Relaxed (a = 0.01) and stretched to 1.45 l_opt: the fiber-length
    eigenvalue is thousands per second, yet 1 ms and 10 ms steps neither ring
    nor drift from a 0.1 ms reference."""
    fine_dt, T = 1e-4, 0.6
    t = np.arange(round(T / fine_dt) + 1) * fine_dt
    stretch = soleus.optimal_fiber_length * 0.45 * np.cos(soleus.pennation_angle)
    lmt = soleus.reference_mt_length() + stretch * np.clip(t / 0.2, 0, 1) ** 2 * (3 - 2 * np.clip(t / 0.2, 0, 1))
    ref = aflc_gym.simulate("millard", lmt, np.full_like(t, 0.01), dt=fine_dt, params=soleus).force.numpy()
    for dt in (1e-3, 1e-2):
        k = round(dt / fine_dt)
        f = aflc_gym.simulate("millard", lmt[::k], np.full(len(t[::k]), 0.01), dt=dt, params=soleus).force.numpy()
        hold = f[t[::k] > 0.25]
        # Ringing would make the path much longer than the net change.
        excess = np.abs(np.diff(hold)).sum() - abs(hold[-1] - hold[0])
        assert excess < 1e-6 * soleus.max_isometric_force, f"dt={dt}: force rings after the stretch"
        assert np.abs(f - ref[::k]).max() < 0.01 * soleus.max_isometric_force


@pytest.mark.parametrize("grouped", [False, True])
def test_calcium_coupling_is_hatzes_active_state_with_its_slope(grouped):
    """The coupling's hoisted form (γ^ν once per step, sums of w u and w u²)
    against Hatze's q = Σ w (q₀ + (ρ γ)^ν) / (1 + (ρ γ)^ν) written out, for
    muscles with their own ν, and dq/dl̃ against central differences."""
    gen = torch.Generator().manual_seed(3)
    n, groups = 6, 4
    f64 = dict(dtype=torch.float64)
    length = 0.5 + 1.3 * torch.rand(n, generator=gen, **f64)
    shape = (n, groups) if grouped else (n,)
    calcium = torch.rand(shape, generator=gen, **f64)
    recruitment = torch.rand(shape, generator=gen, **f64) / groups
    coeffs = {"q0": 0.005, "nu": torch.tensor([1.5, 2.0, 3.0, 3.5, 4.0, 5.0], **f64), "k": 2.9, "c_eta": 7.22}

    def direct(norm):
        rho = coeffs["c_eta"] * (coeffs["k"] - 1.0) * norm / (coeffs["k"] - norm)
        lift = (lambda t: t[:, None]) if grouped else (lambda t: t)
        x = (lift(rho) * calcium) ** lift(coeffs["nu"])
        q = recruitment * (coeffs["q0"] + x) / (1.0 + x)
        return q.sum(-1) if grouped else q

    coupling = get_model("hatze").coupling
    _, _, q, dq = coupling.fn(length, calcium, None, recruitment=recruitment, **coeffs)
    torch.testing.assert_close(q, direct(length), rtol=1e-12, atol=1e-15)
    h = 1e-6
    torch.testing.assert_close(dq, (direct(length + h) - direct(length - h)) / (2 * h), rtol=1e-6, atol=1e-9)
