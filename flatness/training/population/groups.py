"""Which runs of a sweep train together: the runs whose configs differ only in
:data:`GROUPED_KEYS` form a group (:func:`group_key`), split into populations of at most
``max_members`` or into ``n_jobs`` parts (:func:`groups_of`). Plain mappings in, job
indices out: the launcher (``hydra/launcher=population``) hands each population to
:func:`flatness.training.population.train_population`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from flatness.training.settings import flat_config

# the keys in which the jobs of one population may differ (the rest must be equal)
GROUPED_KEYS = (
    "seed",
    "algo.loss.alpha",
    "algo.loss.policy_noise",
    "algo.loss.noise_clip",
    "algo.optim.actor_lr",
    "algo.optim.critic_lr",
)


def group_key(config: Mapping[str, Any]) -> str:
    """What the jobs of one population share: the resolved config (a plain mapping) without
    :data:`GROUPED_KEYS`.

    Example:
        >>> a = group_key({"seed": 0, "algo": {"name": "sql", "loss": {"alpha": 2.5}}})
        >>> a == group_key({"seed": 3, "algo": {"name": "sql", "loss": {"alpha": 20}}})
        True
        >>> a == group_key({"seed": 0, "algo": {"name": "td3bc", "loss": {"alpha": 2.5}}})
        False
    """
    flat = flat_config(dict(config))
    return repr(sorted((k, repr(v)) for k, v in flat.items() if k not in GROUPED_KEYS))


def groups_of(keys: list[str], max_members: int = 0, n_jobs: int = 1) -> list[list[int]]:
    """Job indices grouped by equal keys, in order; at most ``max_members`` per group, or,
    with ``max_members=0`` and ``n_jobs > 1``, each group split into ``n_jobs`` nearly equal
    parts (so that the populations side by side share the work).

    Example:
        >>> groups_of(["a", "b", "a", "a"], max_members=2)
        [[0, 2], [3], [1]]
        >>> groups_of(["a"] * 5, n_jobs=2)
        [[0, 1, 2], [3, 4]]
    """
    by_key: dict[str, list[int]] = {}
    for i, key in enumerate(keys):
        by_key.setdefault(key, []).append(i)
    out = []
    for members in by_key.values():
        if max_members > 0:
            size = max_members
        else:
            size = -(-len(members) // max(1, n_jobs))
        out += [members[j : j + size] for j in range(0, len(members), size)]
    return out
