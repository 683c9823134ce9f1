import pytest
import torch

from flatness import schema
from flatness.schema import ConfigError


def test_table1_ranges():
    b = schema.resolve_bounds()
    assert b["flatness_1"] == (-4.5, 21.0)
    assert b["flatness_4"] == (-20.0, 0.5)
    assert b["rolling_force_kN"] == (7056.0, 7448.0)
    assert b["roll_tilt_mm"] == (-0.01, 0.18)
    assert schema.LOG_COLUMNS[:3] == ("coil_id", "step", "time_s")
    assert len(schema.FLATNESS_NAMES) == len(schema.ACTION_NAMES) == 4


def test_bound_overrides_and_errors():
    b = schema.resolve_bounds({"rolling_force_kN": [7000, 7600]})
    assert b["rolling_force_kN"] == (7000.0, 7600.0)
    with pytest.raises(ConfigError, match=r"bounds.wr_bending_kN: low must be below high"):
        schema.resolve_bounds({"wr_bending_kN": [104, 65]})
    with pytest.raises(ConfigError, match=r"bounds.wr_bending_kN: low must be below high"):
        schema.resolve_bounds({"wr_bending_kN": [80, 80]})
    with pytest.raises(ConfigError, match=r"bounds.speed: unknown signal"):
        schema.resolve_bounds({"speed": [0, 1]})
    with pytest.raises(ConfigError, match=r"bounds.roll_tilt_mm must be a pair"):
        schema.resolve_bounds({"roll_tilt_mm": 3})


def test_action_scaling_roundtrip():
    low, high = schema.action_bounds()
    a = torch.stack([low, high, (low + high) / 2])
    s = schema.scale_action(a, low, high)
    assert torch.allclose(s[:, 0], torch.tensor([-1.0, 1.0, 0.0]))
    assert torch.allclose(schema.unscale_action(s, low, high), a)
