import pytest

from flatness import schema
from flatness.plant.simulate import simulate_log


@pytest.fixture(scope="session")
def default_log():
    """The default dataset's log: 100 coils x 1000 steps, seed 0 (what flatness-data rolls)."""
    return simulate_log(num_coils=100, coil_length=1000, seed=0)


@pytest.fixture(scope="session")
def table1_log():
    """The same mill and PI run at the target curve the paper's Table 1 implies."""
    return simulate_log(num_coils=100, coil_length=1000, seed=0, target=schema.TABLE1_TARGET)
