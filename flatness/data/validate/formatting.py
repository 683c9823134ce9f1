"""Values and times as the report shows them (numbers, None, text; ISO 8601 timestamps)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd


def _iso(value: np.datetime64) -> str:
    """ISO 8601 with at least seconds and milliseconds (more digits where they are)."""
    if np.isnat(value):
        return "NaT"
    ns = int(value.astype("datetime64[ns]").astype(np.int64))
    return str(np.datetime_as_string(value, unit="ms" if ns % 1_000_000 == 0 else "auto"))


def _shown(value: Any) -> Any:
    """A value as the report shows it: a number, None, or text (a timestamp as written)."""
    if isinstance(value, np.datetime64):
        return _iso(value)
    if isinstance(value, pd.Timestamp):
        return value.isoformat()
    if isinstance(value, np.float32 | np.float16):  # its shortest repr, not float64 noise
        return float(str(value)) if np.isfinite(value) else str(float(value))
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else str(float(value))
    if isinstance(value, np.generic):
        value = value.item()
    return value if value is None or isinstance(value, int | float) else str(value)


def format_time(seconds: float, is_datetime: bool) -> str:
    """A time in seconds as the report shows it: ISO 8601 (UTC) for a datetime column."""
    if not np.isfinite(seconds):
        return str(seconds)
    if is_datetime:
        return _iso(np.datetime64(int(round(seconds * 1e3)), "ms"))
    return f"{seconds:.6g} s"
