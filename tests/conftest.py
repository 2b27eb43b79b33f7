import os

# pytest-xdist workers share the cores: torch's default of one thread per core
# in every worker oversubscribes them, and its threads then wait on each other
# (two workers with 2 threads each ran a tetanic refit 11x slower than with 1).
# Set before torch is imported, so that subprocesses of the tests inherit it.
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    os.environ.setdefault(
        "OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    )

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import aflc_gym  # noqa: E402

torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", torch.get_num_threads())))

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


def pytest_collection_modifyitems(items):
    # Under pytest-xdist (the README's test command), the tests on a local
    # Ray cluster share one worker: two clusters at once would each start
    # nodes on the same two cores. Starting Ray is slow.
    for item in items:
        if "cluster" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("ray"))
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="module")
def cluster():
    """A local two-node Ray cluster (1 CPU each), this process connected as its driver."""
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    ray.init(address=c.address, log_to_driver=False)
    yield c
    ray.shutdown()
    c.shutdown()
