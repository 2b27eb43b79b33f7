"""aflc-gym: batched PyTorch musculotendon models (Millard 2012, AFLC 1, AFLC 2)."""
from . import curves
from .models import MODELS
from .params import MuscleParams
from .simulate import BACKENDS, Trajectory, simulate

__all__ = ["curves", "MODELS", "MuscleParams", "simulate", "Trajectory", "BACKENDS"]
__version__ = "0.1.0"
