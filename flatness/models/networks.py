"""Actor, critic and value networks shared by every algorithm (SQL and its baselines).

All of them work in the *scaled* action space ``[-1, 1]^4`` (docs/architecture.md,
Actions): the losses' target-policy noise, behaviour-cloning error and CQL's random actions
are then measured on the same scale for every actuator, whatever its unit (kN of force and
mm of tilt differ by four orders of magnitude). The dataset's physical actions are mapped to
``[-1, 1]`` on sampling (:func:`flatness.data.replay.action_scaling`), and
:func:`physical_policy` maps a trained actor's output back to physical units, so the
policy that leaves training takes and returns physical units.

Observations arrive in physical units and are normalised *inside* each network by the
train split's mean and std (``meta["normalisation"]["observation"]``), so a network
carries its own normalisation wherever it goes (checkpoint, export).

Builders:

* :func:`make_actor` — deterministic: normalise → MLP → tanh (SQL, TD3+BC, BC).
* :func:`make_tanh_normal_actor` — stochastic, a tanh-normal on ``[-1, 1]`` (CQL, IQL).
* :func:`make_critics` — N independently initialised Q(s, a) networks.
* :func:`make_value` — V(s) (IQL).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> stats = {"mean": [0.0] * 4, "std": [1.0] * 4}
    >>> actor = make_actor(stats, action_dim=4, hidden_sizes=[32, 32])
    >>> td = actor(TensorDict({"observation": torch.randn(5, 4)}, [5]))
    >>> bool(td["action"].abs().max() < 1)
    True
    >>> critic = make_critics(2, stats, action_dim=4, hidden_sizes=[32, 32])[0]
    >>> critic(td)["state_action_value"].shape
    torch.Size([5, 1])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict.nn import InteractionType, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import (
    MLP,
    Actor,
    NormalParamExtractor,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)

from flatness.schema import ConfigError

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU}


class Normalize(nn.Module):
    """``(x - mean) / std`` with the statistics held as buffers (saved with the network).

    The result is clipped to ±``LIMIT`` (10^4 train standard deviations): no plausible
    reading comes near it, and beyond it the products of a network could overflow to inf
    and NaN for a finite but absurd input (a failed sensor reporting 1e30). NaN stays NaN,
    for :class:`ActionGuard` to refuse.
    """

    LIMIT = 1e4

    def __init__(self, mean: Sequence[float] | torch.Tensor, std: Sequence[float] | torch.Tensor):
        super().__init__()
        mean = torch.as_tensor(mean, dtype=torch.float32)
        std = torch.as_tensor(std, dtype=torch.float32)
        if mean.shape != std.shape or mean.ndim != 1:
            raise ValueError(f"mean and std must be vectors of one length, got {mean} and {std}")
        if not (std > 0).all():
            raise ValueError(f"std must be > 0, got {std.tolist()}")
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / self.std).clamp(-self.LIMIT, self.LIMIT)


class QValueNet(nn.Module):
    """Q(s, a): the MLP reads the normalised observation and the scaled action."""

    def __init__(self, normalize: Normalize, mlp: nn.Module):
        super().__init__()
        self.normalize = normalize
        self.mlp = mlp

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat((self.normalize(observation), action), -1))


class Unscale(nn.Module):
    """``[-1, 1]`` → physical units by the action bounds (inverse of the dataset scaling)."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, scaled: torch.Tensor) -> torch.Tensor:
        return self.low + 0.5 * (scaled.clamp(-1.0, 1.0) + 1.0) * (self.high - self.low)


class Integrate(nn.Module):
    """A setpoint increment → the setpoint: the setpoints in force (entries
    ``previous = [start, stop)`` of the observation: a history MDP's newest frame) plus the
    increment, clamped to the setpoint bounds ``[low, high]`` (the clamp is what the next
    frame shows). A zero increment holds the setpoints in force exactly."""

    def __init__(self, previous: Sequence[int], low, high):
        super().__init__()
        self.start, self.stop = (int(v) for v in previous)
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, observation: torch.Tensor, increment: torch.Tensor) -> torch.Tensor:
        setpoint = observation[..., self.start : self.stop].to(increment) + increment
        return torch.minimum(torch.maximum(setpoint, self.low), self.high)


def check_network_args(hidden_sizes: Sequence[int], activation: str, key: str = "algo.networks"):
    """Reject an empty or non-positive layer list and an unknown activation."""
    sizes = list(hidden_sizes)
    if not sizes or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in sizes):
        raise ConfigError(
            f"{key}.hidden_sizes must be a non-empty list of integers >= 1, got {sizes}"
        )
    if activation not in ACTIVATIONS:
        raise ConfigError(
            f"{key}.activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}"
        )


def _mlp(n_in: int, n_out: int, hidden_sizes: Sequence[int], activation: str) -> MLP:
    check_network_args(hidden_sizes, activation)
    return MLP(
        in_features=n_in,
        out_features=n_out,
        num_cells=list(hidden_sizes),
        activation_class=ACTIVATIONS[activation],
    )


def _normalize(obs_stats: Mapping[str, Sequence[float]]) -> Normalize:
    return Normalize(obs_stats["mean"], obs_stats["std"])


def scaled_action_spec(action_dim: int) -> Bounded:
    """The actors' action spec: ``[-1, 1]`` in every dimension."""
    return Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,))


def make_actor(
    obs_stats: Mapping[str, Sequence[float]],
    action_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
) -> Actor:
    """Deterministic actor: normalise → MLP → tanh, writing ``"action"`` in ``[-1, 1]``."""
    norm = _normalize(obs_stats)
    net = nn.Sequential(norm, _mlp(len(norm.mean), action_dim, hidden_sizes, activation), nn.Tanh())
    return Actor(net, in_keys=["observation"], spec=scaled_action_spec(action_dim))


def make_tanh_normal_actor(
    obs_stats: Mapping[str, Sequence[float]],
    action_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
) -> ProbabilisticActor:
    """Stochastic actor: a tanh-normal on ``[-1, 1]`` whose loc and scale the MLP gives.

    Its default interaction is deterministic (the distribution's deterministic sample,
    ``tanh(loc)``), so evaluation and deployment need no exploration context; the losses
    that sample (CQL) ask for random actions explicitly.
    """
    norm = _normalize(obs_stats)
    net = nn.Sequential(
        norm,
        _mlp(len(norm.mean), 2 * action_dim, hidden_sizes, activation),
        NormalParamExtractor(),
    )
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=scaled_action_spec(action_dim),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        default_interaction_type=InteractionType.DETERMINISTIC,
    )


def make_critics(
    n: int,
    obs_stats: Mapping[str, Sequence[float]],
    action_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
) -> list[ValueOperator]:
    """``n`` Q(s, a) networks, each with its own default (Kaiming-uniform) initialisation.

    A loss given this list stacks their parameters; given a single network instead, TorchRL
    would draw the other members' weights uniformly between that network's extremes.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"the number of critics must be an integer >= 1, got {n!r}")
    critics = []
    for _ in range(n):
        norm = _normalize(obs_stats)
        net = QValueNet(norm, _mlp(len(norm.mean) + action_dim, 1, hidden_sizes, activation))
        critics.append(ValueOperator(net, in_keys=["observation", "action"]))
    return critics


def make_value(
    obs_stats: Mapping[str, Sequence[float]],
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
) -> ValueOperator:
    """V(s), writing ``"state_value"`` (IQL's value network)."""
    norm = _normalize(obs_stats)
    net = nn.Sequential(norm, _mlp(len(norm.mean), 1, hidden_sizes, activation))
    return ValueOperator(net, in_keys=["observation"], out_keys=["state_value"])


class ActionGuard(nn.Module):
    """The last gate before the mill: finite observations only, bounded and rate-limited actions.

    * A row whose observation is not finite (NaN, ±inf: a failed sensor), or whose action
      came out non-finite, gets no new action: ``on_nonfinite="raise"`` (default) raises
      ``ValueError`` naming the rows and signals; ``"hold"`` repeats that row's previous
      action (and raises if there is none yet). Never a silent NaN.
    * ``max_rate`` (optional, physical units per call, one value per actuator): each action
      moves at most this far from the row's previous action.
    * The result is clamped to ``[low, high]``.

    It remembers the previous action per row between calls; :meth:`reset` forgets it (a new
    coil), as does a change of batch size.
    """

    MODES = ("raise", "hold")

    def __init__(self, low, high, on_nonfinite: str = "raise", max_rate=None):
        super().__init__()
        if on_nonfinite not in self.MODES:
            raise ValueError(f"on_nonfinite must be one of {self.MODES}, got {on_nonfinite!r}")
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))
        rate = None
        if max_rate is not None:
            rate = torch.as_tensor(max_rate, dtype=torch.float32).expand_as(self.low).clone()
            if not (torch.isfinite(rate).all() and (rate > 0).all()):
                raise ValueError(f"max_rate must be finite and > 0 per actuator, got {rate}")
        self.register_buffer("max_rate", rate)
        self.on_nonfinite = on_nonfinite
        self.last: torch.Tensor | None = None

    def reset(self) -> None:
        self.last = None

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        last = self.last if self.last is not None and self.last.shape == action.shape else None
        bad_obs = ~torch.isfinite(observation).all(-1)
        bad = bad_obs | ~torch.isfinite(action).all(-1)
        if bad.any():
            if self.on_nonfinite == "raise" or last is None:
                rows = bad.nonzero().flatten().tolist()
                if bad_obs.any():
                    where = (~torch.isfinite(observation[bad_obs])).nonzero()[:, -1]
                    what = f"observation rows {rows[:10]} (signals {sorted(set(where.tolist()))})"
                    what += " are not finite"
                else:
                    what = f"the actor's output for observation rows {rows[:10]} is not finite"
                hold = "" if self.on_nonfinite == "raise" else " and has none to hold yet"
                raise ValueError(f"{what}: the policy gives no action for them{hold}")
            action = torch.where(bad.unsqueeze(-1), last, action)
        if self.max_rate is not None and last is not None:
            action = torch.minimum(
                torch.maximum(action, last - self.max_rate), last + self.max_rate
            )
        action = torch.minimum(torch.maximum(action, self.low), self.high)
        self.last = action.detach().clone()
        return action


def physical_policy(
    actor: TensorDictModule,
    low: torch.Tensor,
    high: torch.Tensor,
    on_nonfinite: str = "raise",
    max_rate: Sequence[float] | None = None,
    increment: Mapping[str, Any] | None = None,
):
    """The actor followed by the map ``[-1, 1]`` → physical units: what a mill would run.

    ``low`` and ``high`` are the dataset's action bounds (``meta["normalisation"]["action"]``).
    The output is clamped to the bounds, so no action outside the mill's range can leave it;
    an :class:`ActionGuard` refuses non-finite observations (or holds the last action) and
    optionally limits the rate of change per actuator.

    ``increment`` (:func:`flatness.data.mdp.increment_integration`: ``previous``, ``low``,
    ``high``): the actor's actions are setpoint increments (``low``/``high`` their spread);
    :class:`Integrate` adds them to the setpoints in force in the observation, and the
    result, a setpoint, is clamped to the setpoint bounds: the policy still writes setpoints.
    """
    modules = [actor, TensorDictModule(Unscale(low, high), in_keys=["action"], out_keys=["action"])]
    if increment is not None:
        low, high = increment["low"], increment["high"]
        integrate = Integrate(increment["previous"], low, high)
        modules.append(
            TensorDictModule(integrate, in_keys=["observation", "action"], out_keys=["action"])
        )
    guard = TensorDictModule(
        ActionGuard(low, high, on_nonfinite, max_rate),
        in_keys=["observation", "action"],
        out_keys=["action"],
    )
    return TensorDictSequential(*modules, guard)
