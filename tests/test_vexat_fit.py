"""aflc-gym fit-vexat: VEXAT fitted through simulation to Kirsch et al. 1994 and Herzog & Leonard 2002."""

import json

import numpy as np
import pytest

from aflc_gym import vexat
from aflc_gym.harness import vexat_fit


def test_the_fit_searches_one_quantity_after_the_other_and_flags_a_bound(monkeypatch):
    # A stand-in for the simulation: Q's ramp error is least below its range (0.25-0.75), so it
    # ends on its lower bound; the hold's error is least at β̃_1,A = 70 (range 32.5-97.5), for
    # the Q found first.
    calls = []

    def errors(data, **values):
        calls.append({k: np.asarray(v) for k, v in values.items()})
        q = np.asarray(values["titin_bond_point"])
        ramp = (q - 0.1) ** 2
        beta = np.asarray(values.get("active_bond_damping", np.full_like(q, 65.0)))
        hold = (beta - 70.0) ** 2 + 100 * (q - 0.25) ** 2
        return np.stack([ramp, hold])

    monkeypatch.setattr(vexat_fit, "errors", errors)
    found, on_bound = vexat_fit.fit({})
    assert found["titin_bond_point"] == 0.25 and on_bound == {"titin_bond_point"}
    assert abs(found["active_bond_damping"] - 70.0) <= 65.0 / 128
    assert len(calls) == 2 * vexat_fit.ROUNDS  # one simulated grid per round and quantity
    assert all(np.all(c["titin_bond_point"] == 0.25) for c in calls[vexat_fit.ROUNDS :])  # Q held once found


@pytest.mark.slow  # batched VEXAT simulations: 3 of 4000 steps, 5 of 4300; about 25 s
def test_fit_vexat_reproduces_the_shipped_preset(tmp_path, capsys):
    assert vexat_fit.main(["--out", str(tmp_path)]) == 0
    preset = ", ".join(f'"{k}": {x:.4g}' for k, x in vexat.PRESETS["fitted"].items())
    assert f"vexat.PRESETS['fitted'] = {{{preset}}}" in capsys.readouterr().out
    assert json.loads((tmp_path / "run.json").read_text())["tables"] == ["vexat_fit"]
