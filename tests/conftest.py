import numpy as np
import pytest

import aflc_gym

DT = 1e-3


@pytest.fixture(scope="session")
def soleus():
    return aflc_gym.MuscleParams.cat_soleus()


@pytest.fixture(scope="session")
def random_trials(soleus):
    """Four random smooth trials (±4 mm, activation 0.02-1), 1 s at 1 kHz."""
    from aflc_gym.trials import random_trial

    rng = np.random.default_rng(2026)
    trials = [random_trial(rng, 1001, DT, soleus.reference_mt_length(), 0.004) for _ in range(4)]
    return np.stack([t[0] for t in trials], 1), np.stack([t[1] for t in trials], 1)
