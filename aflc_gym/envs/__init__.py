"""Gymnasium force-tracking environments (registered as ``aflc_gym/ForceTracking-v0``)."""
from .force_tracking import ForceTrackingEnv, ForceTrackingVectorEnv, make_sb3_vec_env
from .task import Plant, TaskConfig

__all__ = ["ForceTrackingEnv", "ForceTrackingVectorEnv", "make_sb3_vec_env", "Plant", "TaskConfig"]
