"""A controller on a plant it was not designed for.

    python examples/custom_plant.py

The force-tracking task's nominal muscle is the AFLC 1 cat soleus; the plant
that actually makes the force here is the Millard model with a 20 % stiffer
tendon and 10 % more force. A PID controller (``agents/baselines.py``'s gains)
tracks the targets of 64 batched episodes; the printed RMSE is in % of the
nominal f_o.
"""

import sys
from pathlib import Path

import numpy as np

import aflc_gym
from aflc_gym.curves import TendonForceLengthCurve

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "agents"))
from baselines import PID, rollout  # noqa: E402

nominal = aflc_gym.MuscleParams.cat_soleus()
plant = aflc_gym.Plant(
    "millard",
    nominal.replace(
        max_isometric_force=22.0 * 1.1, tendon_force_length=TendonForceLengthCurve(stiffness_at_one_norm_force=36.0)
    ),
)
for name, p in (("nominal plant", None), ("custom plant", plant)):
    force, target, _ = rollout(PID(), seed=7, episodes=64, plant=p, displacement_mm=1.0)
    rmse = 100 * np.sqrt(np.mean((force - target) ** 2)) / nominal.max_isometric_force
    print(f"PID on the {name}: RMSE {rmse:.2f} % of f_o")
