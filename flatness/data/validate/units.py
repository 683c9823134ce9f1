"""Unit hints: the power of ten that would put an actuator's values inside its bounds."""

from __future__ import annotations

import numpy as np


def unit_factor(values: np.ndarray, bounds: tuple[float, float]) -> float | None:
    """The power of ten that puts most ``values`` inside ``bounds``, None if none does (the
    closest to 1 among equals; 1 itself is not a candidate)."""
    lo, hi = bounds
    v = values[np.isfinite(values)]
    if not len(v):
        return None
    best, best_share = None, 0.5
    for k in sorted(range(-9, 10), key=lambda k: (abs(k), k)):
        if k == 0:
            continue
        share = float(np.mean((v * 10.0**k >= lo) & (v * 10.0**k <= hi)))
        if share > best_share:
            best, best_share = 10.0**k, share
    return best


def unit_hint(
    name: str, values: np.ndarray, bounds: tuple[float, float], current: float = 1.0
) -> str:
    """Suggest a unit factor when the offending values look like another unit."""
    factor = unit_factor(np.asarray(values, dtype=np.float64), bounds)
    if factor is None:
        return ""
    return f"{name} looks like it is in another unit: try data.units.{name}={current * factor:g}."


def stress_hint(name: str, unit: str, modulus_gpa: float) -> str:
    """What to check where a zone that reports tension stress reads outside its range."""
    return (
        f"{name} reports tension stress ({unit}), read as I at {modulus_gpa:g} GPa: the log is "
        "to hold each zone's deviation from the strip's mean tension (absolute tensions read "
        f"far outside the range: remove the mean); check data.units.{name} and "
        f"stand.zones.{name}.modulus_GPa."
    )
