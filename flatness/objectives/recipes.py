"""Which networks each algorithm needs, which loss terms train what, and how often.

This is the one place that knows, per loss class, the optimiser groups (loss terms summed
into one objective, the parameters it trains, its learning rate) and which of them wait for
the policy delay (``RECIPES``); the trainer is then the same for every algorithm: sample a
batch, call :meth:`Updater.update`. This module reads the algorithm config and builds the
loss and its updater; the update machinery itself (:class:`Updater`, :class:`NonFiniteError`,
:class:`ForeachSoftUpdate`, the :class:`Group` and :class:`Recipe` records, the settings
:class:`OptimSettings` and :class:`UpdateParams`) is in :mod:`flatness.objectives.updater`.

=========  ======================  ======================================  ==============
algorithm  loss class              optimiser groups (terms → parameters)   delayed
=========  ======================  ======================================  ==============
sql        SQLLoss                 critic: loss_qvalue → N critics;        actor, targets
                                   actor: loss_actor → actor
td3bc      torchrl TD3BCLoss       as sql (2 critics, first-critic actor)  actor, targets
cql        torchrl CQLLoss         critic: loss_qvalue + loss_cql;         none
                                   actor: loss_actor; alpha: loss_alpha;
                                   alpha_prime: loss_alpha_prime (Lagrange)
iql        torchrl IQLLoss         critic: loss_qvalue; value: loss_value;  none
                                   actor: loss_actor
bc         torchrl BCLoss          actor: loss_bc                          none
=========  ======================  ======================================  ==============

An algorithm is described by a mapping (``flatness/conf/algo/<name>.yaml``)::

    name: sql
    loss: {_target_: flatness.objectives.SQLLoss, num_qvalue_nets: 4, alpha: 20.0, ...}
    networks: {hidden_sizes: [256, 256], activation: relu}
    optim: {actor_lr: 3e-4, critic_lr: 3e-4, ...}
    gamma: 0.99
    tau: 0.005
    policy_delay: 2
    batch_size: 256

:func:`make_loss` builds the networks the loss class needs and the loss itself from
``loss._target_`` (any subclass of a class in the table works, e.g. your own variant of
``SQLLoss``); :func:`make_updater` builds the optimisers and the target-network updater;
:func:`build_algorithm` does both from one reading of the config (:func:`read_algo`, which
returns the checked :class:`AlgoSpec`).
"""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import hydra.utils
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.objectives import BCLoss, CQLLoss, IQLLoss, LossModule, TD3BCLoss

from flatness.controllers.residual import ResidualParams, make_residual_actor
from flatness.controllers.teacher import TeacherParams
from flatness.models.networks import (
    check_network_args,
    make_actor,
    make_critics,
    make_tanh_normal_actor,
    make_value,
    scaled_action_spec,
)
from flatness.objectives.model_based import ModelBasedParams
from flatness.objectives.sql import SQLLoss
from flatness.objectives.updater import Group, OptimSettings, Recipe, UpdateParams, Updater
from flatness.schema import ConfigError

__all__ = [
    "NETWORK_DEFAULTS",
    "RECIPES",
    "SETTING_KEYS",
    "AlgoSpec",
    "build_algorithm",
    "make_loss",
    "make_updater",
    "read_algo",
    "read_residual",
    "read_teacher",
    "recipe_for",
]

_CRITIC = Group("critic", ("loss_qvalue",), ("qvalue_network_params",), "critic_lr")
_TD3_GROUPS = (
    _CRITIC,
    Group("actor", ("loss_actor",), ("actor_network_params",), "actor_lr", True),
)
_TD3_METHODS = {"loss_qvalue": "qvalue_loss", "loss_actor": "actor_loss"}


def _td3_recipe(loss_class: type) -> Recipe:
    """TD3-style losses (SQL, TD3+BC): N critics, a delayed actor and delayed targets."""
    return Recipe(
        loss_class,
        "deterministic",
        "num_qvalue_nets",
        False,
        "action_spec",
        _TD3_GROUPS,
        _TD3_METHODS,
        targets_delayed=True,
    )


RECIPES: dict[str, Recipe] = {
    "sql": _td3_recipe(SQLLoss),
    "td3bc": _td3_recipe(TD3BCLoss),
    "cql": Recipe(
        CQLLoss,
        "tanh_normal",
        2,
        False,
        "action_spec",
        (
            Group("critic", ("loss_qvalue", "loss_cql"), ("qvalue_network_params",), "critic_lr"),
            Group("actor", ("loss_actor",), ("actor_network_params",), "actor_lr"),
            Group("alpha", ("loss_alpha",), ("log_alpha",), "alpha_lr", optional=True),
            Group(
                "alpha_prime",
                ("loss_alpha_prime",),
                ("log_alpha_prime",),
                "alpha_lr",
                optional=True,
            ),
        ),
    ),
    "iql": Recipe(
        IQLLoss,
        "tanh_normal",
        "num_qvalue_nets",
        True,
        None,
        (
            Group("critic", ("loss_qvalue",), ("qvalue_network_params",), "critic_lr"),
            Group("value", ("loss_value",), ("value_network_params",), "value_lr"),
            Group("actor", ("loss_actor",), ("actor_network_params",), "actor_lr"),
        ),
    ),
    "bc": Recipe(
        BCLoss,
        "deterministic",
        0,
        False,
        None,
        (Group("actor", ("loss_bc",), ("actor_network_params",), "actor_lr"),),
    ),
}


SETTING_KEYS = (
    "name",
    "loss",
    "networks",
    "optim",
    "gamma",
    "tau",
    "policy_delay",
    "batch_size",
    "model_based",
    "residual",
    "teacher",
)
NETWORK_DEFAULTS = {"hidden_sizes": [256, 256], "activation": "relu"}


@dataclass(frozen=True)
class AlgoSpec:
    """An algorithm config, checked once (:func:`read_algo`): everything the loss, its
    networks and its updater are built from."""

    name: str
    loss: dict[str, Any]  # ``_target_`` and the loss's options
    recipe: Recipe
    networks: dict[str, Any]  # hidden_sizes, activation (defaults filled in)
    optim: OptimSettings
    update: UpdateParams
    config: dict[str, Any]  # the plain mapping it was read from
    model_based: ModelBasedParams | None = None  # MOPO-style model rollouts beside the log
    residual: ResidualParams | None = None  # a bounded correction on a base controller
    teacher: TeacherParams | None = None  # a controller the actor is distilled from

    trained = True  # by gradient updates, on batches of ``update.batch_size``

    @property
    def actor_kind(self) -> str:
        """``"deterministic"``, ``"tanh_normal"`` or ``"residual"``: the actor the loss
        trains (as ``policy.pt`` names it)."""
        return "residual" if self.residual is not None else self.recipe.actor

    @property
    def batch_size(self) -> int:
        return self.update.batch_size

    @property
    def mpc_designs(self) -> tuple[tuple[str, Any], ...]:
        """The learned MPCs a run designs for it (the base of ``algo.residual``, the teacher
        of ``algo.teacher``), each with the setting that asks for it."""
        out = []
        if self.residual is not None:
            out.append(("algo.residual.base=mpc", self.residual.mpc))
        if self.teacher is not None:
            out.append(("algo.teacher.base=mpc", self.teacher.mpc))
        return tuple(out)


def _plain(cfg: Mapping | DictConfig) -> dict[str, Any]:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in cfg.items()}


def recipe_for(loss_class: type) -> Recipe:
    """The recipe of ``loss_class`` or of the nearest of its bases that has one."""
    for cls in loss_class.__mro__:
        for recipe in RECIPES.values():
            if recipe.loss_class is cls:
                return recipe
    known = ", ".join(
        f"{r.loss_class.__module__}.{r.loss_class.__name__}" for r in RECIPES.values()
    )
    raise ConfigError(
        f"algo.loss._target_: {loss_class.__name__} is not one of the supported losses "
        f"({known}) nor a subclass of one"
    )


def read_algo(algo: AlgoSpec | Mapping | DictConfig) -> AlgoSpec:
    """Check an algorithm config (a mapping as in ``flatness/conf/algo/``) once; an
    :class:`AlgoSpec` passes through unchanged."""
    if isinstance(algo, AlgoSpec):
        return algo
    if not isinstance(algo, Mapping | DictConfig):
        raise ConfigError(
            f"algo must be a mapping as in flatness/conf/algo/ "
            f"(got {type(algo).__name__} {algo!r}); "
            "a shipped one by name: flatness.cli.compose.shipped_algo(name)"
        )
    cfg = _plain(algo)
    unknown = sorted(set(cfg) - set(SETTING_KEYS))
    if unknown:
        raise ConfigError(f"algo: unknown key(s) {unknown}; known: {list(SETTING_KEYS)}")
    loss = cfg.get("loss")
    if not isinstance(loss, Mapping) or "_target_" not in loss:
        raise ConfigError("algo.loss must be a mapping with a _target_ (the loss class)")
    try:
        loss_class = hydra.utils.get_class(loss["_target_"])
    except Exception as err:  # hydra wraps import errors in several types
        raise ConfigError(f"algo.loss._target_: cannot import {loss['_target_']!r}: {err}") from err
    recipe = recipe_for(loss_class)
    networks = {**NETWORK_DEFAULTS, **(cfg.get("networks") or {})}
    unknown = sorted(set(networks) - set(NETWORK_DEFAULTS))
    if unknown:
        raise ConfigError(
            f"algo.networks: unknown key(s) {unknown}; known: hidden_sizes, activation"
        )
    check_network_args(networks["hidden_sizes"], networks["activation"])
    fields = UpdateParams.__dataclass_fields__
    residual = read_residual(cfg, loss_class)
    if residual is not None:  # by default a residual stays near its base, within its room
        loss = {"bc_anchor": "base", "bc_scale": 2.0 * residual.bound, **loss}
    teacher = read_teacher(cfg, loss_class, residual)
    if teacher is not None:  # by default the actor clones the teacher, not the log
        loss = {"bc_anchor": "teacher", **loss}
    return AlgoSpec(
        name=str(cfg.get("name", "")),
        loss=dict(loss),
        recipe=recipe,
        networks=networks,
        optim=OptimSettings.from_dict(cfg.get("optim"), "algo.optim"),
        update=UpdateParams.from_dict({k: cfg[k] for k in fields if k in cfg}, "algo"),
        config=cfg,
        model_based=(
            None
            if cfg.get("model_based") is None
            else ModelBasedParams.from_dict(cfg["model_based"], "algo.model_based")
        ),
        residual=residual,
        teacher=teacher,
    )


def read_residual(cfg: Mapping[str, Any], loss_class: type) -> ResidualParams | None:
    """``algo.residual``: checked, for a loss that can train a residual actor (SQLLoss: SQL,
    TD3+BC with ``actor_q_aggregation=first``, their model-based variants)."""
    if cfg.get("residual") is None:
        return None
    if not issubclass(loss_class, SQLLoss):
        raise ConfigError(
            f"algo.residual trains a deterministic actor with flatness.objectives.SQLLoss "
            f"(algo=sql, mopo_sql, mopo_td3bc or residual_sql), not {loss_class.__name__}; "
            "remove algo.residual or use one of those"
        )
    return ResidualParams.from_dict(cfg["residual"], "algo.residual")


def read_teacher(
    cfg: Mapping[str, Any], loss_class: type, residual: ResidualParams | None
) -> TeacherParams | None:
    """``algo.teacher``: checked, for SQLLoss (its ``bc_anchor="teacher"`` clones the
    teacher's action) and not beside ``algo.residual`` (a residual keeps its base at run
    time; a distilled actor replaces it)."""
    if cfg.get("teacher") is None:
        return None
    if not issubclass(loss_class, SQLLoss):
        raise ConfigError(
            f"algo.teacher distils a controller into a deterministic actor with "
            f"flatness.objectives.SQLLoss (algo=mpc_sql), not {loss_class.__name__}; "
            "remove algo.teacher or use algo=mpc_sql"
        )
    if residual is not None:
        raise ConfigError(
            "algo.teacher and algo.residual exclude each other: a residual corrects its base "
            "at every step, a distilled actor replaces its teacher; remove one of them"
        )
    return TeacherParams.from_dict(cfg["teacher"], "algo.teacher")


def build_algorithm(
    algo: AlgoSpec | Mapping | DictConfig,
    obs_stats: Mapping[str, Sequence[float]],
    action_dim: int,
    on_nonfinite: str = "stop",
    device: str | torch.device = "cpu",
    base: torch.nn.Module | None = None,
) -> tuple[LossModule, Updater]:
    """The loss (with its networks, on ``device``) and its updater, from one reading of the
    config (``base``: the base controller of ``algo.residual``, see :func:`make_loss`).

    Example:
        >>> algo = {"name": "sql", "networks": {"hidden_sizes": [32, 32]},
        ...         "loss": {"_target_": "flatness.objectives.SQLLoss", "num_qvalue_nets": 4}}
        >>> loss, updater = build_algorithm(algo, {"mean": [0.0] * 4, "std": [1.0] * 4}, 4)
        >>> type(loss).__name__, loss.num_qvalue_nets, [g.name for g in updater.groups]
        ('SQLLoss', 4, ['critic', 'actor'])
    """
    spec = read_algo(algo)
    loss = make_loss(spec, obs_stats, action_dim, base).to(device)
    return loss, make_updater(loss, spec, on_nonfinite)


def make_loss(
    algo: AlgoSpec | Mapping | DictConfig,
    obs_stats: Mapping[str, Sequence[float]],
    action_dim: int,
    base: torch.nn.Module | None = None,
) -> LossModule:
    """Build the networks and the loss of an algorithm config, with γ set.

    ``base``: with ``algo.residual``, the base controller the actor corrects (a module from
    observations to scaled setpoints, e.g. the learned MPC); None builds a stand-in
    (:class:`~flatness.controllers.residual.ZeroBase`), for checking a config.

    ``obs_stats`` (``{"mean": [...], "std": [...]}``, the train split's) sizes and feeds the
    networks' input normalisation. Actions are in ``[-1, 1]`` (see :mod:`flatness.models`).

    Example:
        >>> stats = {"mean": [0.0] * 4, "std": [1.0] * 4}
        >>> algo = {"name": "sql", "networks": {"hidden_sizes": [32, 32]},
        ...         "loss": {"_target_": "flatness.objectives.SQLLoss", "num_qvalue_nets": 4}}
        >>> loss = make_loss(algo, stats, 4)
        >>> type(loss).__name__, loss.num_qvalue_nets
        ('SQLLoss', 4)
        >>> iql = {"name": "iql", "loss": {"_target_": "torchrl.objectives.IQLLoss"}}
        >>> type(make_loss(iql, stats, 4)).__name__
        'IQLLoss'
    """
    spec = read_algo(algo)
    recipe, net = spec.recipe, spec.networks
    loss_kwargs = {k: v for k, v in spec.loss.items() if k != "_target_"}
    build_actor = make_actor if recipe.actor == "deterministic" else make_tanh_normal_actor
    if spec.residual is not None:
        actor = make_residual_actor(
            obs_stats, action_dim, bound=spec.residual.bound, base=base, **net
        )
    else:
        actor = build_actor(obs_stats, action_dim, **net)
    networks: dict[str, Any] = {"actor_network": actor}
    n = recipe.critics
    if isinstance(n, str):
        option, n = n, loss_kwargs.get(n, _default_option(recipe.loss_class, n))
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"algo.loss.{option} must be an integer >= 1, got {n!r}")
    if n:
        networks["qvalue_network"] = make_critics(n, obs_stats, action_dim, **net)
    if recipe.value:
        networks["value_network"] = make_value(obs_stats, **net)
    if recipe.action_spec and recipe.action_spec not in loss_kwargs:
        networks[recipe.action_spec] = scaled_action_spec(action_dim)
    try:
        # networks cannot pass through Hydra's config merge: instantiate a partial, then call
        with warnings.catch_warnings():
            # TorchRL's BCLoss does not annotate the target parameters it never makes
            warnings.filterwarnings("ignore", "The name target_actor_network_params wasn't")
            loss = hydra.utils.instantiate(spec.loss, _partial_=True, _convert_="all")(**networks)
    except Exception as err:
        cause = err.__cause__ or err
        raise ConfigError(
            f"algo.loss ({spec.loss['_target_']}): {type(cause).__name__}: {cause}"
        ) from err
    if recipe.loss_class is not BCLoss:
        loss.make_value_estimator(gamma=spec.update.gamma)
    return loss


def _default_option(loss_class: type, name: str) -> Any:
    """A loss option's default value (SQLLoss's ``num_qvalue_nets=None`` means 4)."""
    default = inspect.signature(loss_class).parameters[name].default
    return 4 if default is None else default


def make_updater(
    loss: LossModule, algo: AlgoSpec | Mapping | DictConfig, on_nonfinite: str = "stop"
) -> Updater:
    """Optimisers and target updates for ``loss`` as the algorithm config asks.

    ``on_nonfinite``: ``"stop"`` or ``"skip"`` a batch whose loss or gradient is not
    finite (:meth:`Updater.update`).
    """
    spec = read_algo(algo)
    if not isinstance(loss, spec.recipe.loss_class):
        raise ConfigError(
            f"the loss is a {type(loss).__name__} but algo.loss._target_ is {spec.loss['_target_']}"
        )
    return Updater(loss, spec.recipe, spec.optim, spec.update, on_nonfinite)
