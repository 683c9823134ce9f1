"""K runs of SQL trained as one population: one batched update for all of them.

A sweep's runs that differ only in their seed or in a scalar such as α share every shape.
:class:`Population` takes K ordinary :class:`~flatness.objectives.SQLLoss` members, each
built and seeded as a lone run builds it (with its own :class:`~flatness.objectives.Updater`),
and stacks their parameters: the actors member-major (``[K, ...]``), the critics member ×
critic (``[K·N, ...]``). Every layer of every member is then one batched matrix product
(:mod:`flatness.models.functional`), and the fixed cost of each operation is paid once for K
members instead of K times. Nothing is shared between members but the arithmetic:

* each member has its own batch (``[K, batch]``, drawn from its own generator) and its own
  target-smoothing noise, drawn from its own random state exactly as its lone run draws it
  from torch's global generator (:class:`MemberRandom`);
* its own α, policy noise and noise clip (the population-able scalars,
  :data:`PER_MEMBER`): λ of Eq. 8 is normalised by the member's own mean |Q|; and its own
  learning rates (Adam's step is linear in the rate: one step at the largest, each member's
  slice scaled to its own);
* its own Adam state (Adam is elementwise: a stacked parameter's moments are the members'
  moments side by side) and its own non-finite checks: a member whose loss or gradient is
  not finite is stopped or skipped alone (``on_nonfinite``), the others go on.

The members' own parameters become views of the stacked ones, so a member's loss module
always holds its current weights: its policy, its evaluation and its checkpoint are those of
a lone run (:meth:`Population.sync` copies the stacked optimiser state back into the
member's own optimisers before a checkpoint is written). The losses are those of
:class:`~flatness.objectives.SQLLoss` with the mean reduction, computed for all members at
once; K single runs and one population of K give the same metrics within float tolerance
(``tests/test_population.py``).

What groups: :func:`population_blocker` says why a loss cannot join a population (a critic
or actor that is not a plain layer chain, prioritised weights, a base controller, gradient
clipping, which is per member a norm over its own parameters); such runs train alone.

This module holds :class:`Population` (the stacking, the stacked optimiser state, the update
and the per-member failure handling), :class:`MemberRandom`, :class:`PopulationStep` and
:func:`population_blocker`; the batched losses are
:class:`~flatness.training.population.losses.PopulationLosses`, which :class:`Population`
inherits.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from flatness.objectives import build_algorithm
    >>> algo = {"name": "sql", "networks": {"hidden_sizes": [16, 16]},
    ...         "loss": {"_target_": "flatness.objectives.SQLLoss", "num_qvalue_nets": 2}}
    >>> stats = {"mean": [0.0] * 4, "std": [1.0] * 4}
    >>> members = []
    >>> for seed in (0, 1, 2):
    ...     _ = torch.manual_seed(seed)
    ...     members.append(build_algorithm(algo, stats, 4))
    >>> population = Population([loss for loss, _ in members], [u for _, u in members])
    >>> n = 32
    >>> batch = TensorDict({"observation": torch.randn(3, n, 4),
    ...     "action": torch.rand(3, n, 4) * 2 - 1, ("next", "observation"): torch.randn(3, n, 4),
    ...     ("next", "reward"): -torch.rand(3, n, 1),
    ...     ("next", "done"): torch.zeros(3, n, 1, dtype=torch.bool),
    ...     ("next", "terminated"): torch.zeros(3, n, 1, dtype=torch.bool)}, [3, n])
    >>> out = population.update(batch)   # the first update: the critics only
    >>> out.terms["loss_qvalue"].shape, out.failed
    (torch.Size([3]), {})
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from flatness.objectives.sql import SQLLoss
from flatness.objectives.updater import NonFiniteError, Updater
from flatness.training.population.losses import PER_MEMBER, PopulationLosses

__all__ = ["PER_MEMBER", "MemberRandom", "Population", "PopulationStep", "population_blocker"]

_NETWORKS = ("actor_network", "qvalue_network")


def population_blocker(loss: Any, updater: Updater) -> str | None:
    """Why this loss cannot train in a population (None: it can)."""
    if type(loss) is not SQLLoss:
        return f"{type(loss).__name__} is not SQLLoss"
    if loss._critic_plan is None or loss._actor_plan is None:
        return "its critic or actor is not a plain layer chain (impl='batched')"
    if loss.reduction != "mean":
        return f"reduction={loss.reduction!r} (the population computes the mean)"
    if loss.bc_anchor != "logged":
        what = (
            "a base controller (algo.residual)"
            if loss.bc_anchor == "base"
            else ("a teacher's actions (algo.teacher)")
        )
        return f"it clones {what}"
    if loss.use_prioritized_weights is True:
        return "prioritised replay weights"
    if updater.max_grad_norm > 0:
        return "gradient clipping (algo.optim.max_grad_norm)"
    if updater.target_updater is None:
        return "it has no target networks"
    return None


@dataclass
class PopulationStep:
    """What one population update returns.

    Attributes:
        terms: loss term or diagnostic -> ``[K]`` detached values of the members that
            updated (the same names a lone run's :meth:`Updater.update` returns).
        updated: ``[K]`` bool: the members whose update was made (not skipped, not failed).
        failed: member index -> the :class:`NonFiniteError` that stops it.
    """

    terms: dict[str, torch.Tensor]
    updated: torch.Tensor
    failed: dict[int, NonFiniteError] = field(default_factory=dict)


class MemberRandom:
    """Each member's own stream of torch's global random numbers.

    A lone run draws its target-smoothing noise (and its evaluation's random numbers) from
    torch's global generators. Here each member keeps the states those generators would have
    in its lone run (:meth:`capture` takes them): :meth:`noise` draws from the member's
    state on the training device, :meth:`use` makes the member's states torch's global ones
    for a block of code (an evaluation, a checkpoint) and keeps what that block drew.
    """

    def __init__(self, states: Sequence[dict[str, torch.Tensor]], device: torch.device) -> None:
        self.device = torch.device(device)
        self.cuda = self.device.type == "cuda"
        self.generators, self.cpu = [], []
        for state in states:
            g = torch.Generator(device=self.device)
            g.set_state(state["cuda" if self.cuda else "cpu"])
            self.generators.append(g)
            self.cpu.append(state["cpu"] if self.cuda else None)

    @staticmethod
    def capture(device: torch.device) -> dict[str, torch.Tensor]:
        """The global generators' states (what a member starts from)."""
        state = {"cpu": torch.get_rng_state()}
        if torch.device(device).type == "cuda":
            state["cuda"] = torch.cuda.get_rng_state(torch.device(device))
        return state

    def noise(self, k: int, shape: Sequence[int]) -> torch.Tensor:
        return torch.randn(*shape, generator=self.generators[k], device=self.device)

    @contextmanager
    def use(self, k: int):
        saved = self.capture(self.device)
        self._set_global(self.cpu[k] if self.cuda else self.generators[k].get_state(), k)
        try:
            yield
        finally:
            now = self.capture(self.device)
            if self.cuda:
                self.cpu[k] = now["cpu"]
                self.generators[k].set_state(now["cuda"])
            else:
                self.generators[k].set_state(now["cpu"])
            torch.set_rng_state(saved["cpu"])
            if self.cuda:
                torch.cuda.set_rng_state(saved["cuda"], self.device)

    def _set_global(self, cpu: torch.Tensor, k: int) -> None:
        torch.set_rng_state(cpu)
        if self.cuda:
            torch.cuda.set_rng_state(self.generators[k].get_state(), self.device)


def _leaves(td: TensorDictBase) -> list[tuple[Any, torch.Tensor]]:
    return list(td.items(True, True))


class Population(PopulationLosses):
    """K SQL members updated as one (see the module docstring).

    Args:
        losses: the members' :class:`~flatness.objectives.SQLLoss` modules, all of the same
            architecture, N, loss function, aggregation, γ and policy delay.
        updaters: their :class:`~flatness.objectives.Updater` (the optimiser settings, the
            policy delay, ``on_nonfinite``, the update count; their optimiser states are
            read once here and written back by :meth:`sync`).
        random_states: each member's global random states, as :meth:`MemberRandom.capture`
            takes them where its lone run would start training (default: the current ones
            for every member).
    """

    def __init__(
        self,
        losses: Sequence[SQLLoss],
        updaters: Sequence[Updater],
        random_states: Sequence[dict[str, torch.Tensor]] | None = None,
    ) -> None:
        if not losses or len(losses) != len(updaters):
            raise ValueError("a population needs one updater per loss, and at least one")
        for loss, updater in zip(losses, updaters, strict=True):
            why = population_blocker(loss, updater)
            if why is not None:
                raise ValueError(f"this loss cannot train in a population: {why}")
        self._check_alike(losses, updaters)
        self.losses, self.updaters = list(losses), list(updaters)
        first = losses[0]
        self.device = first.min_action.device
        self.n = first.num_qvalue_nets
        if random_states is None:
            random_states = [MemberRandom.capture(self.device)] * len(losses)
        self.random = MemberRandom(random_states, self.device)
        self.active = list(range(len(losses)))  # members still training, in stack order
        self.steps = updaters[0].steps
        self._stack()

    @staticmethod
    def _check_alike(losses: Sequence[SQLLoss], updaters: Sequence[Updater]) -> None:
        first, up = losses[0], updaters[0]
        same = ("num_qvalue_nets", "loss_function", "actor_q_aggregation", "bc_scale")
        for loss, updater in zip(losses[1:], updaters[1:], strict=True):
            for name in same:
                if getattr(loss, name) != getattr(first, name):
                    raise ValueError(f"population members differ in {name}")
            if updater.policy_delay != up.policy_delay or updater.steps != up.steps:
                raise ValueError("population members differ in policy delay or update count")
            if updater.on_nonfinite != up.on_nonfinite:
                raise ValueError("population members differ in on_nonfinite")
            for a, b in (
                (loss.actor_network_params, first.actor_network_params),
                (loss.qvalue_network_params, first.qvalue_network_params),
            ):
                if [(k, v.shape) for k, v in _leaves(a)] != [(k, v.shape) for k, v in _leaves(b)]:
                    raise ValueError("population members differ in their networks' shapes")
            if float(loss.value_estimator.gamma) != float(first.value_estimator.gamma):
                raise ValueError("population members differ in gamma")

    # ------------------------------------------------------------------ stacking
    def _stack(self) -> None:
        """Stack the active members' parameters and optimiser states; make the members'
        parameters views of the stacks."""
        members = [self.losses[k] for k in self.active]
        ups = [self.updaters[k] for k in self.active]
        self.params: dict[str, TensorDict] = {}
        for name in _NETWORKS:
            for prefix in ("", "target_"):
                attr = f"{prefix}{name}_params"
                tds = [getattr(m, attr) for m in members]
                self.params[attr] = self._stack_td(tds, critic=name == "qvalue_network")
        self.params_detached = self.params["qvalue_network_params"].detach()
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self._group_params: dict[str, list[torch.Tensor]] = {}
        self._lr_scales: dict[str, list[torch.Tensor]] = {}  # groups whose members' lr differ
        for group in ups[0].groups:
            attr = group.params[0]
            stacked = [p for p in self.params[attr].values(True, True) if p.requires_grad]
            member_opts = [u.optimizers[group.name] for u in ups]
            settings = self._adam_settings(group.name, member_opts)
            lrs = [mo.param_groups[0]["lr"] for mo in member_opts]
            if len(set(lrs)) > 1:  # one step at the largest, each member's slice rescaled
                settings["lr"] = max(lrs)
                scale = torch.tensor([lr / max(lrs) for lr in lrs], device=self.device)
                self._lr_scales[group.name] = [
                    scale.repeat_interleave(p.shape[0] // len(lrs)).view(-1, *[1] * (p.ndim - 1))
                    for p in stacked
                ]
            opt = torch.optim.Adam(stacked, **settings)
            self._load_state(opt, stacked, [u._params[group.name] for u in ups], member_opts)
            self.optimizers[group.name] = opt
            self._group_params[group.name] = stacked
        self.groups = ups[0].groups
        self.on_nonfinite = ups[0].on_nonfinite
        self.policy_delay = ups[0].policy_delay
        self.lerp_weight = 1 - ups[0].target_updater.eps
        self.targets = [
            (self.params[f"target_{n}_params"], self.params[f"{n}_params"]) for n in _NETWORKS
        ]
        self._scalars()

    @staticmethod
    def _adam_settings(name: str, member_opts: Sequence[torch.optim.Optimizer]) -> dict:
        """The members' Adam settings of group ``name``: alike but for the learning rate."""
        settings = [
            {k: v for k, v in mo.param_groups[0].items() if k != "params"} for mo in member_opts
        ]
        for other in settings[1:]:
            differ = sorted(k for k in other if k != "lr" and other[k] != settings[0][k])
            if differ:
                raise ValueError(f"population members' {name} optimisers differ in {differ}")
        return dict(settings[0])

    def _step(self, groups) -> None:
        """Adam on every group; a member's step scaled to its own learning rate where the
        members' differ (Adam's step is linear in lr)."""
        for g in groups:
            scales = self._lr_scales.get(g.name)
            if scales is None:
                self.optimizers[g.name].step()
                continue
            data = [p.data for p in self._group_params[g.name]]
            before = [d.clone() for d in data]
            self.optimizers[g.name].step()
            torch._foreach_sub_(data, before)
            torch._foreach_mul_(data, scales)
            torch._foreach_add_(data, before)

    def _stack_td(self, tds: list[TensorDictBase], critic: bool) -> TensorDict:
        """Leaves stacked into ``[K·N, ...]`` (critics, ``[N, ...]`` each) or ``[K, ...]``
        (actors); each member's leaf then shares the stacked storage."""
        out = TensorDict({}, [])
        for key, first in _leaves(tds[0]):
            values = [td.get(key) for td in tds]
            stacked = torch.stack([v.detach() for v in values])
            if critic:
                stacked = stacked.reshape(-1, *first.shape[1:])
            stacked = stacked.contiguous()
            if isinstance(first, torch.nn.Parameter):
                stacked = torch.nn.Parameter(stacked, requires_grad=first.requires_grad)
            out.set(key, stacked)
            rows = self.n if critic else None
            for i, v in enumerate(values):
                v.data = stacked.data[i * rows : (i + 1) * rows] if critic else stacked.data[i]
        return out

    def _load_state(self, opt, stacked, member_params, member_opts) -> None:
        """The stacked optimiser's state from the members' (empty before their first step)."""
        states = [mo.state for mo in member_opts]
        if not any(len(s) for s in states):
            return
        for j, p in enumerate(stacked):
            entries = [s[mp[j]] for s, mp in zip(states, member_params, strict=True)]
            state = {"step": entries[0]["step"].clone()}
            for name in ("exp_avg", "exp_avg_sq"):
                values = [e[name] for e in entries]
                join = torch.cat if values[0].ndim == p.ndim else torch.stack
                state[name] = join(values).contiguous()
            opt.state[p] = state

    # ------------------------------------------------------------------ the update
    def due(self) -> list[str]:
        delayed_due = (self.steps + 1) % self.policy_delay == 0
        return [g.name for g in self.groups if delayed_due or not g.delayed]

    def _per_member_sums(self, tensors: list[torch.Tensor]) -> torch.Tensor:
        """``[len(tensors), K]`` sums of each tensor's member slices."""
        k = len(self.active)
        return torch.stack([t.detach().reshape(k, -1).sum(1) for t in tensors])

    def update(self, batch: TensorDictBase) -> PopulationStep:
        """One update of every active member on its own rows of ``batch`` (``[K, B]``, in
        the order of :attr:`active`)."""
        names = set(self.due())
        groups = [g for g in self.groups if g.name in names]
        terms = self.qvalue_losses(batch)
        if "actor" in names:
            terms.update(self.actor_losses(batch))
        objective = sum(terms[t] for g in groups for t in g.terms)  # [K]
        params = [p for g in groups for p in self._group_params[g.name]]
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        objective.sum().backward()
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        checks = torch.cat([objective.detach().unsqueeze(0), self._per_member_sums(grads)])
        ok = torch.isfinite(checks).all(0).cpu()  # one host sync
        bad = [i for i in range(len(self.active)) if not ok[i]]
        failed: dict[int, NonFiniteError] = {}
        if bad:
            if self.on_nonfinite == "stop":
                for i in bad:
                    failed[self.active[i]] = self._error(i, terms, groups)
            keep = self._save_slices(bad, groups)
        self._step(groups)
        if bad:
            self._restore_slices(bad, keep, groups)
        stepped_ok = torch.isfinite(self._per_member_sums(params)).all(0).cpu()
        for i in range(len(self.active)):
            if not stepped_ok[i] and self.active[i] not in failed:
                names_ = [g.name for g in groups]
                failed[self.active[i]] = NonFiniteError(self.steps + 1, {}, names_, stepped=True)
        if any(g.delayed for g in groups):
            for target, source in self.targets:
                torch._foreach_lerp_(
                    [t.data for t in target.values(True, True)],
                    [s.data for s in source.values(True, True)],
                    self.lerp_weight,
                )
        self.steps += 1
        updated = torch.tensor([bool(ok[i]) for i in range(len(self.active))])
        for i, k in enumerate(self.active):
            self.updaters[k].steps = self.steps
            if not ok[i] and k not in failed:
                self.updaters[k].skipped += 1
        out = PopulationStep({k: v.detach() for k, v in terms.items()}, updated, failed)
        if failed:
            self.drop(list(failed))
        return out

    def _error(self, i, terms, groups) -> NonFiniteError:
        bad_terms = {
            t: float(terms[t][i].detach())
            for g in groups
            for t in g.terms
            if not torch.isfinite(terms[t][i])
        }
        if bad_terms:
            return NonFiniteError(self.steps + 1, bad_terms, [g.name for g in groups])
        bad_groups = []
        for g in groups:
            own = self._per_member_sums(
                [p.grad for p in self._group_params[g.name] if p.grad is not None]
            )
            if not torch.isfinite(own[:, i]).all():
                bad_groups.append(g.name)
        return NonFiniteError(self.steps + 1, {}, bad_groups or [g.name for g in groups])

    def _slices(self, i: int, groups) -> dict[tuple, torch.Tensor | None]:
        """Member ``i``'s slices of the parameters and Adam moments of ``groups`` (None: a
        moment not made yet, before the first step)."""
        out: dict[tuple, torch.Tensor | None] = {}
        k = len(self.active)
        for g in groups:
            opt = self.optimizers[g.name]
            for j, p in enumerate(self._group_params[g.name]):
                rows = p.shape[0] // k
                out[(g.name, j, "param")] = p.data[i * rows : (i + 1) * rows]
                for name in ("exp_avg", "exp_avg_sq"):
                    moment = opt.state.get(p, {}).get(name)
                    out[(g.name, j, name)] = (
                        None if moment is None else moment[i * rows : (i + 1) * rows]
                    )
        return out

    def _save_slices(self, bad: list[int], groups) -> dict[int, dict]:
        saved = {}
        for i in bad:
            saved[i] = {
                key: None if t is None else t.clone() for key, t in self._slices(i, groups).items()
            }
        return saved

    def _restore_slices(self, bad: list[int], saved: dict[int, dict], groups) -> None:
        """Undo the step for these members: parameters and moments as before (a moment
        made by this step is zero, as an optimiser that never stepped has none)."""
        for i in bad:
            for key, now in self._slices(i, groups).items():
                if now is None:
                    continue
                before = saved[i][key]
                if before is None:
                    now.zero_()
                else:
                    now.copy_(before)

    # ------------------------------------------------------------------ membership
    def sync(self) -> None:
        """Write the stacked optimiser state back into each active member's own optimisers
        (its parameters are views of the stacks already): a member's ``updater.state_dict()``
        is then that of its lone run."""
        k = len(self.active)
        for group in self.groups:
            opt = self.optimizers[group.name]
            for i, m in enumerate(self.active):
                member_opt = self.updaters[m].optimizers[group.name]
                for p, mp in zip(
                    self._group_params[group.name],
                    self.updaters[m]._params[group.name],
                    strict=True,
                ):
                    if p not in opt.state:
                        continue
                    rows = p.shape[0] // k
                    state = opt.state[p]
                    member_opt.state[mp] = {
                        "step": state["step"].clone(),
                        **{
                            n: state[n][i * rows : (i + 1) * rows].clone()
                            for n in ("exp_avg", "exp_avg_sq")
                        },
                    }

    def drop(self, members: Sequence[int]) -> None:
        """Take members out of the population (a failed one): the others are stacked anew.
        A dropped member keeps its last parameters (views of the old stacks)."""
        self.sync()
        for m in members:
            loss = self.losses[m]
            for name in _NETWORKS:  # give it storage of its own
                for prefix in ("", "target_"):
                    for _, v in _leaves(getattr(loss, f"{prefix}{name}_params")):
                        v.data = v.data.clone()
        self.active = [k for k in self.active if k not in set(members)]
        if self.active:
            self._stack()

    def member_terms(self, step: PopulationStep) -> dict[int, dict[str, torch.Tensor] | None]:
        """The step's terms per member index, as its lone run's update returns them (None:
        skipped or failed)."""
        out = {}
        for i, k in enumerate(self.active_before(step)):
            out[k] = {n: v[i] for n, v in step.terms.items()} if step.updated[i] else None
        return out

    def active_before(self, step: PopulationStep) -> list[int]:
        return sorted(set(self.active) | set(step.failed))
