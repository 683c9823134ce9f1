import pytest

from flatness.plant.simulate import simulate_log


@pytest.fixture(scope="session")
def default_log():
    """The default dataset's log: 100 coils x 1000 steps, seed 0 (what flatness-data rolls)."""
    return simulate_log(num_coils=100, coil_length=1000, seed=0)
