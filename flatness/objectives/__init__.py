"""Losses: :class:`SQLLoss` and the baselines built on the same networks.

``make_loss`` builds any of sql, td3bc, cql, iql, bc from its ``conf/algo`` mapping;
``make_updater`` holds the optimisers and the policy delay (:mod:`.recipes`).
"""

from flatness.objectives.recipes import (
    RECIPES,
    NonFiniteError,
    Updater,
    algo_defaults,
    make_loss,
    make_updater,
    read_algo,
)
from flatness.objectives.sql import SQLLoss

__all__ = [
    "RECIPES",
    "NonFiniteError",
    "SQLLoss",
    "Updater",
    "algo_defaults",
    "make_loss",
    "make_updater",
    "read_algo",
]
