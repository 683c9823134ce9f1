"""Losses: :class:`SQLLoss` and the baselines built on the same networks.

``build_algorithm`` builds any of sql, td3bc, cql, iql, bc from its ``conf/algo`` mapping:
the loss (``make_loss``) and the ``Updater`` that holds the optimisers and the policy delay
(``make_updater``), see :mod:`.recipes`.
"""

from flatness.objectives.recipes import (
    RECIPES,
    AlgoSpec,
    NonFiniteError,
    OptimSettings,
    UpdateParams,
    Updater,
    build_algorithm,
    make_loss,
    make_updater,
    read_algo,
)
from flatness.objectives.sql import SQLLoss

__all__ = [
    "RECIPES",
    "AlgoSpec",
    "NonFiniteError",
    "OptimSettings",
    "SQLLoss",
    "UpdateParams",
    "Updater",
    "build_algorithm",
    "make_loss",
    "make_updater",
    "read_algo",
]
