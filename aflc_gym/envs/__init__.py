"""Gymnasium tracking environments (registered as ``aflc_gym/ForceTracking-v0`` and
``aflc_gym/StimulationTracking-v0``)."""

from .force_tracking import (
    ForceTrackingEnv,
    ForceTrackingVectorEnv,
    StimulationTrackingEnv,
    StimulationTrackingVectorEnv,
    make_sb3_vec_env,
)
from .task import Plant, StimulationConfig, TaskConfig

__all__ = [
    "ForceTrackingEnv",
    "ForceTrackingVectorEnv",
    "StimulationTrackingEnv",
    "StimulationTrackingVectorEnv",
    "make_sb3_vec_env",
    "Plant",
    "StimulationConfig",
    "TaskConfig",
]
