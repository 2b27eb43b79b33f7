import math

import numpy as np
import pytest

import aflc_gym

DT = 1e-3


def soleus_reference_length(params, stretch=1.03):
    """MT length with the fiber at l_opt and the tendon at ``stretch`` × l_s."""
    return params.optimal_fiber_length * math.cos(params.pennation_angle) + stretch * params.tendon_slack_length


@pytest.fixture(scope="session")
def soleus():
    return aflc_gym.MuscleParams.cat_soleus()


@pytest.fixture(scope="session")
def random_trials(soleus):
    """Four random smooth trials (±4 mm, activation 0.02-1), 1 s at 1 kHz."""
    from aflc_gym.trials import random_trial

    rng = np.random.default_rng(2026)
    trials = [random_trial(rng, 1001, DT, soleus_reference_length(soleus), 0.004) for _ in range(4)]
    return np.stack([t[0] for t in trials], 1), np.stack([t[1] for t in trials], 1)
