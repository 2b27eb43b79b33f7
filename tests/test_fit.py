"""Real-data loader, static equilibrium, and parameter identification (issue 8)."""

import dataclasses

import numpy as np
import pytest
import torch

import aflc_gym
from aflc_gym import fit as F
from aflc_gym import realdata
from aflc_gym.models import get_model

P = aflc_gym.MuscleParams.cat_soleus()
L0 = P.reference_mt_length()


# -- the digitized real data ------------------------------------------------------


def test_every_shipped_real_file_loads_and_is_cited():
    files = sorted(realdata.real_data_dir().glob("*.csv"))
    assert len(files) == len(realdata.SOURCES) == 16
    recordings = {"dataHerzogLeonard2002Figure7B"}  # sampled, not digitized
    for path in files:
        assert path.stem in realdata.SOURCES
        if path.stem in recordings:
            t, columns = realdata.load_recording(path.stem)
            assert t.ndim == 1 and len(t) > 1000 and all(c.shape == t.shape for c in columns.values())
            continue
        series = realdata.load_digitized(path)
        assert series and all(a.ndim == 2 and a.shape[1] == 2 and len(a) > 0 for a in series.values())
    rw = realdata.load_digitized("RackWestbury1969_Figure8")
    assert {"d03", "d05", "d10", "d35", "d60"} <= set(rw)


@pytest.mark.parametrize(
    "text,match",
    [
        ("1,2\n", r"line 1: data before the first 'x,NAME' header"),
        ("x,a\n1,2\n1,two\n", r"line 3: '1,two' is not two numbers"),
        ("x,a\n1,2,3\n", r"line 2: expected two comma-separated cells, got 3"),
        ("x,a\n1,2\nx,a\n3,4\n", r"line 3: series 'a' appears twice"),
        ("x,a\n1,nan\n", r"line 2: '1,nan' is not finite"),
        ("x,a\n\nx,b\n1,2\n", r"series 'a' has no rows"),
        ("", r"no series"),
    ],
)
def test_malformed_digitized_files_name_file_and_line(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(realdata.DigitizedDataError, match=match) as info:
        realdata.load_digitized(path)
    assert "bad.csv" in str(info.value)


# -- static equilibrium ----------------------------------------------------------


@pytest.mark.parametrize("model", ["millard", "millard-rigid", "aflc1", "aflc2"])
def test_equilibrium_is_the_first_sample_of_simulate(model):
    lmt = L0 + np.array([-0.006, 0.0, 0.004])
    act = np.array([0.2, 0.6, 1.0])
    eq = aflc_gym.equilibrium(model, lmt, act)
    sim = aflc_gym.simulate(model, np.tile(lmt, (3, 1)), np.tile(act, (3, 1)), dt=1e-3)
    for name in ("force", "fiber_length", "pennation_angle", "tendon_length"):
        torch.testing.assert_close(getattr(eq, name), getattr(sim, name)[0])


def test_equilibrium_balances_fiber_and_tendon_and_does_not_depend_on_its_batch():
    # From a slack tendon to a long muscle, passive to tetanic: entries that
    # converge early must stay put while the rest of the batch iterates.
    lmt = np.linspace(P.tendon_slack_length + 0.4 * P.optimal_fiber_length, L0 + 0.02, 61)
    act = np.array([0.0, 0.01, 0.3, 1.0])
    params = P.replace(minimum_activation=0.0)
    eq = aflc_gym.equilibrium("millard", lmt[:, None], act, params=params)
    curves = get_model("millard").curves_in_use(params)
    norm = eq.fiber_length / P.optimal_fiber_length
    act_t = torch.as_tensor(act, dtype=torch.float64)
    fiber = (
        act_t * curves.active_force_length.exact(norm)[0] + curves.passive_force_length.exact(norm)[0]
    ) * torch.cos(eq.pennation_angle)
    tendon = curves.tendon_force_length.exact(eq.tendon_length / P.tendon_slack_length)[0]
    # A slack tendon holds no force; the fiber then sits at its minimum length.
    taut = tendon > 1e-9
    assert bool(taut.any()) and bool((~taut).any())
    torch.testing.assert_close(torch.where(taut, fiber, tendon), tendon, atol=1e-9, rtol=0)
    torch.testing.assert_close(eq.force, P.max_isometric_force * tendon, atol=1e-9, rtol=0)
    for j in (0, 17, 40, 60):
        alone = aflc_gym.equilibrium("millard", lmt[j], act, params=params)
        torch.testing.assert_close(alone.fiber_length, eq.fiber_length[j], atol=1e-12, rtol=0)


def test_equilibrium_broadcasts_and_refuses_bad_input():
    eq = aflc_gym.equilibrium(
        "aflc1",
        L0 + np.linspace(-0.005, 0.005, 7)[:, None],
        np.array([0.1, 0.5, 1.0]),
        gamma=torch.tensor([0.0, 0.2, 0.4]),
    )
    assert eq.force.shape == (7, 3)
    assert aflc_gym.equilibrium("millard", L0, 0.5).force.shape == ()
    with pytest.raises(ValueError, match="activation must be in"):
        aflc_gym.equilibrium("millard", L0, 1.5)
    with pytest.raises(ValueError, match="do not broadcast"):
        aflc_gym.equilibrium("millard", np.full(4, L0), np.full(3, 0.5))


# -- fit ---------------------------------------------------------------------------


def _static_trials(gamma=0.4, fo=30.0, levels=(0.2, 0.5, 0.9)):
    lmt = np.linspace(L0 - 0.01, L0 + 0.012, 12)
    truth = P.replace(max_isometric_force=fo)
    return [
        F.Trial(
            lmt,
            aflc_gym.equilibrium("aflc1", lmt, a, params=truth, gamma=gamma).force.numpy(),
            group=f"g{i}",
            name=f"a={a}",
        )
        for i, a in enumerate(levels)
    ]


def test_fit_recovers_gamma_force_and_activations_from_a_distant_start():
    trials = _static_trials()
    res = F.fit("aflc1", trials, {"gamma": (0, 3, 0.02), "activation": (0, 1, 0.8), "max_isometric_force": (5, 80, 10)})
    # Noise-free data from the same model: recovered to 1e-6 relative.
    assert res.values["gamma"] == pytest.approx(0.4, rel=1e-6)
    assert res.values["max_isometric_force"] == pytest.approx(30.0, rel=1e-6)
    assert [res.values["activation"][g] for g in ("g0", "g1", "g2")] == pytest.approx([0.2, 0.5, 0.9], rel=1e-6)
    assert res.rmse < 1e-6 and res.on_bound == []
    assert res.params.max_isometric_force == pytest.approx(30.0) and res.coefficients["gamma"] == pytest.approx(0.4)
    assert "| gamma |" in res.table()


def test_fit_standard_errors_follow_the_noise():
    rng = np.random.default_rng(1)
    trials = _static_trials()
    for t in trials:
        t.force = t.force + rng.normal(0, 0.05, len(t.force))
    res = F.fit("aflc1", trials, {"gamma": (0, 3), "activation": (0, 1), "max_isometric_force": (5, 80)})
    se = res.standard_errors["gamma"]
    assert 0 < se < 0.2 and abs(res.values["gamma"] - 0.4) < 4 * se
    assert res.rmse == pytest.approx(0.05, rel=0.4)


def test_each_restart_converges_on_its_own_path():
    """A restart leaves the batch when it stalls; the given start (restart 0)
    ends where it ends alone, and the best of a batch is its least cost."""
    rng = np.random.default_rng(3)
    trials = [dataclasses.replace(t, force=t.force + rng.normal(0, 0.05, len(t.force))) for t in _static_trials()]
    free = {"gamma": (0, 3, 0.02), "activation": (0, 1, 0.8), "max_isometric_force": (5, 80, 10)}
    alone = F.fit("aflc1", trials, free, restarts=1)
    batch = F.fit("aflc1", trials, free, restarts=6)
    assert alone.converged and batch.converged
    assert batch.cost_per_restart[0] == pytest.approx(alone.cost_per_restart[0], rel=1e-12)
    assert 0.5 * batch.rmse**2 * sum(len(t.force) for t in trials) == pytest.approx(
        batch.cost_per_restart.min(), rel=1e-9
    )


def test_fit_reports_a_quantity_that_ends_on_a_bound():
    trials = _static_trials(gamma=0.4)
    res = F.fit("aflc1", trials, {"gamma": (0, 0.2), "activation": (0, 1), "max_isometric_force": (5, 80)}, restarts=4)
    assert res.values["gamma"] == pytest.approx(0.2)
    assert "gamma" in res.on_bound and np.isnan(res.standard_errors["gamma"])
    assert "| gamma | 0.2 | nan | yes |" in res.table()


def test_fit_gradient_from_the_jacobian_agrees_with_autograd_and_finite_differences():
    """The fit's gradient is Jᵀr, J by small central differences: the
    gradient autograd gives through the model, and large-step differences of the cost."""
    trials = _static_trials()
    slots = F._slots(
        "aflc1", {"gamma": (0, 3), "activation": (0, 1), "max_isometric_force": (5, 80)}, F._groups(trials), P
    )
    problem = F._Problem("aflc1", trials, slots, P, {})
    x = torch.tensor([[0.3, 0.25, 0.45, 0.8, 25.0], [0.5, 0.1, 0.6, 0.95, 35.0]], dtype=torch.float64)
    J = problem.jacobian(x)
    r = problem.residual(x).detach()
    g = torch.einsum("rnp,rn->rp", J, r)
    z = x.clone().requires_grad_()
    (through_model,) = torch.autograd.grad(0.5 * (problem.residual(z) ** 2).sum(), z)
    torch.testing.assert_close(g, through_model, rtol=1e-5, atol=1e-6)
    # A few independent large-step central differences of the cost.
    cost = lambda z: 0.5 * (problem.residual(z) ** 2).sum(1)  # noqa: E731
    for j, h in enumerate([1e-4, 1e-5, 1e-5, 1e-5, 1e-3]):
        e = torch.zeros_like(x)
        e[:, j] = h
        fd = (cost(x + e) - cost(x - e)) / (2 * h)
        torch.testing.assert_close(g[:, j], fd, rtol=1e-5, atol=1e-7)


def test_active_tension_trials_subtract_each_rows_own_passive_force():
    """The passive forces that active-only trials subtract are solved in the
    forces' own call, once per distinct column: each row still gets the
    total minus the passive force of its own quantities, also with the
    minimum activation free (the passive force lifts it to 0)."""
    lmt = np.linspace(L0 - 0.004, L0 + 0.004, 5)
    trials = [F.Trial(lmt, np.zeros(5), activation=np.full(5, a), active_only=True, name=f"a={a}") for a in (0.3, 0.7)]
    free = {"gamma": (0, 1), "minimum_activation": (0, 0.5), "max_isometric_force": (5, 80)}
    problem = F._Problem("aflc1", trials, F._slots("aflc1", free, F._groups(trials), P), P, {})
    x = torch.tensor([[0.2, 0.01, 20.0], [0.2, 0.4, 20.0], [0.6, 0.01, 30.0]], dtype=torch.float64)
    got = problem.forces(x)
    for row, (gamma, minimum, fo) in zip(got, x.tolist()):
        q = P.replace(minimum_activation=minimum, max_isometric_force=fo)
        want = [
            aflc_gym.equilibrium("aflc1", lmt, t.activation, params=q, gamma=gamma).force
            - F.passive_force("aflc1", torch.as_tensor(lmt), q, gamma=gamma)
            for t in trials
        ]
        torch.testing.assert_close(row, torch.cat(want), rtol=0, atol=1e-12)


def test_fit_time_series_with_an_offset_and_a_curve_parameter():
    t = np.arange(81) * 1e-3
    lmt = L0 + 0.006 * np.sin(2 * np.pi * 6 * t)
    curved = P.replace(tendon_force_length=dataclasses.replace(P.tendon_force_length, strain_at_one_norm_force=0.06))
    f = aflc_gym.simulate("millard", lmt + 0.002, np.full(len(t), 0.5), dt=1e-3, params=curved).force.numpy()
    res = F.fit(
        "millard",
        [F.Trial(lmt, f, activation=0.5, dt=1e-3)],
        {"length_offset": (-0.005, 0.005, 0.0), "tendon_force_length.strain_at_one_norm_force": (0.04, 0.1, 0.049)},
        restarts=1,
    )
    assert res.values["length_offset"] == pytest.approx(0.002, abs=1e-6)
    assert res.values["tendon_force_length.strain_at_one_norm_force"] == pytest.approx(0.06, rel=1e-4)
    assert res.params.tendon_force_length.strain_at_one_norm_force == pytest.approx(0.06, rel=1e-4)


@pytest.mark.parametrize("tendon", ["elastic", "rigid"])
def test_fit_recovers_vexat_quantities_from_static_and_simulated_data(tendon):
    """VEXAT through the same fit: f_o, a length offset and the activations from its own
    active tension at rest, and its crossbridges from a simulated trial."""
    from aflc_gym import vexat

    model = {"elastic": "vexat", "rigid": "vexat-rigid"}[tendon]
    true = vexat.VexatParams.cat_soleus(tendon, max_isometric_force=30.0)
    lmt = true.reference_mt_length() + np.linspace(-0.006, 0.006, 7)
    trials = []
    for a in (0.3, 1.0):
        path = torch.tensor(lmt + 0.002)
        total, passive = (vexat.equilibrium(path, torch.full_like(path, v), true, tendon)[1] for v in (a, 0.0))
        trials.append(F.Trial(lmt, (total.tendon_force - passive.tendon_force).numpy(), group=a, active_only=True))
    free = {"activation": (0, 1), "length_offset": (-0.01, 0.01, 0.0), "max_isometric_force": (5, 100, 22)}
    res = F.fit(model, trials, free, restarts=1)
    assert isinstance(res.params, vexat.VexatParams) and res.rmse < 1e-9
    assert res.values["max_isometric_force"] == pytest.approx(30.0, rel=1e-6)
    assert res.values["length_offset"] == pytest.approx(0.002, abs=1e-8)

    t = np.arange(201) * 1e-3
    path = true.reference_mt_length() + 0.0008 * np.sin(2 * np.pi * 35 * t) * np.clip(t / 0.05, 0, 1)
    stiff = vexat.VexatParams.cat_soleus(tendon, crossbridge_stiffness=60.0, crossbridge_damping=0.5)
    act = torch.full((201,), 0.5, dtype=torch.float64)
    force = vexat.simulate(torch.tensor(path), act, dt=1e-3, params=stiff, tendon=tendon)
    free = {"crossbridge_stiffness": (20, 100), "crossbridge_damping": (0.1, 1.0)}
    res = F.fit(model, [F.Trial(path, force.force.numpy(), activation=0.5, dt=1e-3)], free, restarts=1)
    assert res.values["crossbridge_stiffness"] == pytest.approx(60.0, rel=1e-5)
    assert res.values["crossbridge_damping"] == pytest.approx(0.5, rel=1e-5)


def test_a_vexat_restart_its_solver_cannot_solve_drops_out_and_the_fit_goes_on():
    """A length offset of −5.5 cm: a restart there puts VEXAT's fibre near
    zero length, where its equilibrium does not converge. That restart has
    no prediction (its cost stays inf); the others fit. An offset that would
    make an MT length negative is refused before any work."""
    from aflc_gym import vexat

    true = vexat.VexatParams.cat_soleus(max_isometric_force=30.0)
    lmt = true.reference_mt_length() + np.linspace(-0.006, 0.006, 7)
    path = torch.tensor(lmt + 0.002)
    total, passive = (vexat.equilibrium(path, torch.full_like(path, v), true)[1] for v in (1.0, 0.0))
    trial = F.Trial(lmt, (total.tendon_force - passive.tendon_force).numpy(), activation=1.0, active_only=True)
    with pytest.raises(vexat.NotConverged, match="equilibrium did not converge"):
        vexat.equilibrium(path - 0.06, torch.ones_like(path), true)
    free = {"length_offset": (-0.07, 0.01, 0.0), "max_isometric_force": (5, 100, 22)}
    with pytest.raises(ValueError, match="lower bound -0.07 m makes the shortest MT length"):
        F.fit("vexat", [trial], free)
    free["length_offset"] = (-0.06, 0.01, -0.055)  # the first restart starts there
    res = F.fit("vexat", [trial], free, restarts=4)
    assert np.isinf(res.cost_per_restart[0]) and np.isfinite(res.cost_per_restart[1:]).all()
    assert res.values["max_isometric_force"] == pytest.approx(30.0, rel=1e-6)
    assert res.values["length_offset"] == pytest.approx(0.002, abs=1e-8)


def test_fit_refuses_what_vexat_does_not_have():
    trial = [F.Trial(np.full(3, 0.074), np.ones(3), activation=0.5)]
    with pytest.raises(ValueError, match="no curve parameter"):
        F.fit("vexat", trial, {"active_force_length.min_norm_active_fiber_length": (0.3, 0.6)})
    with pytest.raises(ValueError, match="unknown free quantity 'gamma'"):
        F.fit("vexat", trial, {"gamma": (0, 1)})
    with pytest.raises(TypeError, match="params of vexat must be a VexatParams"):
        F.fit("vexat", trial, {"max_isometric_force": (5, 50)}, params=P)
    with pytest.raises(ValueError, match="vexat takes activation= .*; not excitation"):
        dynamic = F.Trial(np.full(3, 0.074), np.ones(3), excitation=0.5, dt=1e-3)
        F.fit("vexat", [dynamic], {"max_isometric_force": (5, 50)})
    with pytest.raises(ValueError, match="valid models are .*vexat, vexat-rigid"):
        F.fit("vexatt", trial, {"max_isometric_force": (5, 50)})


@pytest.mark.parametrize(
    "free,match",
    [
        ({"f_o": (1, 2)}, "unknown free quantity 'f_o'"),
        ({"gamma": (2, 1)}, "need finite lower < upper"),
        ({"gamma": (0, 1, 5)}, r"start 5.0 is outside \[0.0, 1.0\]"),
        ({"activation": (0, 2)}, r"bounds must lie in \[0, 1\]"),
        ({"active_force_length.banana": (0, 1)}, "no curve parameter 'banana'"),
    ],
)
def test_fit_refuses_bad_quantities(free, match):
    with pytest.raises(ValueError, match=match):
        F.fit("aflc1", _static_trials(), {**free, "activation": free.get("activation", (0, 1))})


def test_trials_check_their_inputs():
    with pytest.raises(ValueError, match="same, non-zero length"):
        F.Trial(np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="activation must be in"):
        F.Trial(np.ones(3), np.ones(3), activation=2.0)
    with pytest.raises(ValueError, match="must not give one"):
        F.fit("millard", [F.Trial(np.full(3, L0), np.ones(3), activation=0.5)], {"activation": (0, 1)})
