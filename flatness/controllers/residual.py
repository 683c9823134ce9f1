"""A residual policy: a bounded, learned correction on top of a controller a mill trusts.

:class:`ResidualNet` writes the base controller's setpoints plus a correction

    a(s) = clamp(base(s) + bound ⊙ tanh(MLP(normalise(s))), -1, 1)

in the scaled action space ``[-1, 1]`` of every actor (:mod:`flatness.models.networks`), so
``physical_policy``, ``policy.pt`` and the export wrap it like any actor. ``bound`` is the
largest correction per actuator, in scaled units (``algo.residual.bound`` is a share of each
setpoint's range; the scaled range is 2 wide). Whatever the network learns, the policy stays
within ``bound`` of the base, and within the base's own setpoint limits (the logged range
under ``algo.residual.mpc.bounds=logged``) wherever the base is inside them (where the base
is outside, moving back in, the correction cannot push further out); with the network at
zero it *is* the base.

The base is the learned MPC of the same log (:class:`flatness.controllers.mpc.LearnedMPC`, a
stateless function of the history MDP's frames, with no parameters to train: its buffers
travel in the residual's state dict). It also writes the base's own action at
``"base_action"``, which :class:`flatness.objectives.SQLLoss` with ``bc_anchor="base"``
pulls the policy towards: the behaviour-cloning term of TD3+BC becomes a penalty on the
correction. The base is computed from the observation at every call, never read from the
input: a ``"base_action"`` left in a rollout's tensordict by the previous step would be stale.

Why not the factory PI as the base: a PI carries its integrators from sample to sample,
which a policy of the window cannot reproduce without the PI's own parameters and state; in
the log, its action at a logged state is the logged action, but at any other state (a model
rollout, the plant under the residual) it is unknown. A mill that wants a correction on its
own PI needs the PI's output as an input of the deployed controller; that variant is not
built.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> stats = {"mean": [0.0] * 8, "std": [1.0] * 8}
    >>> base = torch.nn.Linear(8, 4)  # any module from observations to [-1, 1]
    >>> actor = make_residual_actor(stats, 4, hidden_sizes=[16], bound=0.05, base=base)
    >>> td = actor(TensorDict({"observation": torch.randn(3, 8)}, [3]))
    >>> gap = (td["action"] - td["base_action"].clamp(-1, 1)).abs().max()
    >>> bool(gap <= 0.1 + 1e-6)  # 5 % of the range = 0.1 in scaled units
    True
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn
from torchrl.data import Composite
from torchrl.modules import MLP, Actor

from flatness.controllers.mpc import LearnedMPC, MPCParams
from flatness.models.networks import ACTIVATIONS, Normalize, check_network_args, scaled_action_spec
from flatness.params import Params
from flatness.schema import ConfigError

BASES = ("mpc",)


@dataclass
class ResidualParams(Params):
    """``algo.residual.*``: the base controller and how far the policy may move off it."""

    base: str = "mpc"  # mpc: the learned MPC of the train coils (algo.mpc.* designs it)
    bound: float = 0.05  # [-] the largest correction per actuator, a share of its range
    mpc: MPCParams = field(default_factory=MPCParams)  # the base's design (algo.residual.mpc)

    def check_values(self, key: str) -> None:
        if self.base not in BASES:
            raise ConfigError(f"{key}.base must be one of {BASES}, got {self.base!r}")
        if not 0 < self.bound <= 1:
            raise ConfigError(
                f"{key}.bound must be a share of each setpoint's range in (0, 1], got "
                f"{self.bound!r}"
            )


class ZeroBase(nn.Module):
    """A stand-in base (mid-range setpoints) for checking a config before the MPC exists."""

    def __init__(self, action_dim: int) -> None:
        super().__init__()
        self.action_dim = action_dim

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.zeros(observation.shape[:-1] + (self.action_dim,), dtype=observation.dtype)


class ResidualNet(nn.Module):
    """``observation -> (action, base_action)``, both scaled to ``[-1, 1]``; see the module
    docstring. ``net``: normalise → MLP → tanh; ``bound``: per actuator."""

    def __init__(self, base: nn.Module, net: nn.Module, bound: torch.Tensor):
        super().__init__()
        self.base = base
        self.net = net
        self.register_buffer("bound", torch.as_tensor(bound, dtype=torch.float32))
        self.limited = isinstance(base, LearnedMPC)  # the base's own setpoint limits apply

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            base_action = self.base(observation)
        action = base_action + self.bound * self.net(observation)
        if self.limited:  # never further out of the MPC's limits than the MPC itself
            base = self.base
            span = base.high - base.low
            lo = torch.minimum(2.0 * (base.limit_low - base.low) / span - 1.0, base_action)
            hi = torch.maximum(2.0 * (base.limit_high - base.low) / span - 1.0, base_action)
            action = torch.minimum(torch.maximum(action, lo), hi)
        return action.clamp(-1.0, 1.0), base_action


class ActionOf(nn.Module):
    """A residual's action alone, ``observation -> action``: the form the export traces."""

    def __init__(self, residual: ResidualNet):
        super().__init__()
        self.residual = residual

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.residual(observation)[0]


def make_residual_actor(
    obs_stats: Mapping[str, Sequence[float]],
    action_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
    bound: float = 0.05,
    base: nn.Module | None = None,
    base_config: Mapping[str, Any] | None = None,
) -> Actor:
    """The residual actor on ``base`` (a module, or a stored MPC's ``base_config``,
    :attr:`LearnedMPC.config`, whose buffers the state dict then fills; neither: a
    :class:`ZeroBase`, for checking a config). ``bound``: a share of each range."""
    check_network_args(hidden_sizes, activation)
    if base is None:
        base = ZeroBase(action_dim) if base_config is None else LearnedMPC(**base_config)
    norm = Normalize(obs_stats["mean"], obs_stats["std"])
    mlp = MLP(
        in_features=len(norm.mean),
        out_features=action_dim,
        num_cells=list(hidden_sizes),
        activation_class=ACTIVATIONS[activation],
    )
    # start at the base: the last layer's weights small, so the first correction is ~0
    last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(1e-2)
        last.bias.zero_()
    bound_scaled = torch.full((action_dim,), 2.0 * float(bound))
    net = ResidualNet(base, nn.Sequential(norm, mlp, nn.Tanh()), bound_scaled)
    return Actor(
        net,
        in_keys=["observation"],
        out_keys=["action", "base_action"],
        spec=Composite(action=scaled_action_spec(action_dim)),
    )
