import os

import pytest
import torch

from flatness import schema
from flatness.plant.simulate import simulate_log

# pytest -n K (pytest-xdist): K workers share the cores, each with its threads (and the
# commands a test starts inherit them through OMP_NUM_THREADS), not each with all of them.
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    _threads = max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))
    os.environ["OMP_NUM_THREADS"] = str(_threads)
    torch.set_num_threads(_threads)


@pytest.fixture(scope="session")
def default_log():
    """The default dataset's log: 100 coils x 1000 steps, seed 0 (what flatness-data rolls)."""
    return simulate_log(num_coils=100, coil_length=1000, seed=0)


@pytest.fixture(scope="session")
def table1_log():
    """The same mill and PI run at the target curve the paper's Table 1 implies."""
    return simulate_log(num_coils=100, coil_length=1000, seed=0, target=schema.TABLE1_TARGET)
