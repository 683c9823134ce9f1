"""SQL, "stable Q-learning" (Deng et al. 2023, Sect. 4.3): TD3+BC with an ensemble of N critics.

The whole algorithm is this file, read top to bottom:

* **Policy evaluation** (paper Eq. 5). Every one of the N critics regresses on one shared
  target, the *minimum* over the N target critics at the target policy's smoothed action::

      y = r + γ (1 − terminated) · min_i Q̂_i(s', clip(π̂(s') + clip(ε, −c, c), low, high)),
      ε ~ N(0, σ²),  σ = policy_noise,  c = noise_clip

  ``loss_qvalue = Σ_i mean_batch ℓ(Q_i(s, a) − y)`` with ℓ = ``loss_function``. A coil end
  is *truncated*, not terminated, so it bootstraps (rolling goes on).

* **Policy improvement** (paper Eqs. 7–8). The actor maximises the *mean* of the N critics
  (TD3 and TD3+BC use the first critic only), normalised by its mean magnitude, while a
  behaviour-cloning term keeps it near the logged actions::

      Q̄(s, π(s)) = (1/N) Σ_i Q_i(s, π(s))                  (actor_q_aggregation="mean")
      λ = α / mean_batch |Q̄(s, π(s))|                     (detached: a scale, not a path)
      loss_actor = mean_batch [ −λ · Q̄(s, π(s)) + mean_dims (π(s) − a)² ]

  λ's normaliser is the batch mean of the magnitude of the aggregated value the actor
  maximises; with Q-values of one sign (here: every reward is ≤ 0) it equals the mean of
  |Q_i(s, π(s))| over the N critics and the batch. ``actor_q_aggregation="min"`` uses the
  ensemble minimum instead, ``"first"`` uses critic 0 only — with N = 2 that is TorchRL's
  ``TD3BCLoss`` exactly, so TD3+BC is a special case of this loss.

* **Defaults.** Where the paper fixes an option, the default is SQL's: N = 4 critics, α = 20
  (Table 2) and the mean over the critics for the actor. Everywhere else it is
  ``TD3BCLoss``'s (policy noise 0.2, noise clip 0.5, the smooth-L1 critic loss, target
  networks for actor and critics), so ``SQLLoss(actor, critic, num_qvalue_nets=2,
  alpha=2.5, actor_q_aggregation="first")`` is ``TD3BCLoss(actor, critic)`` with its own
  defaults. The paper's squared-error critic loss is set in ``flatness/conf/algo/sql.yaml``.

The critics are held as stacked functional parameters (leading dim N). For the networks of
:mod:`flatness.models.networks` they are evaluated straight from those parameters with one
batched matrix product per layer (``impl="batched"``, :mod:`flatness.models.functional`;
with the trainer's fused optimiser it trains faster than vmap on a CPU: docs/benchmarks.md,
"Training speed"), any other critic with TorchRL's ``vmap`` (``impl="vmap"``, the
reference; both give the same losses and gradients). Gradients of ``loss_qvalue`` reach
only the critics, those of ``loss_actor`` only the actor (the critics enter it with
detached parameters). The target networks follow by ``SoftUpdate``/``HardUpdate``, and how
often the actor and the targets update (the policy delay) is up to the training loop: see
:mod:`flatness.objectives.recipes`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Bounded, Composite, TensorSpec
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import (
    ValueEstimators,
    _cache_values,
    _vmap_func,
    dispatch_value_estimator,
    distance_loss,
)
from torchrl.objectives.value import ValueEstimatorBase

from flatness.models.functional import plan_of, run_plan


class SQLLoss(LossModule):
    r"""Stable Q-learning loss: TD3+BC whose actor maximises the mean of N critics.

    Args:
        actor_network (TensorDictModule): deterministic actor writing the action key; its
            output must lie in the action bounds (end it in tanh for ``[-1, 1]``).
        qvalue_network (TensorDictModule or list of them): Q(s, a) reading the observation
            and the action and writing ``"state_action_value"``. A list of N networks is
            stacked as the ensemble (each keeps its own initialisation); a single network
            is replicated N times with TorchRL's re-drawn weights.

    Keyword Args:
        action_spec (TensorSpec, optional): a ``Bounded`` spec of the action (or a
            ``Composite`` holding it). Exclusive with ``bounds``; if neither is given the
            actor's own ``spec`` is used, and it must be bounded.
        bounds (tuple, optional): ``(low, high)`` of the action.
        num_qvalue_nets (int, optional): N, the number of critics. Default: the length of
            the list of critics, or 4 (the paper's choice) for a single one.
        alpha (float): α of Eq. 8, the weight of the value term against behaviour cloning;
            0 is pure behaviour cloning. Default 20 (paper Table 2).
        policy_noise (float): std of the target-policy smoothing noise. Default 0.2.
        noise_clip (float): the noise is clipped to ``[-noise_clip, noise_clip]``. Default 0.5.
        loss_function (str): critic regression loss, ``"smooth_l1"`` (default, as
            ``TD3BCLoss``), ``"l2"`` (the paper's squared error, which
            ``flatness/conf/algo/sql.yaml`` sets) or ``"l1"``.
        actor_q_aggregation (str): what the actor maximises: ``"mean"`` over the critics
            (SQL, default), ``"min"`` over them, or ``"first"`` critic only (TD3+BC).
        bc_anchor (str): what the behaviour-cloning term pulls the actor's action towards:
            ``"logged"`` (default), the logged action (TD3+BC; in a model-based batch the
            logged rows only); ``"base"``, the action of the base controller that a residual
            actor writes beside its own (``base_action``,
            :class:`flatness.controllers.residual.ResidualNet`), on every row: the actor stays
            near the controller it corrects instead of near the log; ``"teacher"``, the
            action of a teacher controller at the batch's observation, which the batch
            carries (``teacher_action``: :mod:`flatness.controllers.teacher` labels every row,
            logged or model, with the learned MPC's action), on every row: the actor is
            distilled from the teacher, and the value term improves on it.
        bc_scale (float): the behaviour-cloning error is measured in units of ``bc_scale``
            (``((a - anchor) / bc_scale)²``). Default 1, the scaled action's units. A
            residual's room is its bound: with ``bc_scale`` = the bound (in scaled units) the
            term is 1 at the bound, so that α weighs the value against the residual's room as
            TD3+BC's α weighs it against the whole range (``algo.residual`` sets it so).
        delay_actor, delay_qvalue (bool): keep target copies of the actor / critics
            (default True; TD3's target networks).
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch.
        impl (str): how the networks are evaluated. ``"batched"``: straight from the
            stacked parameters with batched matrix products (networks of
            :mod:`flatness.models.networks` only); ``"vmap"``: TorchRL's generic ``vmap`` over
            the critic module (any critic; the reference); ``"auto"`` (default): batched
            when the critic allows it, else vmap. The chosen one is ``loss.impl``.
        deactivate_vmap (bool): with ``impl="vmap"``, evaluate the critics in a loop.
        use_prioritized_weights (bool or "auto"): weight the losses by the batch's
            ``priority_weight`` entry when present (prioritised replay).

    Outputs of :meth:`forward` (all scalars under ``reduction="mean"``): ``loss_actor``,
    ``loss_qvalue``, and the diagnostics ``bc_loss``, ``lmbd`` (λ), ``q_policy`` (mean of
    the aggregated Q at the policy's action), ``q_policy_spread`` (std of the N critics at
    the policy's action, batch mean: large where the policy leaves the data),
    ``q_data`` and ``q_data_spread`` (the same at the logged action) and ``target_value``
    (mean target y). The per-sample ``|Q_i − y|``, maximised over the critics, is written
    into the input tensordict at the ``priority`` key (``"td_error"``) for prioritised replay.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from flatness.models import make_actor, make_critics
        >>> from flatness.objectives import SQLLoss
        >>> _ = torch.manual_seed(0)
        >>> stats = {"mean": [0.0] * 4, "std": [1.0] * 4}
        >>> actor = make_actor(stats, action_dim=4, hidden_sizes=[64, 64])
        >>> critics = make_critics(4, stats, action_dim=4, hidden_sizes=[64, 64])
        >>> loss = SQLLoss(actor, critics, alpha=20.0)   # bounds: the actor's [-1, 1] spec
        >>> loss.make_value_estimator(gamma=0.99)
        >>> target_update = SoftUpdate(loss, tau=0.005)
        >>> n = 256
        >>> batch = TensorDict({
        ...     "observation": torch.randn(n, 4),
        ...     "action": torch.rand(n, 4) * 2 - 1,
        ...     ("next", "observation"): torch.randn(n, 4),
        ...     ("next", "reward"): -torch.rand(n, 1),
        ...     ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        ... }, [n])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_qvalue']
        >>> (out["loss_actor"] + out["loss_qvalue"]).backward()
        >>> batch["td_error"].shape
        torch.Size([256])
        >>> target_update.step()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads and writes; change them with :meth:`set_keys`.

        Attributes:
            action: the logged action and the actor's output. Default ``"action"``.
            state_action_value: the critics' output. Default ``"state_action_value"``.
            priority: where the per-sample TD error is written. Default ``"td_error"``.
            reward, done, terminated: read under ``"next"``.
            priority_weight: importance weights of prioritised replay.
            base_action: a residual actor's base action (``bc_anchor="base"``).
            teacher_action: the teacher's action in the batch (``bc_anchor="teacher"``).
        """

        action: NestedKey = "action"
        state_action_value: NestedKey = "state_action_value"
        priority: NestedKey = "td_error"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority_weight: NestedKey = "priority_weight"
        base_action: NestedKey = "base_action"
        teacher_action: NestedKey = "teacher_action"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    # Offline batches are independent transitions, not trajectories: one-step targets only.
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)
    AGGREGATIONS = ("mean", "min", "first")
    ANCHORS = ("logged", "base", "teacher")
    IMPLS = ("auto", "batched", "vmap")
    LOSS_FUNCTIONS = ("l2", "smooth_l1", "l1")
    out_keys = [
        "loss_actor",
        "loss_qvalue",
        "bc_loss",
        "lmbd",
        "q_policy",
        "q_policy_spread",
        "q_data",
        "q_data_spread",
        "target_value",
    ]

    actor_network: TensorDictModule
    qvalue_network: TensorDictModule
    actor_network_params: TensorDictParams
    qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule | list[TensorDictModule],
        *,
        action_spec: TensorSpec | None = None,
        bounds: tuple | None = None,
        num_qvalue_nets: int | None = None,
        alpha: float = 20.0,
        policy_noise: float = 0.2,
        noise_clip: float = 0.5,
        loss_function: str = "smooth_l1",
        actor_q_aggregation: str = "mean",
        bc_anchor: str = "logged",
        bc_scale: float = 1.0,
        delay_actor: bool = True,
        delay_qvalue: bool = True,
        reduction: str = "mean",
        deactivate_vmap: bool = False,
        use_prioritized_weights: str | bool = "auto",
        impl: str = "auto",
    ) -> None:
        critics = list(qvalue_network) if isinstance(qvalue_network, list | tuple) else None
        if num_qvalue_nets is None:
            num_qvalue_nets = len(critics) if critics is not None else 4
        self._check_args(
            num_qvalue_nets,
            alpha,
            policy_noise,
            noise_clip,
            loss_function,
            actor_q_aggregation,
            reduction,
            critics,
            impl,
        )
        self._check_bc(bc_anchor, bc_scale)
        super().__init__()
        self.bc_anchor, self.bc_scale = bc_anchor, float(bc_scale)
        self.use_prioritized_weights = use_prioritized_weights
        self._in_keys = None
        self.num_qvalue_nets = int(num_qvalue_nets)
        self.alpha = float(alpha)
        self.policy_noise = float(policy_noise)
        self.noise_clip = float(noise_clip)
        self.loss_function = loss_function
        self.actor_q_aggregation = actor_q_aggregation
        self.reduction = reduction
        self.delay_actor, self.delay_qvalue = delay_actor, delay_qvalue
        self.deactivate_vmap = deactivate_vmap

        for critic in critics if critics is not None else [qvalue_network]:
            self._check_critic(critic, actor_network)
        low, high = self._action_bounds(actor_network, action_spec, bounds)
        self._critic_plan, self._actor_plan = self._plans(
            impl, critics[0] if critics is not None else qvalue_network, actor_network
        )
        self.impl = "batched" if self._critic_plan is not None else "vmap"

        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        self.convert_to_functional(
            critics if critics is not None else qvalue_network,
            "qvalue_network",
            self.num_qvalue_nets,
            create_target_params=delay_qvalue,
        )
        if critics is not None and len(critics) == 1:
            # TensorDict.from_modules stacks a single module as a non-leaf view, which no
            # optimiser takes: hold it as leaf parameters like the N > 1 stack
            params = self.qvalue_network_params.unlock_()
            for key, value in list(params.items(True, True)):
                if isinstance(value, torch.Tensor) and not value.is_leaf:
                    params.set(key, torch.nn.Parameter(value.detach().clone()))
            params.lock_()
        device = next((p.device for p in self.parameters()), None)
        self.register_buffer("min_action", low.to(device) if device is not None else low)
        self.register_buffer("max_action", high.to(device) if device is not None else high)
        self._vmap_qvalue = _vmap_func(
            self.qvalue_network, randomness=self.vmap_randomness, pseudo_vmap=deactivate_vmap
        )

    # ---------------------------------------------------------------- construction checks
    @classmethod
    def _check_args(
        cls,
        n,
        alpha,
        policy_noise,
        noise_clip,
        loss_function,
        aggregation,
        reduction,
        critics,
        impl,
    ) -> None:
        if impl not in cls.IMPLS:
            raise ValueError(f"impl must be one of {cls.IMPLS}, got {impl!r}")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"num_qvalue_nets must be an integer >= 1, got {n!r}")
        if critics is not None and len(critics) != n:
            raise ValueError(
                f"num_qvalue_nets={n} but {len(critics)} critics were given; pass one network "
                "or a list of num_qvalue_nets networks"
            )
        for name, value in (
            ("alpha", alpha),
            ("policy_noise", policy_noise),
            ("noise_clip", noise_clip),
        ):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if loss_function not in cls.LOSS_FUNCTIONS:
            raise ValueError(
                f"loss_function must be one of {cls.LOSS_FUNCTIONS}, got {loss_function!r}"
            )
        if aggregation not in cls.AGGREGATIONS:
            raise ValueError(
                f"actor_q_aggregation must be one of {cls.AGGREGATIONS} ('mean' is SQL, "
                f"'first' is TD3+BC), got {aggregation!r}"
            )
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")

    @classmethod
    def _check_bc(cls, anchor, scale) -> None:
        if anchor not in cls.ANCHORS:
            raise ValueError(
                f"bc_anchor must be one of {cls.ANCHORS} ('base': a residual actor's base "
                f"controller; 'teacher': the batch's teacher_action), got {anchor!r}"
            )
        finite = isinstance(scale, int | float) and not isinstance(scale, bool)
        if not (finite and math.isfinite(scale) and scale > 0):
            raise ValueError(f"bc_scale must be a finite number > 0, got {scale!r}")

    def _check_critic(self, critic: TensorDictModule, actor: TensorDictModule) -> None:
        """A critic reads the action and an observation and writes the state-action value."""
        in_keys = list(getattr(critic, "in_keys", []))
        out_keys = list(getattr(critic, "out_keys", []))
        action = self.tensor_keys.action
        observations = [k for k in getattr(actor, "in_keys", []) if k in in_keys]
        if action not in in_keys or not observations:
            raise ValueError(
                f"the critic must read (observation, action): its in_keys are {in_keys}, the "
                f"actor reads {list(getattr(actor, 'in_keys', []))} and the action key is "
                f"{action!r}; build it e.g. as ValueOperator(net, in_keys=['observation', "
                "'action'])"
            )
        if self.tensor_keys.state_action_value not in out_keys:
            raise ValueError(
                f"the critic must write {self.tensor_keys.state_action_value!r}, its out_keys "
                f"are {out_keys}; or call set_keys(state_action_value=...) first"
            )

    def _plans(self, impl: str, critic: TensorDictModule, actor: TensorDictModule) -> tuple:
        """The critic's and actor's evaluation plans for ``impl="batched"`` (None: vmap)."""
        if impl == "vmap":
            return None, None
        critic_plan = plan_of(critic)
        action = self.tensor_keys.action
        if critic_plan is not None and action not in critic_plan.in_keys:
            critic_plan = None
        if critic_plan is None and impl == "batched":
            raise ValueError(
                "impl='batched' needs a critic built like flatness.models.make_critics (a "
                f"QValueNet of Linear and activation layers); got {type(critic).__name__} "
                f"around {type(getattr(critic, 'module', None)).__name__}; use impl='vmap'"
            )
        actor_plan = plan_of(actor) if critic_plan is not None else None
        if actor_plan is not None and list(getattr(actor, "out_keys", [])) != [action]:
            actor_plan = None  # an actor writing more than the action runs as a module
        return critic_plan, actor_plan

    def _action_bounds(self, actor, action_spec, bounds) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low, high)`` from ``bounds``, ``action_spec`` or the actor's own spec."""
        if action_spec is not None and bounds is not None:
            raise ValueError("give either action_spec or bounds, not both")
        if bounds is not None:
            low, high = (torch.as_tensor(b, dtype=torch.float32) for b in bounds)
        else:
            spec = action_spec if action_spec is not None else getattr(actor, "spec", None)
            if isinstance(spec, Composite):
                spec = spec.get(self.tensor_keys.action, None)
            if not isinstance(spec, Bounded):
                raise ValueError(
                    "SQLLoss needs a bounded action: the actor's spec is "
                    f"{type(spec).__name__ if spec is not None else 'missing'}; give the actor "
                    "a Bounded spec (e.g. Actor(net, spec=Bounded(-1, 1, shape=(4,)))), or pass "
                    "action_spec=Bounded(...) or bounds=(low, high)"
                )
            low, high = spec.space.low.float(), spec.space.high.float()
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()) or (low > high).any():
            raise ValueError(f"action bounds must be finite with low <= high, got {low}, {high}")
        return low, high

    # -------------------------------------------------------------------- TorchRL plumbing
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                value=self.tensor_keys.state_action_value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        self._in_keys = None

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams) -> None:
        """One-step TD target; ``gamma`` (default 0.99) is set here, e.g. ``gamma=0.99``."""
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, ValueEstimatorBase) or (
            isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase)
        ):
            return LossModule.make_value_estimator(self, value_type, **hyperparams)
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={
                "value": self.tensor_keys.state_action_value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            value_network=None,  # the next value is the target critics' min, computed here
            **hyperparams,
        )

    @property
    def in_keys(self):
        if self._in_keys is None:
            keys = [
                self.tensor_keys.action,
                ("next", self.tensor_keys.reward),
                ("next", self.tensor_keys.done),
                ("next", self.tensor_keys.terminated),
                *self.actor_network.in_keys,
                *[("next", k) for k in self.actor_network.in_keys],
                *self.qvalue_network.in_keys,
            ]
            self._in_keys = list(dict.fromkeys(keys))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    @_cache_values
    def _cached_detach_qvalue_network_params(self):
        return self.qvalue_network_params.detach()

    def _q_values(
        self, td: TensorDictBase, action: torch.Tensor, params: TensorDictBase
    ) -> torch.Tensor:
        """All N critics at ``td``'s observation and ``action``: shape ``[N, *batch]``."""
        key = self.tensor_keys.action
        if self._critic_plan is not None:
            inputs = [action if k == key else td.get(k) for k in self._critic_plan.in_keys]
            return run_plan(self._critic_plan, params, *inputs).squeeze(-1)
        inputs = td.select(*self.qvalue_network.in_keys, strict=False)
        inputs.set(key, action)
        inputs = inputs.expand(self.num_qvalue_nets, *td.batch_size)
        out = self._vmap_qvalue(inputs, params)
        return out.get(self.tensor_keys.state_action_value).squeeze(-1)

    def _act(self, td: TensorDictBase, params: TensorDictBase) -> torch.Tensor:
        """The actor's action on ``td``'s observation with the given parameters."""
        return self._act_td(td, params).get(self.tensor_keys.action)

    def _act_td(self, td: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        """What the actor writes on ``td``'s observation with the given parameters."""
        if self._actor_plan is not None:
            inputs = [td.get(k) for k in self._actor_plan.in_keys]
            action = run_plan(self._actor_plan, params, *inputs)
            return TensorDict({self.tensor_keys.action: action}, action.shape[:-1])
        actor_td = td.select(*self.actor_network.in_keys, strict=False)
        with params.to_module(self.actor_network, preserve_module_state=False):
            return self.actor_network(actor_td)

    def _aggregate(self, q: torch.Tensor) -> torch.Tensor:
        """What the actor maximises, from the ``[N, *batch]`` critic values."""
        if self.actor_q_aggregation == "mean":
            return q.mean(0)
        if self.actor_q_aggregation == "min":
            return q.min(0).values
        return q[0]

    # ------------------------------------------------------------------------ the losses
    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Critic loss of Eq. 5; writes the per-sample TD error into ``tensordict``.

        Returns ``(loss_qvalue, metadata)``; ``metadata`` holds the detached ``td_error``
        ``[batch]`` and the scalars ``q_data``, ``q_data_spread``, ``target_value``.
        """
        weights = self._maybe_get_priority_weight(tensordict)
        action = tensordict.get(self.tensor_keys.action)
        # drawn first, so that a seeded call draws exactly what TD3BCLoss draws
        noise = (torch.randn_like(action) * self.policy_noise).clamp(
            -self.noise_clip, self.noise_clip
        )
        with torch.no_grad():
            next_td = tensordict.get("next")
            next_action = self._act(next_td, self.target_actor_network_params)
            next_action = (next_action + noise).clamp(self.min_action, self.max_action)
            next_q = self._q_values(next_td, next_action, self.target_qvalue_network_params)
            target = self.value_estimator.value_estimate(
                tensordict, next_value=next_q.min(0).values.unsqueeze(-1)
            ).squeeze(-1)

        q = self._q_values(tensordict, action, self.qvalue_network_params)  # [N, batch]
        loss = distance_loss(q, target.expand_as(q), loss_function=self.loss_function).sum(0)
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        q_detached = q.detach()
        td_error = (q_detached - target).abs().max(0).values
        tensordict.set(self.tensor_keys.priority, td_error)
        metadata = {
            "td_error": td_error,
            "q_data": q_detached.mean(),
            "q_data_spread": q_detached.std(0, correction=0).mean(),
            "target_value": target.mean(),
        }
        self._clear_weakrefs(tensordict, "qvalue_network_params", "target_qvalue_network_params")
        return loss, metadata

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Actor loss of Eq. 8 with the aggregation of Eq. 7.

        Returns ``(loss_actor, metadata)``; ``metadata`` holds the scalars ``bc_loss``,
        ``lmbd``, ``q_policy`` and ``q_policy_spread``.
        """
        weights = self._maybe_get_priority_weight(tensordict)
        actor_td = self._act_td(tensordict, self.actor_network_params)
        policy_action = actor_td.get(self.tensor_keys.action)
        # the critics' parameters are detached: this loss trains the actor only
        q = self._q_values(
            tensordict, policy_action, self._cached_detach_qvalue_network_params
        )  # [N, batch]
        q_agg = self._aggregate(q)
        lmbd = self.alpha / q_agg.abs().mean().detach()
        if self.bc_anchor == "base":  # a residual actor: near its base controller's action
            anchor = actor_td.get(self.tensor_keys.base_action, None)
            if anchor is None:
                raise ValueError(
                    f"bc_anchor='base' needs an actor that writes "
                    f"{self.tensor_keys.base_action!r} (a residual actor); this one writes "
                    f"{list(actor_td.keys())}"
                )
        elif self.bc_anchor == "teacher":  # distillation: the teacher's action, every row
            anchor = tensordict.get(self.tensor_keys.teacher_action, None)
            if anchor is None:
                raise ValueError(
                    f"bc_anchor='teacher' needs batches that carry the teacher's action at "
                    f"{self.tensor_keys.teacher_action!r} (algo.teacher labels them); this "
                    f"batch holds {list(tensordict.keys())}"
                )
        else:
            anchor = tensordict.get(self.tensor_keys.action)
        bc = ((policy_action - anchor.detach()) / self.bc_scale).pow(2)
        bc = bc.mean(-1) if bc.ndim > q_agg.ndim else bc  # mean over the action dims
        logged = tensordict.get("logged", None) if self.bc_anchor == "logged" else None
        # model-based batches: clone the log only
        if logged is not None:
            mask = logged.reshape(bc.shape).to(bc.dtype)
            bc = bc * mask / mask.mean().clamp_min(1e-6)
        loss = self._reduce_loss(-lmbd * q_agg + bc, tensordict=tensordict, weights=weights)
        q_detached = q.detach()
        metadata = {
            "bc_loss": bc.detach().mean(),
            "lmbd": lmbd,
            "q_policy": q_agg.detach().mean(),
            "q_policy_spread": q_detached.std(0, correction=0).mean(),
        }
        self._clear_weakrefs(tensordict, "actor_network_params", "qvalue_network_params")
        return loss, metadata

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Both losses and the diagnostics; the TD error goes into ``tensordict``."""
        loss_qvalue, meta_q = self.qvalue_loss(tensordict)
        loss_actor, meta_actor = self.actor_loss(tensordict)
        meta_q.pop("td_error")
        return TensorDict(
            {"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, **meta_actor, **meta_q}
        )
