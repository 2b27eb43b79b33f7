"""Population fits through Ray (issue 12): fit-many on a local two-node cluster."""

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import aflc_gym
from aflc_gym import fit as F
from aflc_gym import population


P = aflc_gym.MuscleParams.cat_soleus()
L0 = P.reference_mt_length()
GAMMAS = (0.2, 0.6, 1.2)


def _data_set(folder, gamma, fo=30.0):
    lmt = np.linspace(L0 - 0.01, L0 + 0.012, 10)
    truth = P.replace(max_isometric_force=fo)
    trials = [
        F.Trial(
            lmt,
            aflc_gym.equilibrium("aflc1", lmt, a, params=truth, gamma=gamma).force.numpy(),
            group=f"g{i}",
            name=f"a={a}",
        )
        for i, a in enumerate((0.2, 0.5, 0.9))
    ]
    return population.save_trials(folder, trials).parent


def test_trials_round_trip_and_bad_files_name_file_and_line(tmp_path):
    folder = _data_set(tmp_path / "s", 0.4)
    trials = population.load_trials(folder)
    assert [t.name for t in trials] == ["a=0.2", "a=0.5", "a=0.9"] and [t.group for t in trials] == ["g0", "g1", "g2"]
    assert all(t.activation is None and len(t.force) == 10 for t in trials)
    text = (folder / "trials.csv").read_text().splitlines()
    (folder / "trials.csv").write_text("\n".join(text[:3] + [text[3].replace(text[3].split(",")[2], "x")] + text[4:]))
    with pytest.raises(ValueError, match=r"trials.csv: line 4: mt_length_m and force_n must be numbers"):
        population.load_trials(folder)
    (folder / "trials.csv").write_text("trial,mt_length_m\n")
    with pytest.raises(ValueError, match=r"trials.csv: line 1: the header must be"):
        population.load_trials(folder)
    with pytest.raises(ValueError, match="not found"):
        population.load_trials(tmp_path / "missing")


def test_fit_many_recovers_each_data_sets_gamma_on_two_nodes_and_reports_a_failure(tmp_path, cluster):
    folders = [_data_set(tmp_path / f"s{i}", g) for i, g in enumerate(GAMMAS)]
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "trials.csv").write_text("not,a,header\n")
    free = {"gamma": (0, 3, 0.02), "activation": (0, 1, 0.8), "max_isometric_force": (5, 80, 10)}
    rows = population.fit_many(folders + [broken], "aflc1", free, restarts=4, progress=False)
    for folder, gamma in zip(folders, GAMMAS):
        got = {r["quantity"]: r for r in rows if r["data"] == str(folder)}
        assert got["gamma"]["value"] == pytest.approx(gamma, rel=1e-5)
        assert got["max_isometric_force"]["value"] == pytest.approx(30.0, rel=1e-5)
        assert got["activation[g1]"]["value"] == pytest.approx(0.5, rel=1e-5)
        assert got["gamma"]["rmse_n"] < 1e-5 and not got["gamma"]["on_bound"]
    # The failure is a row with its error; the other data sets were fitted.
    (bad,) = [r for r in rows if r["data"] == str(broken)]
    assert "ValueError" in bad["error"] and "header" in bad["error"]
    nodes = {r["node"] for r in rows if r["node"]}
    assert nodes <= {n["NodeID"] for n in __import__("ray").nodes()} and len(nodes) == 2


def test_fit_many_command_writes_its_table(tmp_path, cluster, capsys):
    folder = _data_set(tmp_path / "s", 0.5)
    code = population.main(
        [
            "--data",
            str(folder),
            "--free",
            "gamma=0:3",
            "activation=0:1",
            "max_isometric_force=5:80",
            "--restarts",
            "2",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    out, err = capsys.readouterr()
    assert code == 0 and f"| {folder} |" in out and "| gamma 0.5 ±" in out
    assert "s: iteration " in err and "cost" in err  # the fit's own progress, from inside its Ray task
    header = (tmp_path / "out" / "fit_many.csv").read_text().splitlines()[0]
    assert header == ",".join(population.OUTPUT_COLUMNS)
    # A run with a data set that fails does not replace that result: it writes beside it.
    good = (tmp_path / "out" / "fit_many.csv").read_bytes()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "trials.csv").write_text("not,a,header\n")
    code = population.main(
        [
            "--data",
            str(folder),
            str(broken),
            "--free",
            "gamma=0:3",
            "activation=0:1",
            "max_isometric_force=5:80",
            "--restarts",
            "2",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert code == 1 and (tmp_path / "out" / "fit_many.csv").read_bytes() == good
    assert "header" in (tmp_path / "out" / "fit_many.failed.csv").read_text()


def test_fit_many_resume_takes_the_finished_data_sets_without_fitting_them_again(
    tmp_path, cluster, monkeypatch, capsys
):
    folders = [str(_data_set(tmp_path / f"s{i}", g)) for i, g in enumerate(GAMMAS[:2])]
    flags = ["--free", "gamma=0:3", "activation=0:1", "--out", str(tmp_path / "out")]
    assert population.main(["--data", folders[0], "--restarts", "2"] + flags) == 0
    assert len(list((tmp_path / "out" / "data_sets").glob("*.json"))) == 1
    alone = (tmp_path / "out" / "fit_many.csv").read_text()
    assert population.main(["--data", *folders, "--restarts", "2", "--resume"] + flags) == 0
    assert "resume: 1 of 2 data sets already fitted" in capsys.readouterr().out
    both = (tmp_path / "out" / "fit_many.csv").read_text()
    assert both.startswith(alone)  # the kept rows, as they were
    # All kept: Ray is not started, and the table is the same.
    with monkeypatch.context() as m:
        m.setattr(population, "ray_session", None)
        assert population.main(["--data", *folders, "--restarts", "2", "--resume"] + flags) == 0
    assert (tmp_path / "out" / "fit_many.csv").read_text() == both
    assert "resume: 2 of 2" in capsys.readouterr().out
    # Other settings, or other data, take nothing kept.
    assert population.main(["--data", *folders, "--restarts", "3", "--resume"] + flags) == 0
    assert "resume:" not in capsys.readouterr().out
    trials = Path(folders[0]) / "trials.csv"
    trials.write_text(trials.read_text().replace("a=0.2", "a=0.25"))
    assert population.main(["--data", *folders, "--restarts", "2", "--resume"] + flags) == 0
    assert "resume: 1 of 2 data sets already fitted" in capsys.readouterr().out


def test_without_ray_fit_many_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(SystemExit, match=r"pip install 'aflc-gym\[ray\]'"):
        population.main(["--data", str(tmp_path), "--free", "gamma=0:3"])
    with pytest.raises(ModuleNotFoundError, match="aflc-gym\\[ray\\]"):
        population.fit_many([tmp_path], "aflc1", {"gamma": (0, 3)})


def test_fit_many_fits_a_vexat_muscle_given_as_json(tmp_path, cluster, capsys):
    """``--model vexat --params FILE`` reads the fixed fields with
    VexatParams.load: f_o and the activation of VEXAT's own rest forces on
    a muscle with a stiffer crossbridge (read from the file) come back."""
    from aflc_gym import vexat

    muscle = vexat.VexatParams.cat_soleus(crossbridge_stiffness=60.0)
    muscle.save(tmp_path / "muscle.json")
    lmt = muscle.reference_mt_length() + np.linspace(-0.005, 0.005, 6)
    truth = muscle.replace(max_isometric_force=30.0)
    force = vexat.equilibrium(torch.tensor(lmt), torch.full((6,), 0.6, dtype=torch.float64), truth)[1].tendon_force
    folder = population.save_trials(tmp_path / "s", [F.Trial(lmt, force.numpy(), group="g", name="a")]).parent
    argv = ["--data", str(folder), "--model", "vexat", "--params", str(tmp_path / "muscle.json")]
    argv += ["--free", "activation=0:1", "max_isometric_force=5:80", "--restarts", "2", "--out", str(tmp_path / "out")]
    assert population.main(argv) == 0
    rows = {r["quantity"]: r for r in csv.DictReader((tmp_path / "out" / "fit_many.csv").open())}
    assert float(rows["max_isometric_force"]["value"]) == pytest.approx(30.0, rel=1e-6)
    assert float(rows["activation[g]"]["value"]) == pytest.approx(0.6, rel=1e-6)
    assert rows["max_isometric_force"]["model"] == "vexat"
