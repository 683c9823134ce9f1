"""Which networks each algorithm needs, which loss terms train what, and how often.

This is the one place that knows, per loss class, the optimiser groups (loss terms summed
into one objective, the parameters it trains, its learning rate) and which of them wait for
the policy delay; the trainer is then the same for every algorithm: sample a batch, call
:meth:`Updater.update`.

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

An algorithm is described by a mapping (``conf/algo/<name>.yaml``)::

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
from dataclasses import dataclass, field
from typing import Any

import hydra.utils
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.objectives import BCLoss, CQLLoss, IQLLoss, LossModule, SoftUpdate, TD3BCLoss

from flatness.models.networks import (
    check_network_args,
    make_actor,
    make_critics,
    make_tanh_normal_actor,
    make_value,
    scaled_action_spec,
)
from flatness.models.residual import ResidualParams, make_residual_actor
from flatness.objectives.model_based import ModelBasedParams
from flatness.objectives.sql import SQLLoss
from flatness.params import Params
from flatness.schema import ConfigError


@dataclass(frozen=True)
class Group:
    """One optimiser: the loss terms it minimises and the loss attributes it trains."""

    name: str
    terms: tuple[str, ...]
    params: tuple[str, ...]
    lr: str  # key of algo.optim
    delayed: bool = False  # every ``policy_delay``-th update instead of every update
    optional: bool = False  # present only for some options (e.g. CQL's Lagrange multiplier)


@dataclass(frozen=True)
class Recipe:
    """How to build and train one loss class."""

    loss_class: type
    actor: str  # "deterministic" or "tanh_normal"
    critics: int | str  # a count, or the loss option that holds it
    value: bool
    action_spec: str | None  # the keyword under which the loss takes the action spec
    groups: tuple[Group, ...]
    # loss term -> method computing it alone, so a delayed group costs nothing when not due
    methods: Mapping[str, str] = field(default_factory=dict)
    targets_delayed: bool = False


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


@dataclass
class OptimSettings(Params):
    """``algo.optim``: Adam's learning rate per group, weight decay, gradient clipping."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    alpha_lr: float = 3e-4
    weight_decay: float = 0.0
    max_grad_norm: float = 0.0  # 0: no clipping
    # fused Adam (one kernel for all tensors, where torch supports it) and one fused target
    # update; false: torch's default Adam and TorchRL's SoftUpdate (the same arithmetic)
    fused: bool = True

    def check_values(self, key: str) -> None:
        self.require_positive(key, "actor_lr", "critic_lr", "value_lr", "alpha_lr")
        for name in ("weight_decay", "max_grad_norm"):
            if getattr(self, name) < 0:
                raise self.error(key, name, "must be >= 0")


@dataclass
class UpdateParams(Params):
    """The scalar options of an algorithm config (``algo.gamma``, ``algo.tau``,
    ``algo.policy_delay``, ``algo.batch_size``): how each update is made."""

    gamma: float = 0.99
    tau: float = 0.005
    policy_delay: int = 2
    batch_size: int = 256

    def check_values(self, key: str) -> None:
        if not 0 <= self.gamma < 1:
            raise self.error(key, "gamma", "must be in [0, 1)")
        if not 0 < self.tau <= 1:
            raise self.error(key, "tau", "must be in (0, 1]")
        for name in ("policy_delay", "batch_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")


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

    @property
    def actor_kind(self) -> str:
        """``"deterministic"``, ``"tanh_normal"`` or ``"residual"``: the actor the loss
        trains (as ``policy.pt`` names it)."""
        return "residual" if self.residual is not None else self.recipe.actor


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
    """Check an algorithm config (a mapping as in ``conf/algo/``) once; an
    :class:`AlgoSpec` passes through unchanged."""
    if isinstance(algo, AlgoSpec):
        return algo
    if not isinstance(algo, Mapping | DictConfig):
        raise ConfigError(
            f"algo must be a mapping as in conf/algo/ (got {type(algo).__name__} {algo!r}); "
            "a shipped one by name: flatness.cli.config.shipped_algo(name)"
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


def build_algorithm(
    algo: AlgoSpec | Mapping | DictConfig,
    obs_stats: Mapping[str, Sequence[float]],
    action_dim: int = 4,
    on_nonfinite: str = "stop",
    device: str | torch.device = "cpu",
    base: torch.nn.Module | None = None,
) -> tuple[LossModule, Updater]:
    """The loss (with its networks, on ``device``) and its updater, from one reading of the
    config (``base``: the base controller of ``algo.residual``, see :func:`make_loss`).

    Example:
        >>> algo = {"name": "sql", "networks": {"hidden_sizes": [32, 32]},
        ...         "loss": {"_target_": "flatness.objectives.SQLLoss", "num_qvalue_nets": 4}}
        >>> loss, updater = build_algorithm(algo, {"mean": [0.0] * 4, "std": [1.0] * 4})
        >>> type(loss).__name__, loss.num_qvalue_nets, [g.name for g in updater.groups]
        ('SQLLoss', 4, ['critic', 'actor'])
    """
    spec = read_algo(algo)
    loss = make_loss(spec, obs_stats, action_dim, base).to(device)
    return loss, make_updater(loss, spec, on_nonfinite)


def make_loss(
    algo: AlgoSpec | Mapping | DictConfig,
    obs_stats: Mapping[str, Sequence[float]],
    action_dim: int = 4,
    base: torch.nn.Module | None = None,
) -> LossModule:
    """Build the networks and the loss of an algorithm config, with γ set.

    ``base``: with ``algo.residual``, the base controller the actor corrects (a module from
    observations to scaled setpoints, e.g. the learned MPC); None builds a stand-in
    (:class:`~flatness.models.residual.ZeroBase`), for checking a config.

    ``obs_stats`` (``{"mean": [...], "std": [...]}``, the train split's) sizes and feeds the
    networks' input normalisation. Actions are in ``[-1, 1]`` (see :mod:`flatness.models`).

    Example:
        >>> stats = {"mean": [0.0] * 4, "std": [1.0] * 4}
        >>> algo = {"name": "sql", "networks": {"hidden_sizes": [32, 32]},
        ...         "loss": {"_target_": "flatness.objectives.SQLLoss", "num_qvalue_nets": 4}}
        >>> loss = make_loss(algo, stats)
        >>> type(loss).__name__, loss.num_qvalue_nets
        ('SQLLoss', 4)
        >>> iql = {"name": "iql", "loss": {"_target_": "torchrl.objectives.IQLLoss"}}
        >>> type(make_loss(iql, stats)).__name__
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


def _fusable(params: list[torch.Tensor]) -> bool:
    """Whether torch's fused Adam takes these tensors (floating point, on CPU or CUDA)."""
    return all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)


class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's ``SoftUpdate`` (``target ← (1 − τ)·target + τ·source``) in one fused call.

    TorchRL's updater lerps one tensor at a time; this one gathers every target and source
    tensor and updates them with one ``torch._foreach_lerp_``: the same arithmetic, without
    a kernel launch per tensor. Tensors are gathered at each step, so moving the loss to
    another device or loading a state dict is safe.
    """

    def step(self) -> None:
        if not self.initialized:
            return super().step()
        targets, sources = [], []
        for key, source in self._sources.items():
            target = self._targets.get(f"target_{key}")
            for name, value in source.items(True, True):
                targets.append(target.get(name).data)
                sources.append(value.data)
        if any(t.requires_grad for t in targets):
            raise RuntimeError("the target parameter is part of a graph.")
        torch._foreach_lerp_(targets, sources, 1 - self.eps)


class NonFiniteError(FloatingPointError):
    """A loss term, a gradient or (``stepped``) a parameter after its step is NaN or inf."""

    def __init__(
        self, update: int, terms: Mapping[str, float], groups: Sequence[str], stepped: bool = False
    ):
        self.update, self.terms, self.groups = update, dict(terms), list(groups)
        names = "/".join(groups)
        if stepped:
            what = f"{names} parameters after the optimiser step"
            effect = "these parameters are unusable (not saved: the checkpoints before stay)"
        elif terms:
            what = ", ".join(f"{k} = {v}" for k, v in terms.items())
            effect = "no parameter was changed by it"
        else:
            what = f"gradients of the {names} parameters (the losses are finite)"
            effect = "no parameter was changed by it"
        skip = "" if stepped else ", or set train.on_nonfinite=skip to skip such batches"
        super().__init__(
            f"non-finite {what} at update {update}; {effect}. Lower the learning rates "
            f"(algo.optim.*) or clip gradients (algo.optim.max_grad_norm), check the data{skip}"
        )


class Updater:
    """One gradient update of any algorithm: the trainer's only contact with the loss.

    Each call of :meth:`update` computes the loss terms of the groups that are due (a
    delayed group every ``policy_delay``-th call, starting with the ``policy_delay``-th),
    back-propagates their sum once, steps those groups' optimisers and then the target
    networks (with the delayed groups for TD3-style losses, else every call).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> stats = {"mean": [0.0] * 4, "std": [1.0] * 4}
        >>> algo = {"name": "td3bc", "networks": {"hidden_sizes": [32, 32]},
        ...         "loss": {"_target_": "torchrl.objectives.TD3BCLoss"}}
        >>> updater = make_updater(make_loss(algo, stats), algo)
        >>> n = 64
        >>> batch = TensorDict({"observation": torch.randn(n, 4),
        ...     "action": torch.rand(n, 4) * 2 - 1, ("next", "observation"): torch.randn(n, 4),
        ...     ("next", "reward"): -torch.rand(n, 1),
        ...     ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        >>> sorted(updater.update(batch).keys())   # 1st update: critic only
        ['loss_qvalue', 'next_state_value', 'pred_value', 'target_value']
        >>> updater.due()                          # 2nd: critic, actor and targets
        ['critic', 'actor']
    """

    def __init__(
        self,
        loss: LossModule,
        recipe: Recipe,
        optim: OptimSettings,
        settings: UpdateParams,
        on_nonfinite: str = "stop",
    ) -> None:
        if on_nonfinite not in ("stop", "skip"):
            raise ConfigError(f"on_nonfinite must be 'stop' or 'skip', got {on_nonfinite!r}")
        self.on_nonfinite = on_nonfinite  # see update()
        self.loss = loss
        self.recipe = recipe
        self.policy_delay = settings.policy_delay
        self.max_grad_norm = optim.max_grad_norm
        self.groups: list[Group] = []
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self._params: dict[str, list[torch.Tensor]] = {}
        for group in recipe.groups:
            params = self._group_params(group)
            if not params:
                if group.optional:
                    continue
                raise RuntimeError(f"{type(loss).__name__} has no trainable {group.params}")
            self.groups.append(group)
            self._params[group.name] = params
            self.optimizers[group.name] = torch.optim.Adam(
                params,
                lr=getattr(optim, group.lr),
                weight_decay=optim.weight_decay,
                fused=optim.fused and _fusable(params),
            )
        has_targets = any(k.startswith("target_") for k, _ in loss.named_children())
        soft_update = ForeachSoftUpdate if optim.fused else SoftUpdate
        self.target_updater = soft_update(loss, tau=settings.tau) if has_targets else None
        self.steps = 0
        self.skipped = 0

    def _group_params(self, group: Group) -> list[torch.Tensor]:
        params = []
        for attr in group.params:
            value = getattr(self.loss, attr, None)
            if value is None:
                continue
            if isinstance(value, TensorDictBase):
                params += [p for p in value.values(True, True) if p.requires_grad]
            elif isinstance(value, torch.nn.Parameter) and value.requires_grad:
                params.append(value)
        return params

    def due(self, step: int | None = None) -> list[str]:
        """Names of the groups that update at ``step`` (default: the next update)."""
        step = self.steps if step is None else step
        delayed_due = (step + 1) % self.policy_delay == 0
        return [g.name for g in self.groups if delayed_due or not g.delayed]

    def _terms(self, batch: TensorDictBase, groups: list[Group]) -> dict[str, torch.Tensor]:
        needed = [t for g in groups for t in g.terms]
        if not self.recipe.methods:
            return dict(self.loss(batch).items())
        out: dict[str, torch.Tensor] = {}
        for term in needed:
            if term not in out:
                value, metadata = getattr(self.loss, self.recipe.methods[term])(batch)
                out[term] = value
                # diagnostics as batch means (TD3BCLoss returns per-sample values)
                out.update(
                    {
                        k: v.detach() if v.ndim == 0 else v.detach().float().mean()
                        for k, v in metadata.items()
                        if k != "td_error" and torch.is_tensor(v)
                    }
                )
        return out

    def update(self, batch: TensorDictBase) -> dict[str, torch.Tensor] | None:
        """One update on ``batch``; returns the detached scalar loss terms and diagnostics
        (every 0-d tensor the loss gives), or None for a batch skipped as non-finite.

        A non-finite loss term or gradient changes no parameter: with ``on_nonfinite =
        "stop"`` it raises :class:`NonFiniteError` naming the term (or the parameter group)
        and the update; with ``"skip"`` the batch is dropped, counted in ``skipped``, and
        the update counter still advances. A parameter left non-finite by its step raises
        in either mode. (Three checks, each one host sync, per update.)
        """
        names = set(self.due())
        groups = [g for g in self.groups if g.name in names]
        terms = self._terms(batch, groups)
        total = sum(terms[t] for g in groups for t in g.terms)
        params = [p for g in groups for p in self._params[g.name]]
        for g in groups:
            self.optimizers[g.name].zero_grad(set_to_none=True)
        bad_terms = {}
        if not torch.isfinite(total):
            bad_terms = {
                t: float(terms[t].detach())
                for g in groups
                for t in g.terms
                if not torch.isfinite(terms[t])
            }
            bad_groups = [g.name for g in groups]
        else:
            total.backward()
            bad_groups = []  # one fused check for all due groups; per group only to name one
            if not _finite_grads(params):
                bad_groups = [g.name for g in groups if not _finite_grads(self._params[g.name])]
        if bad_groups:
            if self.on_nonfinite == "stop":
                raise NonFiniteError(self.steps + 1, bad_terms, bad_groups)
            for g in groups:
                self.optimizers[g.name].zero_grad(set_to_none=True)
            self.skipped += 1
            self.steps += 1
            return None
        for g in groups:
            if self.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(self._params[g.name], self.max_grad_norm)
            self.optimizers[g.name].step()
        # finite gradients can still step a parameter to inf (a huge learning rate): that
        # cannot be undone, so it stops even under "skip" (the checkpoints before stay good)
        if not _all_finite(params):
            overflowed = [g.name for g in groups if not _all_finite(self._params[g.name])]
            raise NonFiniteError(self.steps + 1, {}, overflowed, stepped=True)
        if self.target_updater is not None and (
            not self.recipe.targets_delayed or any(g.delayed for g in groups)
        ):
            self.target_updater.step()
        self.steps += 1
        return {k: v.detach() for k, v in terms.items() if v.ndim == 0}

    def state_dict(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "skipped": self.skipped,
            **{k: o.state_dict() for k, o in self.optimizers.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.steps = int(state["steps"])
        self.skipped = int(state.get("skipped", 0))
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state[name])


def _all_finite(tensors: list[torch.Tensor]) -> bool:
    """Whether every tensor is finite, by the finiteness of their sums (one host sync).

    A NaN or inf anywhere makes its sum non-finite; only finite values so large that a sum
    overflows (beyond ~1e33 per element) would also count, and such weights are no better.
    Sums are ten times cheaper than a max-abs on this CPU (50 vs 550 µs per update).
    """
    if not tensors:
        return True
    return bool(torch.isfinite(torch.stack([t.detach().sum() for t in tensors])).all())


def _finite_grads(params: list[torch.Tensor]) -> bool:
    """Whether every gradient of ``params`` is finite."""
    return _all_finite([p.grad for p in params if p.grad is not None])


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
