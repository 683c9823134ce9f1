"""What every signal is, the log's own columns and the scaling of actions.

A stand's signals themselves (names, units, positions, bounds, roles) are not constants:
they are the stand's description, :class:`flatness.stand.Stand`, read from
``flatness/conf/stand/<name>.yaml``. Flatness is in I-units (``1 I = 1e-5`` relative
elongation difference, paper Eq. 1); positive is a long fibre (wave, loose), negative a
short fibre (tight).

Example:
    >>> import torch
    >>> from flatness.schema import scale_action, unscale_action
    >>> low, high = torch.tensor([0.0]), torch.tensor([4.0])
    >>> scale_action(torch.tensor([1.0]), low, high).tolist()
    [-0.5]
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


class ConfigError(ValueError):
    """A user-supplied configuration value is impossible; the message names the key."""


@dataclass(frozen=True)
class Signal:
    """One logged signal: column name in the per-step log, unit, physical range."""

    name: str
    unit: str
    low: float
    high: float
    description: str
    label: str = ""  # a short name for figures' axes; "" : the name

    @property
    def span(self) -> float:
        return self.high - self.low


# The target curve that the paper's Table 1 implies its mill ran at (tight edges, loose
# quarters: shape components (0, -1.7, 0, -1.4) I at the sensors of stand=paper). Under
# integral control the offsets that persist are the deadbands' (of either sign, coil by coil)
# and the one of the component without an actuator (the cubic), which is odd across the
# width, so flatness_4 below 0.5 I 99.5 % of the time (Table 1) needs a target below zero at
# the edges. ``mdp.target`` set to this curve reproduces the Table 1 flatness ranges
# (tests/test_plant.py); the calibration record is in docs/simulator.md.
TABLE1_TARGET: tuple[float, ...] = (-1.506612, 0.5032, 0.5032, -1.506612)

# Columns of every per-step log (historian format, docs/architecture.md); a stand's signals
# follow (flatness.stand.Stand.log_columns), other columns may follow them.
ID_COLUMNS: tuple[str, ...] = ("coil_id", "step", "time_s")
# Optional columns: the actual actuator positions beside the setpoints (needed by the
# ``markov`` mdp), named ``<actuator>_actual``.
ACTUAL_SUFFIX = "_actual"


def signal_of_column(name: str) -> str:
    """The signal a log column belongs to: an actual position ``<actuator>_actual`` to its
    actuator, any other column to itself."""
    return name[: -len(ACTUAL_SUFFIX)] if name.endswith(ACTUAL_SUFFIX) else name


def scale_action(action: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Map physical actions to ``[-1, 1]`` affinely by the bounds."""
    return 2.0 * (action - low) / (high - low) - 1.0


def unscale_action(scaled: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Map ``[-1, 1]`` to physical actions; the inverse of :func:`scale_action`."""
    return low + 0.5 * (scaled + 1.0) * (high - low)
