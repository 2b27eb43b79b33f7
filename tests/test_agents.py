"""agents/: baselines hold a constant target, evaluate.py on a tiny suite, train.py --resume."""
import json
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "agents"))

import aflc_gym  # noqa: E402
import baselines  # noqa: E402
import evaluate  # noqa: E402
import train  # noqa: E402


def hold(controller, level=0.4, steps=200, n=4):
    """Track a constant target of ``level`` × the reachable force; mean |error| / f_o over the last half."""
    env = aflc_gym.ForceTrackingVectorEnv(n, episode_steps=steps)
    obs, _ = env.reset(seed=0)
    target = torch.full_like(env.state.target, level * env.state.target.max().item() / 0.8)
    env.state = env.state._replace(target=target)
    obs = aflc_gym.envs.task.observe(env.config, env.state).numpy()
    controller.reset(n)
    errors = []
    for _ in range(steps - 1):
        obs = env.step(controller(obs))[0]
        errors.append(np.abs(obs[:, 0] - obs[:, 1]))
    return float(np.mean(errors[steps // 2:]))


@pytest.mark.parametrize("controller,bound", [(baselines.PID(), 0.01), (baselines.FeedforwardPI(), 0.01)])
def test_feedback_controllers_hold_a_constant_target(controller, bound):
    assert hold(controller) < bound  # within 1 % of f_o once settled


def test_open_loop_baselines():
    obs = np.zeros((3, 10), np.float32)
    assert (baselines.Zero()(obs) == 0).all()
    assert np.allclose(baselines.Constant(0.3)(obs), 0.3)
    assert hold(baselines.Zero()) > 0.2


def test_evaluate_on_a_tiny_suite(tmp_path):
    rows = evaluate.evaluate([baselines.PID(), baselines.Zero()], seeds=(7,), episodes=2, out=tmp_path,
                             plants={"default": None}, displacements=(0.0, 8.0), targets=("sine",))
    assert [(c, p, d) for c, p, d, *_ in rows] == [("pid", "default", 0.0), ("pid", "default", 8.0),
                                                   ("zero", "default", 0.0), ("zero", "default", 8.0)]
    header = (tmp_path / "eval.csv").read_text().splitlines()[0]
    assert header == "controller,plant,displacement_mm,rmse_percent,effort"
    rmse = {(c, d): r for c, _, d, r, _ in rows}
    assert rmse[("pid", 0.0)] < 0.5 * rmse[("zero", 0.0)]
    assert {r[4] for r in rows if r[0] == "zero"} == {0.0}
    assert (tmp_path / "episodes_pid.png").exists()
    assert "| pid |" in evaluate.table(rows)


def test_resume_continues_with_the_same_optimiser_and_normaliser(tmp_path):
    flags = ["--num_envs", "8", "--n_steps", "16", "--batch_size", "64", "--n_epochs", "1", "--checkpoint_every", "128",
             "--physics_backend", "eager", "--net_arch", "16", "16", "--out", str(tmp_path)]
    args = train.parse(flags + ["--total_timesteps", "128"])
    env = train.make_env(args)
    model = train.new_model(args, env)
    model.learn(128)
    train.save_checkpoint(model, env, tmp_path)
    (tmp_path / "args.json").write_text(json.dumps({"algo": "ppo"}))
    # "Interrupt" here: a new process would start from the files alone.
    resumed, renv = train.load_checkpoint(args, tmp_path)
    assert resumed.num_timesteps == 128
    saved, loaded = model.policy.optimizer.state_dict(), resumed.policy.optimizer.state_dict()
    for key, state in saved["state"].items():
        for name, value in state.items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(loaded["state"][key][name])), name
    np.testing.assert_array_equal(renv.obs_rms.mean, env.obs_rms.mean)
    assert renv.obs_rms.count == env.obs_rms.count
    # The command line continues the same run to the new total.
    train.main(flags + ["--total_timesteps", "256", "--resume"])
    info = json.loads((tmp_path / "train_time.json").read_text())
    assert info["resumed_from"] == 128 and info["timesteps"] == 256
    after = pickle.loads((tmp_path / "vecnormalize.pkl").read_bytes())
    assert after.obs_rms.count > env.obs_rms.count
