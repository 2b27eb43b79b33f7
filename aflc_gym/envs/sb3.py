"""stable-baselines3 ``VecEnv`` over the batched force-tracking env.

The physics runs as one batched call; only the list of per-environment info
dicts, which SB3's API requires, is built per environment.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv


class SB3VecEnv(VecEnv):
    """SB3 semantics: ``reset()`` returns observations only; at an episode's end
    ``step_wait`` returns the next episode's first observation and puts the
    last one in ``infos[i]["terminal_observation"]`` with
    ``infos[i]["TimeLimit.truncated"] = True``."""

    def __init__(self, env):
        self.env = env
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self._actions = None

    def reset(self):
        seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
        obs, _ = self.env.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        obs, reward, terminated, truncated, infos = self.env.step(self._actions)
        dones = terminated | truncated
        out = [{} for _ in range(self.num_envs)]
        if "final_obs" in infos:
            final = infos["final_obs"]
            for i in np.flatnonzero(infos["_final_obs"]):
                out[i] = {
                    "terminal_observation": final[i],
                    "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                }
        return obs, reward.astype(np.float32), dones, out

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        source = self.env if hasattr(self.env, attr_name) else self.env.config
        return [getattr(source, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        raise AttributeError("the batched environment shares one configuration; build a new env to change it")

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        if method_name == "render":
            return [None] * len(self._get_indices(indices))
        raise AttributeError(f"the batched environment has no per-environment method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))

    def _get_indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else indices
