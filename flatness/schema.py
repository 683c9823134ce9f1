"""Signal names, units and physical bounds: the one source of truth.

The four flatness signals are the states of the paper (Deng et al. 2023, Table 1),
read at four reference points across the strip width, in I-units
(``1 I = 1e-5`` relative elongation difference, paper Eq. 1). Positive flatness is a
long fibre (wave, loose), negative a short fibre (tight).

The four actuators are the actions of the paper, in the units of its Table 1. Their
bounds are the range a policy may command; every config, validation rule and action
spec reads them from here. A mill with other ranges overrides them by name with the
root config key ``bounds`` (for example ``bounds.rolling_force_kN=[7000,7600]``),
checked by :func:`resolve_bounds`.

Example:
    >>> from flatness import schema
    >>> schema.ACTION_NAMES
    ('rolling_force_kN', 'wr_bending_kN', 'ir_bending_kN', 'roll_tilt_mm')
    >>> lo, hi = schema.action_bounds()
    >>> float(hi[0] - lo[0])
    392.0
"""

from __future__ import annotations

from collections.abc import Mapping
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

    @property
    def span(self) -> float:
        return self.high - self.low


FLATNESS = (
    Signal("flatness_1", "I", -4.5, 21.0, "flatness at reference point 1 (drive-side edge)"),
    Signal("flatness_2", "I", -10.0, 15.0, "flatness at reference point 2 (drive-side quarter)"),
    Signal("flatness_3", "I", -10.0, 7.5, "flatness at reference point 3 (operator-side quarter)"),
    Signal("flatness_4", "I", -20.0, 0.5, "flatness at reference point 4 (operator-side edge)"),
)
ACTUATORS = (
    Signal("rolling_force_kN", "kN", 7056.0, 7448.0, "rolling force"),
    Signal("wr_bending_kN", "kN", 65.0, 104.0, "work-roll bending force"),
    Signal("ir_bending_kN", "kN", 77.0, 180.0, "intermediate-roll bending force"),
    Signal("roll_tilt_mm", "mm", -0.01, 0.18, "roll-gap tilting (drive side open > 0)"),
)
SIGNALS: dict[str, Signal] = {s.name: s for s in FLATNESS + ACTUATORS}

FLATNESS_NAMES: tuple[str, ...] = tuple(s.name for s in FLATNESS)
ACTION_NAMES: tuple[str, ...] = tuple(s.name for s in ACTUATORS)
N_FLATNESS = len(FLATNESS)

# The default flatness target at the 4 sensors [I] (``mdp.target``): the one target of the
# reward, the observation and the simulated factory PI. Zero is the paper's goal (its Eq. 9).
DEFAULT_TARGET: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
# The target curve that the paper's Table 1 implies its mill ran at (tight edges, loose
# quarters: shape components (0, -1.7, 0, -1.4) I at the sensors). Under integral control
# the offsets that persist are the deadbands' (of either sign, coil by coil) and the one of
# the component without an actuator (the cubic), which is odd across the width, so flatness_4
# below 0.5 I 99.5 % of the time (Table 1) needs a target below zero at the edges.
# ``mdp.target`` set to this curve reproduces the Table 1 flatness ranges
# (tests/test_plant.py); the calibration record is in docs/simulator.md.
TABLE1_TARGET: tuple[float, ...] = (-1.506612, 0.5032, 0.5032, -1.506612)
N_ACTIONS = len(ACTUATORS)

# Columns of the per-step log (historian format, docs/architecture.md). Other columns may follow.
ID_COLUMNS: tuple[str, ...] = ("coil_id", "step", "time_s")
LOG_COLUMNS: tuple[str, ...] = ID_COLUMNS + FLATNESS_NAMES + ACTION_NAMES
# Optional columns: the actual actuator positions beside the setpoints (needed by the
# ``markov`` mdp), named ``<actuator>_actual``.
ACTUAL_SUFFIX = "_actual"
ACTUAL_NAMES: tuple[str, ...] = tuple(n + ACTUAL_SUFFIX for n in ACTION_NAMES)


def resolve_bounds(
    overrides: Mapping[str, object] | None = None, key: str = "bounds"
) -> dict[str, tuple[float, float]]:
    """Table 1 bounds with the user's overrides applied and checked.

    Args:
        overrides: ``{signal_name: [low, high]}``; names not in :data:`SIGNALS` are rejected.
        key: config key the overrides came from, used in error messages.

    Raises:
        ConfigError: unknown signal, not a pair of numbers, or ``low >= high``.
    """
    bounds = {name: (s.low, s.high) for name, s in SIGNALS.items()}
    for name, value in dict(overrides or {}).items():
        if value is None:  # keep Table 1
            continue
        if name not in SIGNALS:
            raise ConfigError(
                f"{key}.{name}: unknown signal; known signals are {', '.join(SIGNALS)}"
            )
        try:
            low, high = (float(v) for v in value)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise ConfigError(
                f"{key}.{name} must be a pair [low, high] of numbers, got {value!r}"
            ) from None
        if not low < high:
            raise ConfigError(
                f"{key}.{name}: low must be below high, got [{low}, {high}]; "
                f"Table 1 has [{SIGNALS[name].low}, {SIGNALS[name].high}]"
            )
        bounds[name] = (low, high)
    return bounds


def _bounds(
    names: tuple[str, ...],
    bounds: Mapping[str, tuple[float, float]] | None,
    dtype: torch.dtype,
) -> tuple[torch.Tensor, torch.Tensor]:
    b = bounds if bounds is not None else resolve_bounds()
    low = torch.tensor([b[n][0] for n in names], dtype=dtype)
    high = torch.tensor([b[n][1] for n in names], dtype=dtype)
    return low, high


def action_bounds(
    bounds: Mapping[str, tuple[float, float]] | None = None,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Low and high actuator bounds as tensors of shape ``[4]`` in physical units."""
    return _bounds(ACTION_NAMES, bounds, dtype)


def scale_action(action: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Map physical actions to ``[-1, 1]`` affinely by the bounds."""
    return 2.0 * (action - low) / (high - low) - 1.0


def unscale_action(scaled: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Map ``[-1, 1]`` to physical actions; the inverse of :func:`scale_action`."""
    return low + 0.5 * (scaled + 1.0) * (high - low)
