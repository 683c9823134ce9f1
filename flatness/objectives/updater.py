"""The update machinery shared by every algorithm: optimiser groups, one update, its checks.

:class:`Updater` holds a loss's Adam optimisers (one per :class:`Group` of its
:class:`Recipe`), the policy delay and the target-network update
(:class:`ForeachSoftUpdate`, or TorchRL's ``SoftUpdate``); :meth:`Updater.update` is one
gradient update with its non-finite checks (:class:`NonFiniteError`). The settings it is
built from are :class:`OptimSettings` (``algo.optim``) and :class:`UpdateParams`
(``algo.gamma``, ``algo.tau``, ``algo.policy_delay``, ``algo.batch_size``).

Which groups each loss class has (``RECIPES``), reading an algorithm config and building
an updater from it (:func:`~flatness.objectives.recipes.make_updater`) are in
:mod:`flatness.objectives.recipes`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule, SoftUpdate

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
        >>> from flatness.objectives import make_loss, make_updater
        >>> stats = {"mean": [0.0] * 4, "std": [1.0] * 4}
        >>> algo = {"name": "td3bc", "networks": {"hidden_sizes": [32, 32]},
        ...         "loss": {"_target_": "torchrl.objectives.TD3BCLoss"}}
        >>> updater = make_updater(make_loss(algo, stats, 4), algo)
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
    Sums, because they cost far less than a max-abs over the same tensors (docs/results.md,
    "Costs stated in the code").
    """
    if not tensors:
        return True
    return bool(torch.isfinite(torch.stack([t.detach().sum() for t in tensors])).all())


def _finite_grads(params: list[torch.Tensor]) -> bool:
    """Whether every gradient of ``params`` is finite."""
    return _all_finite([p.grad for p in params if p.grad is not None])
