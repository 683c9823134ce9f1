"""Losses: :class:`SQLLoss` and the baselines built on the same networks.

``build_algorithm`` builds any of sql, td3bc, cql, iql, bc from its ``flatness/conf/algo`` mapping:
the loss (``make_loss``) and the ``Updater`` that holds the optimisers and the policy delay
(``make_updater``), see :mod:`.recipes` (the recipes, the config) and :mod:`.updater` (the
update itself). FQE (:mod:`.fqe`) values a fixed policy on the log; model-based offline RL
(:mod:`.model_based`) adds the learned model's rollouts to the batches.

May import: the ground floor, ``plant``, ``data``, ``models`` and ``envs``; never
``evaluation``, ``training`` or above. Population training (K SQL runs as one batched
update) is :mod:`flatness.training.population`.
"""

from flatness.objectives.recipes import (
    RECIPES,
    AlgoSpec,
    build_algorithm,
    make_loss,
    make_updater,
    read_algo,
)
from flatness.objectives.sql import SQLLoss
from flatness.objectives.updater import NonFiniteError, OptimSettings, UpdateParams, Updater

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
