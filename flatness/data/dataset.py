"""The dataset: transitions memory-mapped on disk with a ``meta.json`` (its layout, split,
loading and integrity check; the caches that hold datasets are :mod:`flatness.cache`).

Layout of a dataset directory (docs/architecture.md)::

    <dir>/td/          TensorDict.memmap of the transitions (TorchRL offline layout),
                       train coils first, then val, then test (``meta["split_ranges"]``)
    <dir>/meta.json    stand (signals, bounds), mdp, split (coil ids), normalisation, hashes
    <dir>/report.json  what validation found and did (:mod:`flatness.data.validate`)
    <dir>/log.parquet  the simulated per-step log (embedded default only)

It is written by :func:`flatness.data.ingest.ingest`.

Observations and actions are stored in physical units; the normalisation statistics
(from the train split only) and the action bounds travel in ``meta.json`` so that the
modules can normalise internally and a policy takes and returns physical units.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDict

from flatness.cache import files_sha256
from flatness.schema import ConfigError

FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")


def check_split_fractions(fractions: Mapping[str, float], key: str = "data.split") -> None:
    """Fractions for train / val / test: each in [0, 1], summing to 1, train > 0."""
    if set(fractions) != set(SPLITS):
        raise ConfigError(f"{key} must have exactly the keys {SPLITS}, got {sorted(fractions)}")
    for name in SPLITS:
        value = fractions[name]
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1:
            raise ConfigError(f"{key}.{name} must be a number in [0, 1], got {value!r}")
    if fractions["train"] <= 0:
        raise ConfigError(f"{key}.train must be > 0, got {fractions['train']!r}")
    total = sum(fractions[s] for s in SPLITS)
    if abs(total - 1) > 1e-6:
        raise ConfigError(f"{key}: train + val + test must be 1, got {total:g}")


def split_coils(coil_ids: Sequence, fractions: Mapping[str, float], seed: int) -> dict[str, list]:
    """Deterministic split of coils (not transitions) into train / val / test.

    The coils are shuffled with ``seed`` and cut by the fractions (rounded; a non-zero
    val or test share gets at least one coil once there are 3 coils); no coil is in two
    splits.

    Example:
        >>> s = split_coils(list(range(10)), {"train": 0.8, "val": 0.1, "test": 0.1}, seed=0)
        >>> [len(s[k]) for k in ("train", "val", "test")]
        [8, 1, 1]
    """
    check_split_fractions(fractions)
    ids = sorted(coil_ids)
    order = np.random.default_rng(seed).permutation(len(ids))
    n = len(ids)

    def share(name: str) -> int:  # at least one coil for a non-zero share once n >= 3
        k = int(round(fractions[name] * n))
        return max(k, 1) if fractions[name] > 0 and n >= 3 else k

    n_val, n_test = share("val"), share("test")
    n_train = max(n - n_val - n_test, 1 if n else 0)
    n_val = min(n_val, n - n_train)
    n_test = n - n_train - n_val
    cut = {"train": order[:n_train], "val": order[n_train : n_train + n_val]}
    cut["test"] = order[n_train + n_val : n_train + n_val + n_test]
    return {k: sorted(ids[j] for j in v) for k, v in cut.items()}


def is_complete(path: Path) -> bool:
    """True for a finished dataset directory (atomic writes: meta.json comes last)."""
    return (Path(path) / "meta.json").is_file() and (Path(path) / "td").is_dir()


def verify_dataset(path: str | Path) -> str | None:
    """None if the stored transitions still hash to ``meta.json``'s ``content_hash``, else
    what is wrong (a file changed, cut short or unreadable since it was written)."""
    path = Path(path)
    try:
        meta = json.loads((path / "meta.json").read_text())
        td = TensorDict.load_memmap(path / "td")
        files = {key: td.get(key).filename for key in td.keys(True, True)}
        digest = files_sha256(files)
    except Exception as err:  # unreadable meta.json, missing or short memmap files, ...
        return f"cannot be read: {type(err).__name__}: {err}"
    if digest != meta.get("content_hash"):
        return f"its files hash to {digest[:19]}..., meta.json records {meta.get('content_hash')}"
    return None


def load_dataset(path: str | Path) -> tuple[TensorDict, dict[str, Any]]:
    """Open a dataset directory: memory-mapped transitions and the parsed ``meta.json``."""
    path = Path(path)
    if not is_complete(path):
        raise FileNotFoundError(
            f"{path} is not a flatness dataset (no meta.json and td/); build one with flatness-data"
        )
    meta = json.loads((path / "meta.json").read_text())
    return TensorDict.load_memmap(path / "td"), meta
