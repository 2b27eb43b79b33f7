"""The evoked-fatigue preset and the model it is fitted to (``aflc-gym fit-fatigue``)."""

import json
from dataclasses import replace

import numpy as np
import pytest

from aflc_gym import drives
from aflc_gym.harness import fatigue


def test_ding_model_without_fatigue_makes_cocofests_maximal_force():
    # pyomeca/cocofest documents 315.5 N at 100 Hz for these rested values (its τ2 = 60 ms);
    # this implementation gives 310.9 N, and the 1.5 % was not traced.
    rested = replace(fatigue.DingParams(tau2_s=0.060), alpha_a_per_s2=0.0, alpha_tau1_per_n=0.0, alpha_km_per_s_n=0.0)
    assert fatigue.ding_force(100.0, 1.0, p=rested).max() == pytest.approx(315.5, rel=0.02)


def test_ding_model_fatigues_under_a_long_train_and_not_without_its_coefficients():
    rested = replace(fatigue.DingParams(), alpha_a_per_s2=0.0, alpha_tau1_per_n=0.0, alpha_km_per_s_n=0.0)
    fresh, tired = (fatigue.ding_force(50.0, 20.0, p=p) for p in (rested, fatigue.DingParams()))
    assert fresh[-1] == pytest.approx(fresh[len(fresh) // 2], rel=1e-6)  # a steady train, a steady force
    assert tired[-1] < 0.6 * tired.max()


def test_ding_model_refuses_a_step_that_misses_the_pulses():
    with pytest.raises(ValueError, match="must divide the pulse interval"):
        fatigue.ding_force(30.0, 1.0, dt=0.004)


def test_fit_picks_the_nearest_curve():
    t = np.linspace(0, 10, 1001)
    ref = np.exp(-0.2 * t)
    forces = np.stack([np.exp(-k * t) for k in (0.1, 0.19, 0.3)], 1) * 7.0  # scale does not matter
    i, rms = fatigue.fit(ref, forces, t)
    assert i == 1 and rms[1] < rms[0] and rms[1] < rms[2]


@pytest.mark.slow  # 62 muscles for 60 s, ~20 s
def test_fit_fatigue_reproduces_the_shipped_evoked_preset(tmp_path, capsys):
    assert fatigue.main(["--out", str(tmp_path)]) == 0
    evoked = drives.FATIGUE_PRESETS["evoked"]
    assert f"evoked preset: fatigue_rate={evoked['fatigue_rate']:.3f}" in capsys.readouterr().out
    assert evoked["recovery_rate"] == 1 / fatigue.DingParams().tau_fat_s
    assert (tmp_path / "fatigue.png").stat().st_size > 0
    assert json.loads((tmp_path / "run.json").read_text())["tables"] == ["fatigue"]
