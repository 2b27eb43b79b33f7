"""aflc-gym: batched PyTorch musculotendon models (Millard 2012, AFLC 1, AFLC 2)
behind a Gymnasium force-tracking environment."""

import gymnasium as _gym

from . import curves
from .drives import Stimulator
from .models import MODELS
from .params import MuscleParams
from .simulation import BACKENDS, Equilibrium, Trajectory, equilibrium, inverse_activation, simulate
from .envs import (
    ForceTrackingEnv,
    ForceTrackingVectorEnv,
    Plant,
    StimulationTrackingEnv,
    StimulationTrackingVectorEnv,
    make_sb3_vec_env,
)

__all__ = [
    "curves",
    "MODELS",
    "MuscleParams",
    "simulate",
    "Trajectory",
    "equilibrium",
    "Equilibrium",
    "inverse_activation",
    "Stimulator",
    "BACKENDS",
    "ForceTrackingEnv",
    "ForceTrackingVectorEnv",
    "StimulationTrackingEnv",
    "StimulationTrackingVectorEnv",
    "Plant",
    "make_sb3_vec_env",
]
__version__ = "0.2.0"

for _name in ("ForceTracking", "StimulationTracking"):
    if f"aflc_gym/{_name}-v0" not in _gym.registry:
        _gym.register(
            id=f"aflc_gym/{_name}-v0",
            entry_point=f"aflc_gym.envs:{_name}Env",
            vector_entry_point=f"aflc_gym.envs:{_name}VectorEnv",
        )
