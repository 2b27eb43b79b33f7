"""The windowed trial solver (aflc_gym.solver) against step-by-step muscle_step."""

import subprocess
import sys

import numpy as np
import pytest
import torch

import aflc_gym
from aflc_gym import models, simulation, solver
from conftest import DT


def _abrupt(soleus, n, steps=400, seed=0):
    """Excitation drawn anew every 10 ms through the activation dynamics, MT length ±4 mm at 4 Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * DT
    m = models.muscle_tensors(soleus, models.get_model("millard"), torch.float64, "cpu")
    u = torch.tensor(np.repeat(rng.uniform(0, 1, (steps // 10 + 1, n)), 10, axis=0)[:steps])
    act = [torch.full((n,), 0.05, dtype=torch.float64)]
    for k in range(1, steps):
        act.append(models.activation_step(act[-1], u[k], DT, m))
    knots = soleus.reference_mt_length() + 0.004 * np.sin(2 * np.pi * 4 * t[::10, None] + rng.uniform(0, 6.3, n))
    lmt = np.stack([np.interp(t, t[::10], knots[:, i]) for i in range(n)], 1)
    return torch.tensor(lmt), torch.stack(act)


def _step_by_step(monkeypatch, *args, **kwargs):
    with monkeypatch.context() as patch:
        patch.setattr(simulation, "windowed", lambda n: False)
        return aflc_gym.simulate(*args, **kwargs)


@pytest.mark.parametrize("model", ["millard", "millard-equilibrium", "aflc1", "aflc2"])
@pytest.mark.parametrize("n", [1, 8])
def test_windows_solve_the_same_steps_as_muscle_step(model, n, soleus, random_trials, monkeypatch):
    """Both solve every step's force balance: muscle_step to ~1e-5 f_o, the
    window to 1e-7 f_o, so they agree to the first's tolerance (in fiber
    velocity less closely where the undamped model's force hardly depends
    on it)."""
    lmt, act = (torch.tensor(x) for x in random_trials)
    lmt, act = lmt.repeat(1, 2)[:, :n], act.repeat(1, 2)[:, :n]
    if model == "millard-equilibrium":
        act = act.clamp_min(0.05)
    window = aflc_gym.simulate(model, lmt, act, dt=DT, params=soleus)
    steps = _step_by_step(monkeypatch, model, lmt, act, dt=DT, params=soleus)
    for field in ("force", "fiber_length", "fiber_velocity", "tendon_length"):
        a, b = getattr(window, field), getattr(steps, field)
        scale = {
            "force": soleus.max_isometric_force,
            "fiber_velocity": 50 * soleus.max_contraction_velocity * soleus.optimal_fiber_length,
        }.get(field, soleus.optimal_fiber_length)
        assert (a - b).abs().max().item() < 2e-5 * scale, field


def test_a_window_is_first_solved_whole_and_where_that_stalls_by_fronts(soleus, random_trials, monkeypatch):
    """Every window is first tried by Newton on its whole system: most of a
    smooth trial's windows are solved so. Abrupt activations make it stall
    on most windows, which the fronts then solve from where it stopped.
    Either way each step is solved: the same trials solved by fronts alone
    agree to the tolerance."""
    outcomes, plain = [], solver._plain_newton

    def counted(*args):
        d, solved = plain(*args)
        outcomes.append(solved is not None)
        return d, solved

    monkeypatch.setattr(solver, "_plain_newton", counted)
    trials = {
        "smooth": tuple(torch.tensor(x) for x in random_trials),
        "abrupt": _abrupt(soleus, 1, steps=1000, seed=1),
    }
    whole = {}
    for name, (lmt, act) in trials.items():
        outcomes.clear()
        whole[name] = aflc_gym.simulate("millard", lmt, act, dt=DT, params=soleus).force
        assert 0 < sum(outcomes) < len(outcomes)
        if name == "smooth":
            assert sum(outcomes) > len(outcomes) / 2
    monkeypatch.setattr(solver, "_plain_newton", lambda start, last, d, *rest: (d, None))
    for name, (lmt, act) in trials.items():
        fronts = aflc_gym.simulate("millard", lmt, act, dt=DT, params=soleus).force
        assert (whole[name] - fronts).abs().max().item() < 1e-6 * soleus.max_isometric_force, name


def test_windows_hold_where_newton_stalls(soleus, monkeypatch):
    """Under abrupt activations Newton cycles across the knee of f_V on some
    front rows of the window: false position in the row's bracket takes
    them. Every step still agrees with muscle_step's."""
    lmt, act = _abrupt(soleus, 8, steps=1000)
    crossed = []
    false_position = solver._Bracket.false_position
    monkeypatch.setattr(solver._Bracket, "false_position", lambda b: crossed.append(1) or false_position(b))
    window = aflc_gym.simulate("millard", lmt, act, dt=DT, params=soleus)
    steps = _step_by_step(monkeypatch, "millard", lmt, act, dt=DT, params=soleus)
    assert crossed, "the trial should make Newton cycle somewhere"
    assert (window.force - steps.force).abs().max().item() < 2e-5 * soleus.max_isometric_force


def test_a_fiber_held_at_its_minimum_length(monkeypatch):
    """A much pennated fiber, active, on a shortening MT path reaches the
    length of its maximum pennation and is held there, where no row
    converges in the window's sense: muscle_step takes those rows."""
    params = aflc_gym.MuscleParams.cat_soleus(pennation_angle=0.7)
    t = np.arange(300) * DT
    lmt = params.reference_mt_length() - 0.03 * np.clip(t / 0.1, 0, 1)
    act = np.full_like(t, 0.8)
    window = aflc_gym.simulate("millard", lmt, act, dt=DT, params=params)
    steps = _step_by_step(monkeypatch, "millard", lmt, act, dt=DT, params=params)
    m = models.muscle_tensors(params, models.get_model("millard"), torch.float64, "cpu")
    held = window.fiber_length <= m.min_norm_fiber_length * params.optimal_fiber_length * (1 + 1e-9)
    assert held.sum() > 50, "the trial should hold the fiber at its minimum length"
    torch.testing.assert_close(window.fiber_length, steps.fiber_length, rtol=0, atol=1e-9)
    assert (window.force - steps.force).abs().max().item() < 2e-5 * params.max_isometric_force


def test_window_gradients_match_finite_differences(soleus):
    """The implicit-function gradient of each window (and of the rows
    muscle_step solved alone) against central differences of the solve."""
    lmt, act = _abrupt(soleus, 4, steps=200, seed=3)
    gamma = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
    force = torch.tensor(18.0, dtype=torch.float64, requires_grad=True)

    def loss(g, f):
        params = soleus.replace(max_isometric_force=f)
        return aflc_gym.simulate("aflc1", lmt, act, dt=DT, params=params, gamma=g).force.pow(2).sum()

    grads = torch.autograd.grad(loss(gamma, force), (gamma, force))
    h = 1e-6
    with torch.no_grad():
        fd = (
            (loss(gamma + h, force) - loss(gamma - h, force)) / (2 * h),
            (loss(gamma, force + h) - loss(gamma, force - h)) / (2 * h),
        )
    for got, want in zip(grads, fd):
        assert torch.isclose(got, want, rtol=1e-5), (float(got), float(want))


def test_import_loads_no_compiler_no_harness_no_peer_and_no_plotting():
    """``import aflc_gym`` loads what the core needs: torch's compiler, the
    harness (benchmark, validate, speed, the oracle), the peers, Ray,
    matplotlib and SB3 load only when used."""
    code = (
        "import sys, torch; before = set(sys.modules); import aflc_gym; "
        "print(sorted(m for m in set(sys.modules) - before))"
    )
    loaded = eval(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    forbidden = (
        "torch._inductor",
        "torch._dynamo",
        "torch._higher_order_ops",
        "opensim",
        "mujoco",
        "ray",
        "matplotlib",
        "stable_baselines3",
        "aflc_gym.compiled",
        "aflc_gym.exported",
        "aflc_gym.codegen",
        "aflc_gym.harness",
    )
    assert "aflc_gym.simulation" in loaded
    assert not [m for m in loaded if m.startswith(forbidden)]


def test_compile_on_an_untested_torch_warns_once_and_runs_eagerly():
    """``backend="compile"`` builds on Inductor internals: on a torch release
    it was not tested with, the trial and the env step run eagerly, with
    one warning, and the compiler is not imported."""
    code = """
import sys, warnings, torch
torch.__version__ = "2.99.0"
import aflc_gym
from aflc_gym.envs import ForceTrackingVectorEnv
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    lmt = 0.0605 + 0.002 * torch.sin(torch.linspace(0, 6, 40, dtype=torch.float64))
    act = torch.full_like(lmt, 0.5)
    compiled = aflc_gym.simulate("aflc1", lmt, act, dt=1e-3, backend="compile").force
    eager = aflc_gym.simulate("aflc1", lmt, act, dt=1e-3).force
    out = {}
    for backend in ("compile", "eager"):
        env = ForceTrackingVectorEnv(3, backend=backend)
        env.reset(seed=4)
        out[backend] = env.step(torch.full((3, 1), 0.4).numpy())[0]
print(repr((
    bool(torch.equal(compiled, eager)),
    bool((out["compile"] == out["eager"]).all()),
    [str(w.message) for w in caught if "backend='compile'" in str(w.message)],
    sorted(m for m in sys.modules if m.startswith(("torch._inductor", "torch._dynamo", "aflc_gym.compiled"))),
)))
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    same_trial, same_step, warned, compiler = eval(run.stdout.strip().splitlines()[-1])
    assert same_trial and same_step
    assert warned == [
        "aflc-gym: backend='compile' was tested with torch 2.13, not 2.99.0; running backend='eager' instead"
    ]
    assert compiler == []
