"""The benchmark: regenerated data, the loader's errors, inverse activation, RMSE, a small pipeline run."""

import filecmp
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import aflc_gym
from aflc_gym.harness.benchmark import cli, dataset, pipeline, protocol
from aflc_gym.models import get_model, muscle_tensors, muscle_step, static_equilibrium
from aflc_gym.simulation import coupling_coefficients

DATA = Path(__file__).resolve().parents[1] / "data"


def test_generate_data_reproduces_shipped_data_byte_for_byte(tmp_path):
    cli.generate(tmp_path)
    shipped = sorted(p.name for p in DATA.iterdir() if p.suffix in (".csv", ".json"))
    assert sorted(p.name for p in tmp_path.iterdir()) == shipped and len(shipped) == 19
    match, mismatch, errors = filecmp.cmpfiles(DATA, tmp_path, shipped, shallow=False)
    assert not mismatch and not errors


def test_shipped_manifest_says_synthetic():
    manifest, recordings = dataset.load(DATA)
    assert manifest["synthetic"] is True and "SYNTHETIC" in manifest["description"]
    assert len(recordings) == 18
    assert {(r.displacement_mm, r.stimulation, r.rate_hz) for r in recordings} == {
        (t.displacement_mm, t.pattern, t.rate_hz) for t in protocol.trials()
    }


def _copy_one(tmp_path, name="d0mm_constant_10hz.csv"):
    manifest = json.loads((DATA / "manifest.json").read_text())
    manifest["trials"] = [t for t in manifest["trials"] if t["file"] == name]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    shutil.copy(DATA / name, tmp_path / name)
    return tmp_path / name


def _edit(path, line, fn):
    lines = path.read_text().splitlines()
    lines[line - 1] = fn(lines[line - 1])
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "corrupt,match",
    [
        (
            lambda p: p.write_text("\n".join(p.read_text().splitlines()[:40]) + "\n0.04"),
            r"line 41: expected 4 columns, got 1 \(truncated",
        ),
        (lambda p: _edit(p, 1, lambda s: s.replace("force_n", "force")), r"line 1: missing column 'force_n'"),
        (
            lambda p: _edit(p, 7, lambda s: s.split(",")[0] + ",abc," + ",".join(s.split(",")[2:])),
            r"line 7, column 'mt_length_m': 'abc' is not a number",
        ),
        (
            lambda p: _edit(p, 9, lambda s: "0.001," + ",".join(s.split(",")[1:])),
            r"line 9, column 'time_s': time 0.001 does not increase",
        ),
        (
            lambda p: _edit(p, 12, lambda s: ",".join(s.split(",")[:2]) + ",nan," + s.split(",")[3]),
            r"line 12, column 'force_n': nan is not finite",
        ),
        (
            lambda p: _edit(p, 5, lambda s: "0.0035," + ",".join(s.split(",")[1:])),
            r"line 5, column 'time_s': sampling is not uniform",
        ),
        (
            lambda p: _edit(p, 20, lambda s: ",".join(s.split(",")[:3]) + ",2"),
            r"line 20, column 'stimulus': must be 0 or 1",
        ),
        # A length in mm (the whole trial would be; one line is enough to refuse).
        (
            lambda p: _edit(
                p, 15, lambda s: ",".join([s.split(",")[0], f"{float(s.split(',')[1]) * 1000:.6f}", *s.split(",")[2:]])
            ),
            r"line 15, column 'mt_length_m': 65.5\d* is over 100x the muscle's l_opt \+ l_s .* lengths are in metres \(were they in mm",
        ),
    ],
)
def test_loader_rejects_bad_files_naming_file_line_and_column(tmp_path, corrupt, match):
    path = _copy_one(tmp_path)
    corrupt(path)
    with pytest.raises(dataset.DataError, match=match) as info:
        dataset.load(tmp_path)
    assert str(path) in str(info.value)


def test_loader_rejects_missing_manifest_and_files(tmp_path):
    with pytest.raises(dataset.DataError, match="manifest.json: not found"):
        dataset.load(tmp_path)
    path = _copy_one(tmp_path)
    path.unlink()
    with pytest.raises(dataset.DataError, match=r"listed in the manifest \(trials\[0\].file\) but not found"):
        dataset.load(tmp_path)


@pytest.mark.parametrize("model", pipeline.MODELS)
def test_inverse_activation_recovers_static_activation_exactly(model):
    params = aflc_gym.MuscleParams.cat_soleus()
    a = torch.linspace(0.02, 1.0, 50, dtype=torch.float64)
    lmt = torch.full_like(a, params.reference_mt_length()) + torch.linspace(-0.004, 0.004, 50, dtype=torch.float64)
    mdl = get_model(model)
    m = muscle_tensors(params, mdl, torch.float64, "cpu")
    coeffs = coupling_coefficients(model, None, torch.float64, "cpu")
    state = static_equilibrium(lmt, a, m, mdl, coeffs)
    _, out = muscle_step(state, lmt, torch.zeros_like(a), a, 1e-3, m, mdl, coeffs)
    recovered = pipeline.inverse_activation(model, out.force, lmt, params)
    torch.testing.assert_close(recovered, a, atol=1e-6, rtol=0)


def test_inverse_activation_recovers_slow_activation_from_simulated_isometric_force():
    params = aflc_gym.MuscleParams.cat_soleus()
    t = np.arange(2001) * 1e-3
    a = 0.3 + 0.25 * np.sin(2 * np.pi * 0.5 * t) ** 2
    lmt = np.full_like(t, params.reference_mt_length())
    force = aflc_gym.simulate("millard", lmt, a, dt=1e-3, params=params).force
    recovered = pipeline.inverse_activation("millard", force, lmt, params).numpy()
    assert np.abs(recovered - a).max() < 0.02  # the inverse neglects the small fiber velocity


def test_rmse_is_percent_of_the_given_scale():
    measured = np.array([[1.0, 0.0], [3.0, 0.0]])
    simulated = np.array([[2.0, 0.0], [1.0, 4.0]])
    # column 0: errors 1 and -2 -> sqrt(2.5); column 1: 0 and 4 -> sqrt(8)
    np.testing.assert_allclose(
        pipeline.rmse_percent(simulated, measured, 10.0), [100 * np.sqrt(2.5) / 10, 100 * np.sqrt(8) / 10]
    )


def test_pipeline_on_a_small_case():
    rng = np.random.default_rng(0)
    params = aflc_gym.MuscleParams.cat_soleus()
    t = np.arange(301) * 1e-3
    recs = []
    for d in (0.0, 8.0):
        for rate in (10.0, 30.0):
            lmt = params.reference_mt_length() + 1e-3 * d * aflc_gym.trials.smooth_random(
                np.random.default_rng(int(d)), len(t), 1e-3
            )
            act = np.clip(0.1 * rate / 10 + 0.05 * np.sin(6 * t), 0, 1)
            force = aflc_gym.simulate("aflc1", lmt, act, dt=1e-3, params=params, gamma=0.3).force.numpy() + rng.normal(
                0, 0.01, len(t)
            )
            recs.append(dataset.Recording(f"d{d}_{rate}", d, "constant", rate, t, lmt, force, np.zeros(len(t))))
    res = pipeline.run(recs, params)
    assert len(res.rmse) == 2 * 3 * 2  # moving trials x models x activation sources
    assert [m for m, *_ in res.timing] == list(pipeline.MODELS)
    assert len(res.gamma_sweep) == 2 * len(pipeline.GAMMAS)
    # The data were made by aflc1 with gamma = 0.3. The sweep drives it with
    # millard-inverted activation, as the paper does, which biases gamma (the
    # paper's own stated limitation), but it must find a coupling.
    sweep = {g: e for g, m, e in res.gamma_sweep if m == "aflc1"}
    best = min(sweep, key=sweep.get)
    assert 0.05 <= best <= 0.5 and sweep[best] < 0.8 * sweep[0.0]
    own = {m: e for d, s, r, m, src, e, _ in res.rmse if src == "own" and r == 10.0}
    paper = {m: e for d, s, r, m, src, e, _ in res.rmse if src == "millard" and r == 10.0}
    assert own["aflc1"] < paper["aflc1"]  # a model's own inverse fits its own data better


@pytest.mark.parametrize("model", pipeline.MODELS)
def test_inverse_activation_round_trips_through_the_static_equilibrium_and_clips_to_0_1(model):
    """Forces (N) across the range a muscle can hold at rest, and beyond it: the activation found holds the force
    in static equilibrium to round-off; a force above what full activation holds gives 1, none gives 0."""
    params = aflc_gym.MuscleParams.cat_soleus()
    rng = np.random.default_rng(3)
    lmt = torch.tensor(params.reference_mt_length() + rng.uniform(-0.004, 0.004, 400))
    mdl = get_model(model)
    m = muscle_tensors(params, mdl, torch.float64, "cpu")
    coeffs = coupling_coefficients(model, None, torch.float64, "cpu")

    def rest(a):
        equilibrium = static_equilibrium(lmt, a, m, mdl, coeffs)
        return muscle_step(equilibrium, lmt, torch.zeros_like(lmt), a, 1e-3, m, mdl, coeffs)[1].force

    lo, hi = rest(torch.zeros_like(lmt)), rest(torch.ones_like(lmt))
    force = lo + torch.tensor(rng.uniform(0.0, 1.0, 400)) * (hi - lo)
    a = pipeline.inverse_activation(model, force, lmt, params)
    torch.testing.assert_close(rest(a), force, rtol=0, atol=1e-9)
    assert torch.equal(pipeline.inverse_activation(model, hi + 1.0, lmt, params), torch.ones_like(lmt))
    assert torch.equal(pipeline.inverse_activation(model, torch.zeros_like(lmt), lmt, params), torch.zeros_like(lmt))
