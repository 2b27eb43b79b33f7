"""aflc-gym validate: each experiment on a small case, the CSV schema, and the command line."""

import csv

import numpy as np
import pytest
import torch

from aflc_gym.harness import validate


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_rack_westbury_on_two_models(tmp_path):
    exp = validate.rack_westbury(tmp_path, models=[validate.RW_MODELS[0], validate.RW_MODELS[2]])
    assert (tmp_path / "rack_westbury.png").is_file()
    table = exp.tables[0]
    assert "REAL data" in table and "| millard |" in table and "| aflc1 (fitted) |" in table
    rmse = {m: r for e, m, q, _, r, _ in exp.rows if q == "rmse N, all"}
    # Millard cannot move its optimum with rate; the coupled model must fit better.
    assert rmse["aflc1 (fitted)"] < 0.6 * rmse["millard"]
    peaks = [(m, q, meas, pred) for e, m, q, meas, pred, _ in exp.rows if q.startswith("peak length")]
    assert len(peaks) == 2 * 5 and all(1.5 <= p <= 6.0 for *_, p in peaks)
    points = [r for r in exp.rows if r[2].startswith("active tension")]
    assert len(points) == 2 * 42 and all(np.isclose(r[5], r[4] - r[3]) for r in points)


def test_rack_westbury_fits_vexat_through_its_own_rest(tmp_path):
    # The vexat row is fitted through the Hill balance on VEXAT's curves: its predictions must be
    # what vexat.equilibrium gives at the fitted activations, offset and f_o.
    from aflc_gym import vexat
    from aflc_gym.realdata import load_digitized

    (row,) = [r for r in validate.RW_MODELS if r[0] == "vexat"]
    exp = validate.rack_westbury(tmp_path, models=[row])
    fitted = {q.split(" (se")[0]: v for _, m, q, _, v, _ in exp.rows if q.startswith("fitted ")}
    p = vexat.VexatParams.cat_soleus(max_isometric_force=fitted["fitted max_isometric_force"])
    data = load_digitized("RackWestbury1969_Figure8")
    for name, rate in validate.RW_RATES.items():
        x = np.sort(data[name][:, 0])
        lmt = torch.tensor(p.reference_mt_length() + 0.01 * (x - validate.RW_X_REF) + fitted["fitted length_offset"])
        act = torch.full_like(lmt, fitted[f"fitted activation, {rate}/s"])
        active = vexat.equilibrium(lmt, act, p)[1].tendon_force - vexat.equilibrium(lmt, 0 * act, p)[1].tendon_force
        predicted = [v for _, m, q, _, v, _ in exp.rows if q.startswith(f"active tension N, {rate}/s,")]
        assert np.allclose(predicted, active.numpy(), atol=1e-6), rate


def test_tetanic_refit_does_not_do_worse_than_the_preset_on_its_data_and_reports_held_out_data(tmp_path):
    exp = validate.tetanic(tmp_path)
    rmse = {(m, q.split()[0], q.split()[2]): r for e, m, q, _, r, _ in exp.rows if q.split()[1:2] == ["rmse"]}
    for curve in ("active", "passive", "velocity"):
        assert (
            rmse[("fitted", curve, "fig_ScottBrownLoeb1996")]
            <= rmse[("preset", curve, "fig_ScottBrownLoeb1996")] + 1e-9
        )
    held_out = {(m, c, stem) for m, c, stem in rmse if stem != "fig_ScottBrownLoeb1996"}
    expected = {
        (m, c, stem)
        for c, sources in validate.TETANIC_HELD_OUT.items()
        for stem, _ in sources
        for m in ("preset", "fitted", "vexat")
    }
    tendon = {(m, "tendon", "fig_BrownScottLoeb1996_fig3") for m in ("preset", "vexat")}
    assert held_out == expected | tendon
    # Each held-out point is a row, with its error.
    points = [r for r in exp.rows if r[2].startswith("active fig_BrownScottLoeb1996_fig7 x=")]
    assert len(points) == 3 * 15 and all(np.isclose(r[5], r[4] - r[3]) for r in points)
    # The series-elastic data end at F0 at SE length L_T0: the preset's tendon curve must too.
    assert 0.0 < rmse[("preset", "tendon", "fig_BrownScottLoeb1996_fig3")] < 0.15
    assert (tmp_path / "tetanic.png").is_file()


def test_validate_command_writes_the_documented_csv(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(validate, "RW_MODELS", validate.RW_MODELS[:1])
    monkeypatch.setitem(validate.FITS, "rack-westbury", 1)
    validate.main(["--out", str(tmp_path), "--experiments", "rack-westbury"])
    out = capsys.readouterr()
    assert "REAL data" in out.out and "| millard |" in out.out
    assert "validate" in out.err  # the progress bar
    rows = _rows(tmp_path / "validate.csv")
    assert list(rows[0]) == ["experiment", "model", "quantity", "measured", "predicted", "error"]
    assert {r["experiment"] for r in rows} == {"rack-westbury"}


def test_validate_refuses_an_unwritable_out(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(SystemExit, match="not a writable folder"):
        validate.main(["--out", str(tmp_path / "f" / "x")])


def test_herzog_leonard_on_one_model(tmp_path, monkeypatch):
    monkeypatch.setattr(validate, "HL_MODELS", ("millard",))
    exp = validate.herzog_leonard(tmp_path)
    left = {q.split(", ")[1]: (m, p) for e, model, q, m, p, _ in exp.rows if q.startswith("force left")}
    assert len(left) == 10
    # The data: force depressed after shortening (c01-c05), enhanced after stretching (c06-c10).
    assert all(left[f"c{i:02d}"][0] < 0 for i in range(1, 6)) and all(left[f"c{i:02d}"][0] > 0 for i in range(6, 11))
    # A Hill-type model returns to its isometric force: no history dependence.
    assert all(abs(p) < 0.5 for _, p in left.values())
    rmse = [p for e, m, q, _, p, _ in exp.rows if q.startswith("rmse")]
    assert len(rmse) == 20 and all(0 < r < 15 for r in rmse)
    assert (tmp_path / "herzog_leonard.png").is_file()


@pytest.mark.slow  # VEXAT over ten 3 s traces
def test_vexat_runs_herzog_leonard_1997_as_the_hill_models_do(tmp_path, monkeypatch):
    monkeypatch.setattr(validate, "HL_MODELS", ("vexat",))
    exp = validate.herzog_leonard(tmp_path)
    left = {q.split(", ")[1]: p for e, model, q, m, p, _ in exp.rows if q.startswith("force left")}
    assert len(left) == 10 and all(abs(p) < 0.5 for p in left.values())  # measured: -2.8 to +4.8 N
    rmse = [p for e, m, q, _, p, _ in exp.rows if q.startswith("rmse")]
    assert len(rmse) == 20 and all(0 < r < 15 for r in rmse)
    assert "vexat: f_o" in exp.tables[0]


def test_herzog_leonard_2002_on_one_model(tmp_path, monkeypatch):
    monkeypatch.setattr(validate, "HL2_MODELS", ("millard",))
    exp = validate.herzog_leonard_2002(tmp_path)
    rows = {(q.split(", ")[0], q.split(", ")[1]): (m, p) for e, model, q, m, p, _ in exp.rows}
    # The recordings give VEXAT-NOTES' numbers: force enhanced after each stretch, and the peaks.
    measured_rfe = [rows[("residual force enhancement N", f"{mm} mm stretch")][0] for mm in (3, 6, 9)]
    np.testing.assert_allclose(measured_rfe, [1.82, 3.52, 4.15], atol=0.02)
    peaks = [rows[("peak force N", f"{mm} mm stretch")][0] for mm in (3, 6, 9)]
    np.testing.assert_allclose(peaks, [31.5, 34.9, 36.6], atol=0.06)
    # A Hill-type model returns to its isometric force after the stretch.
    assert all(
        abs(rows[(q, f"{mm} mm stretch")][1]) < 0.5 for mm in (3, 6, 9) for q in ("residual force enhancement N",)
    )
    assert (tmp_path / "herzog_leonard_2002.png").is_file()


@pytest.mark.slow  # VEXAT over 13.5 s of six trials, ~45 s
def test_herzog_leonard_2002_vexat_enhances_force_after_stretch_and_hill_does_not(tmp_path, monkeypatch):
    monkeypatch.setattr(validate, "HL2_MODELS", ("millard", "vexat"))
    exp = validate.herzog_leonard_2002(tmp_path)
    rfe = {
        (model, q.split(", ")[1]): p for e, model, q, m, p, _ in exp.rows if q.startswith("residual force enhancement")
    }
    vexat = [rfe[("vexat", f"{mm} mm stretch")] for mm in (3, 6, 9)]
    # The titin-actin bond holds force after the stretch, more after a longer one; a Hill model does not.
    assert 0.5 < vexat[0] < vexat[1] < vexat[2]
    assert all(abs(rfe[("millard", f"{mm} mm stretch")]) < 0.1 for mm in (3, 6, 9))


def test_digitized_traces_go_on_the_grid_sorted_and_averaged():
    xy = np.array([[0.0, 1.0], [2.0, 3.0], [1.0, 2.0], [1.0, 4.0]])
    np.testing.assert_allclose(validate._on_grid(xy, np.array([0.0, 0.5, 1.0, 1.5, 2.0])), [1.0, 2.0, 3.0, 3.0, 3.0])


def test_the_shipped_scott1996_preset_is_what_the_tetanic_experiment_writes(tmp_path):
    import dataclasses

    import aflc_gym

    validate.tetanic(tmp_path)
    written = aflc_gym.MuscleParams.load(tmp_path / validate.PRESET_FILE)
    shipped = aflc_gym.MuscleParams.cat_soleus_scott1996()
    default = aflc_gym.MuscleParams.cat_soleus()
    for curve in ("active_force_length", "passive_force_length", "force_velocity"):
        a, b = dataclasses.asdict(getattr(written, curve)), dataclasses.asdict(getattr(shipped, curve))
        assert a.keys() == b.keys() and all(abs(a[k] - b[k]) < 1e-6 * max(1.0, abs(b[k])) for k in a), curve
        assert a != dataclasses.asdict(getattr(default, curve)), f"{curve} was not refitted"
    assert (
        shipped.tendon_force_length.stiffness_at_one_norm_force
        == default.tendon_force_length.stiffness_at_one_norm_force
    )
    assert shipped.max_isometric_force == default.max_isometric_force


def test_kirsch_on_one_model(tmp_path, monkeypatch):
    monkeypatch.setattr(validate, "KBR_MODELS", ("millard",))
    monkeypatch.setattr(validate, "KBR_TONIC_N", (2.0, 6.0))
    exp = validate.kirsch(tmp_path)
    k = [(q, m, p) for e, model, q, m, p, _ in exp.rows if q.startswith("K N/mm")]
    b = [(q, m, p) for e, model, q, m, p, _ in exp.rows if q.startswith("B N s/mm")]
    assert len(k) == len(b) == 2
    # Stiffness and damping grow with tonic force, in the model as in the data.
    assert k[1][2] > k[0][2] > 0 and b[1][2] > b[0][2] > 0 and k[1][1] > k[0][1]
    assert "Peak MT velocity" in exp.tables[0] and (tmp_path / "kirsch.png").is_file()
    coherence = [(m, p) for e, model, q, m, p, _ in exp.rows if "coherence2" in q]
    assert len(coherence) == 2 and all(0 < p <= 1 and 0 < m <= 1 for m, p in coherence)


@pytest.mark.slow  # VEXAT over four 4 s trials, ~25 s
def test_kirsch_runs_vexat_and_its_stiffness_grows_with_force(tmp_path, monkeypatch):
    monkeypatch.setattr(validate, "KBR_MODELS", ("vexat",))
    monkeypatch.setattr(validate, "KBR_TONIC_N", (2.0, 6.0))
    exp = validate.kirsch(tmp_path)
    k = [(m, p) for e, model, q, m, p, _ in exp.rows if q.startswith("K N/mm")]
    b = [p for e, model, q, m, p, _ in exp.rows if q.startswith("B N s/mm")]
    assert len(k) == len(b) == 2 and k[1][1] > k[0][1] > 0 and b[1] > b[0] > 0
    # Within a factor of two of the soleus data (the Hill models are 2.4-2.6x too stiff).
    assert all(0.5 < p / m < 2.0 for m, p in k)


def test_welch_recovers_a_known_spring_damper():
    rng = np.random.default_rng(0)
    dt, n = 1e-3, 8192
    x = validate._band_limited(rng, n, 90.0, dt)
    # y = K x + B dx/dt, K = 3 N/mm, B = 0.02 N s/mm: H(f) = K + j 2 pi f B.
    y = 3.0 * x + 0.02 * np.gradient(x, dt)
    freq, H, coh = validate._welch(x[:, None], y[:, None], dt, 512)
    band = (freq > 3) & (freq < 60)
    np.testing.assert_allclose(H[band, 0].real, 3.0, rtol=0.02)
    # Window leakage (the derivative of the Hann window) scatters the imaginary part by a few %.
    np.testing.assert_allclose(H[band, 0].imag, 2 * np.pi * freq[band] * 0.02, rtol=0.1)
    assert coh[band, 0].min() > 0.99
