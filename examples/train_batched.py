"""Train PPO on 64 batched force-tracking envs (one tensor op per step).

    python examples/train_batched.py [TIMESTEPS]

A short run (default 50 000 steps, ~1 min on 2 cores) of stable-baselines3 PPO
on ``make_sb3_vec_env``; ``agents/train.py`` is the full trainer with
checkpoints and logs. Prints the mean |force - target| / f_o of the policy
before and after training, on the same held-out seed.
"""

import sys

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

import aflc_gym


def tracking_error(model, norm, seed=123, n=32):
    env = aflc_gym.ForceTrackingVectorEnv(n)
    obs, _ = env.reset(seed=seed)
    errors = []
    for _ in range(env.config.episode_steps - 1):
        action = model.predict(norm.normalize_obs(obs), deterministic=True)[0]
        obs, *_ = env.step(action)
        errors.append(np.abs(obs[:, 0] - obs[:, 1]))
    return float(np.mean(errors))


def main(timesteps: int = 50_000):
    env = VecNormalize(aflc_gym.make_sb3_vec_env(64), norm_reward=True, gamma=0.98)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=1024, gamma=0.98, seed=0, policy_kwargs={"net_arch": [64, 64]})
    before = tracking_error(model, env)
    model.learn(timesteps)
    after = tracking_error(model, env)
    print(f"mean |force - target| / f_o: {before:.3f} before, {after:.3f} after {timesteps} steps")
    return before, after


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 50_000)
