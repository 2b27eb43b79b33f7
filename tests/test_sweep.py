"""agents/sweep.py: Ray Tune over train.py on a local two-node Ray cluster."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray.tune")

import sweep  # noqa: E402 - after the importorskip

pytestmark = pytest.mark.slow  # starts Ray


#: A few seconds of PPO per trial: episodes of 200 steps finish, so a score is logged.
TINY = [
    "total_timesteps=1024",
    "num_envs=4",
    "n_steps=16",
    "batch_size=32",
    "n_epochs=1",
    "physics_backend=eager",
    "checkpoint_every=256",
]


def _read(out: Path) -> list[dict]:
    with (out / "sweep.csv").open() as f:
        return list(csv.DictReader(f))


def test_failures_are_reported_and_the_sweep_goes_on(tmp_path, cluster):
    out = tmp_path / "sweep"
    # batch_size 1 passes train.py's checks and crashes inside SB3's PPO; x is refused by train.py.
    sweep.main(
        [
            "--out",
            str(out),
            "--address",
            cluster.address,
            "--seeds",
            "0",
            "1",
            "--grid",
            "batch_size=32,1,x",
            "--train",
            *(f for f in TINY if not f.startswith("batch_size")),
        ]
    )
    rows = _read(out)
    done = [r for r in rows if r["status"] == "done"]
    refused = [r for r in rows if r["batch_size"] == "x"]
    crashed = [r for r in rows if r["batch_size"] == "1"]
    assert len(rows) == 6 and len(done) == 2 and all(r["batch_size"] == "32" for r in done)
    # Each failure names its cause; the rest of the sweep went on.
    assert all(
        r["status"] == "error" and "train.py refused" in r["error"] and "invalid int value: 'x'" in r["error"]
        for r in refused
    )
    assert all(
        r["status"] == "error" and "batch_size" in r["error"] and "greater than 1" in r["error"] for r in crashed
    )
    for r in done:
        assert float(r["score"]) < 0 and int(r["timesteps"]) == 1024
        assert (Path(r["run"]) / "model.zip").is_file()  # the trainer's own checkpoint
    best = (out / "best.md").read_text()
    assert "| force |" in best and "| 2 | --batch_size 32 |" in best and "4 of 6 trials failed" in best


def test_a_killed_sweep_resumes_on_both_nodes_without_redoing_finished_trials(tmp_path, cluster):
    out = tmp_path / "sweep"
    cmd = [
        sys.executable,
        str(Path(sweep.__file__)),
        "--out",
        str(out),
        "--address",
        cluster.address,
        "--seeds",
        "0",
        "1",
        "2",
        "3",
        "--train",
        *TINY,
    ]
    driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    runs = out / "runs"
    deadline = time.monotonic() + 300
    while not list(runs.glob("*/train_time.json")):  # one trial has finished
        assert driver.poll() is None and time.monotonic() < deadline, "the sweep ended or stalled before it was killed"
        time.sleep(0.5)
    os.killpg(driver.pid, signal.SIGKILL)
    driver.wait()
    finished = {
        p.parent.name: p.parent.joinpath("logs", "progress.csv").read_text() for p in runs.glob("*/train_time.json")
    }
    assert not (out / "sweep.csv").exists()

    sweep.main(["--out", str(out), "--address", cluster.address, "--resume"])
    rows = _read(out)
    # (Seen once under load: some trials not done after the resume. The rows say which state they were left in.)
    assert len(rows) == 4 and all(r["status"] == "done" and int(r["timesteps"]) == 1024 for r in rows), rows
    # Two trials start at once, one per 1-CPU node. (With quick failures
    # among them, as above, all good trials may land on one node.)
    assert len({r["node"] for r in rows}) == 2
    # The trials that had finished were not trained again: their logs are as they were.
    for name, log in finished.items():
        assert (runs / name / "logs" / "progress.csv").read_text() == log


def test_bad_sweep_flags_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        sweep.parse(["--grid", "seed=1,2"])
    assert "set by the sweep itself" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.parse(["--train", "num_envs"])
    assert "NAME=VALUE" in capsys.readouterr().err
    config = tmp_path / "sweep.yaml"
    config.write_text("seeds: [3, 4]\ngrid: {learning_rate: [0.001, 0.0003]}\ntrain: {num_envs: 8}\n")
    args = sweep.parse(["--config", str(config), "--seeds", "7"])
    assert args.seeds == [7]  # the command line wins over the file
    assert args.grid == {"learning_rate": "0.001,0.0003"} and args.train == {"num_envs": "8"}
    with pytest.raises(SystemExit):
        sweep.parse(["--random", "ent_coef=0:1:log"])
    assert "LOW < HIGH" in capsys.readouterr().err
    config.write_text("seed: 3\n")
    with pytest.raises(SystemExit):
        sweep.parse(["--config", str(config)])
    assert "keys among" in capsys.readouterr().err
