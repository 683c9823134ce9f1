"""Small helpers on the column dicts (name -> array) and row masks the checks pass around."""

from __future__ import annotations

import numpy as np


def _concat(a: dict[str, np.ndarray] | None, b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    if a is None:
        return b
    return {k: _cat(a[k], b[k]) for k in b}


def _cat(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Concatenate; columns whose kind differs between files (a time column as text in a
    CSV file, as datetimes in a Parquet file) become object arrays of what was shown."""
    if x.dtype.kind != y.dtype.kind and "M" in (x.dtype.kind, y.dtype.kind):
        x, y = _as_object(x), _as_object(y)
    return np.concatenate((x, y))


def _as_object(a: np.ndarray) -> np.ndarray:
    if a.dtype.kind == "M":
        whole_ms = (a.astype("datetime64[ns]").astype(np.int64) % 1_000_000 == 0).all()
        return np.datetime_as_string(a, unit="ms" if whole_ms else "auto").astype(object)
    return a.astype(object)


def _take(cols: dict[str, np.ndarray], index: np.ndarray | slice) -> dict[str, np.ndarray]:
    if isinstance(index, np.ndarray) and index.dtype == bool and index.all():
        return cols  # nothing removed: no copy
    return {k: v[index] for k, v in cols.items()}


def _removed_between(removed: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """For consecutive entries of ``idx``: is any ``removed`` row strictly between them?"""
    if len(idx) < 2:
        return np.zeros(0, dtype=bool)
    cum = np.cumsum(removed)
    return cum[idx[1:]] != cum[idx[:-1]]


def _exact_copies(cols: dict[str, np.ndarray], dup: np.ndarray) -> int:
    """How many of the ``dup`` rows repeat every value of the row before them."""
    i = np.flatnonzero(dup)
    if not len(i):
        return 0
    same = np.ones(len(i), dtype=bool)
    for k, v in cols.items():
        if not k.startswith("_"):
            same &= v[i] == v[i - 1]
    return int(same.sum())
