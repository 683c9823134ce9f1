"""Fitted Q evaluation (FQE, Le et al. 2019): a second opinion on a policy from the log alone.

No dynamics model: a critic ``Q^π`` is regressed on the logged transitions with the policy's
own action at the next state as the bootstrap::

    y = r + γ (1 − terminated) Q̂^π(s', π(s')),     loss = mean_batch (Q^π(s, a) − y)²

``Q̂`` is a target copy that follows ``Q`` by Polyak averaging. The policy is fixed, so its
actions at the next states are computed once (``("next", "policy_action")``) and the loss is a
plain regression; its value estimate is ``mean_s Q^π(s, π(s))`` over the start states.

FQE sees a policy only through its actions at logged states: it cannot tell what a policy does
far from the data (its estimates there are extrapolations of the critic), and a stateful
controller is seen through its response at each logged state from the setpoints in force
(:func:`markov_actions`). That is why it stands beside the dynamics model's
verdict, not in its place.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from flatness.objectives.fqe import FQELoss, make_fqe_critic
    >>> critic = make_fqe_critic(6, 2, [32])
    >>> loss = FQELoss(critic, gamma=0.9)
    >>> td = TensorDict({"observation": torch.randn(8, 6), "action": torch.randn(8, 2),
    ...     ("next", "observation"): torch.randn(8, 6), ("next", "reward"): -torch.rand(8, 1),
    ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool),
    ...     ("next", "policy_action"): torch.randn(8, 2)}, batch_size=[8])
    >>> sorted(loss(td).keys())
    ['loss_qvalue', 'pred_value', 'target_value']
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import SoftUpdate

from flatness.data.mdp import absolute_setpoints, history_index, piece_offsets, previous_slice
from flatness.data.replay import split_view
from flatness.params import Params
from flatness.schema import ConfigError
from flatness.stand import STRIP_WIDTH, Stand


class _Critic(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int]) -> None:
        super().__init__()
        layers, n = [], obs_dim + action_dim
        for h in hidden:
            layers += [nn.Linear(n, h), nn.ReLU()]
            n = h
        layers.append(nn.Linear(n, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((observation, action), -1))


def make_fqe_critic(obs_dim: int, action_dim: int, hidden: list[int]) -> TensorDictModule:
    """``Q(observation, action)`` as a TensorDictModule writing ``state_action_value``
    (inputs already normalised)."""
    return TensorDictModule(
        _Critic(obs_dim, action_dim, hidden),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )


class FQELoss(LossModule):
    """The FQE regression for a fixed policy whose next-state actions are in the batch at
    ``("next", "policy_action")``; see the module docstring."""

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, value_network: TensorDictModule, gamma: float = 0.99) -> None:
        super().__init__()
        self.convert_to_functional(value_network, "value_network", create_target_params=True)
        self.gamma = float(gamma)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        nxt = tensordict.get("next")
        with torch.no_grad():
            target_in = TensorDict(
                {"observation": nxt.get("observation"), "action": nxt.get("policy_action")},
                batch_size=tensordict.batch_size,
            )
            with self.target_value_network_params.to_module(self.value_network):
                q_next = self.value_network(target_in).get("state_action_value")
            done = nxt.get("terminated").to(q_next.dtype)
            target = nxt.get("reward") + self.gamma * (1.0 - done) * q_next
        current = TensorDict(
            {"observation": tensordict.get("observation"), "action": tensordict.get("action")},
            batch_size=tensordict.batch_size,
        )
        with self.value_network_params.to_module(self.value_network):
            pred = self.value_network(current).get("state_action_value")
        return TensorDict(
            {
                "loss_qvalue": (pred - target).square().mean(),
                "pred_value": pred.detach().mean(),
                "target_value": target.mean(),
            },
            batch_size=[],
        )

    @torch.no_grad()
    def value(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``Q^π(s, a)`` ``[n, 1]`` with the current parameters."""
        td = TensorDict({"observation": observation, "action": action}, [len(observation)])
        with self.value_network_params.to_module(self.value_network):
            return self.value_network(td).get("state_action_value")


@dataclass
class FQEParams(Params):
    """How the FQE critic is fitted."""

    # γ = 0.9: a 2 s horizon (10 samples) covers the stand's dead time and actuator lags and
    # lets the critic converge in a few hundred target updates
    gamma: float = 0.9
    hidden_sizes: list[int] = None  # type: ignore[assignment]
    steps: int = 1000
    batch_size: int = 2048  # large batches: a step's cost is mostly fixed overhead
    lr: float = 1e-3
    tau: float = 0.05
    seed: int = 0

    VARIABLE_LENGTH = ("hidden_sizes",)

    def __post_init__(self) -> None:
        if self.hidden_sizes is None:
            self.hidden_sizes = [64, 64]


def fit_fqe(transitions: TensorDictBase, params: FQEParams) -> FQELoss:
    """Fit FQE on ``transitions`` (normalised ``observation``, ``action``, ``("next",
    "observation")``, ``("next", "policy_action")``, ``("next", "reward")``, ``("next",
    "terminated")``), ``params.steps`` Adam updates of random minibatches."""
    gen = torch.Generator().manual_seed(params.seed)
    torch.manual_seed(params.seed)
    obs_dim = transitions["observation"].shape[-1]
    action_dim = transitions["action"].shape[-1]
    loss = FQELoss(make_fqe_critic(obs_dim, action_dim, params.hidden_sizes), params.gamma)
    optim = torch.optim.Adam(loss.parameters(), lr=params.lr)
    updater = SoftUpdate(loss, tau=params.tau)
    n = transitions.batch_size[0]
    for _ in range(params.steps):
        idx = torch.randint(0, n, (params.batch_size,), generator=gen)
        out = loss(transitions[idx])
        optim.zero_grad(set_to_none=True)
        out["loss_qvalue"].backward()
        optim.step()
        updater.step()
    return loss


def discounted_returns(reward: torch.Tensor, piece: torch.Tensor, gamma: float) -> torch.Tensor:
    """Per row, the logged discounted return to the end of its piece (rows in order,
    ``piece`` the piece id of each row): what FQE of the logged behaviour estimates, short
    of the tail beyond the piece's end."""
    reward = reward.reshape(-1).double()
    out = torch.zeros_like(reward)
    acc = 0.0
    for r in range(len(reward) - 1, -1, -1):
        if r == len(reward) - 1 or piece[r] != piece[r + 1]:
            acc = 0.0
        acc = float(reward[r]) + gamma * acc
        out[r] = acc
    return out.float()


# ------------------------------------------------------------ FQE of controllers on a log
def _stacked(part: TensorDictBase, history: int) -> tuple[torch.Tensor, torch.Tensor]:
    offsets = piece_offsets(part["coil_id"], part["step"])
    idx = history_index(offsets, history)
    frames = part["observation"].float()
    obs = frames[idx].reshape(len(idx), -1)
    nxt_frames = part["next", "observation"].float()
    nxt = torch.cat((frames[idx[:, 1:]], nxt_frames.unsqueeze(1)), 1).reshape(len(idx), -1)
    return obs, nxt


@torch.no_grad()
def markov_actions(
    factory: Any,
    observation: torch.Tensor,
    setpoints: torch.Tensor,
    target,
    frame: int,
    strip: dict[str, torch.Tensor] | None = None,
) -> torch.Tensor:
    """A controller's action at each of a batch of logged (stacked) observations, a stateful
    one warm-started from the setpoints in force there (FQE sees a policy only so);
    ``strip``: a measuring roll's coverage and strip width at them (:func:`strip_at`)."""
    n = len(observation)
    env = SimpleNamespace(batch_size=torch.Size([n]), target=torch.as_tensor(target))
    ctrl = factory(env)
    if hasattr(ctrl, "warm_start"):
        ctrl.warm_start(setpoints)
    td = TensorDict(
        {
            "observation": observation,
            "flatness": observation[:, -frame : -frame + len(target)],
            "is_init": torch.zeros(n, 1, dtype=torch.bool),
            **(strip or {}),
        },
        [n],
    )
    return ctrl(td).get("action").float()


def strip_at(part, key: tuple[str, ...] = ("coverage",), rows=None) -> dict[str, torch.Tensor]:
    """A measuring roll's coverage (``key``: of the observation or the next) and the strip's
    width at a dataset slice's rows (all, or ``rows``); nothing on any other stand."""
    if "coverage" not in part.keys():
        return {}
    out = {"coverage": part[key], STRIP_WIDTH: part[STRIP_WIDTH]}
    return out if rows is None else {k: v[rows] for k, v in out.items()}


def fqe_scores(
    zoo: dict[str, Any],
    td: TensorDictBase,
    meta: dict[str, Any],
    start_rows: torch.Tensor,
    params: FQEParams | None = None,
    split: str = "train",
    eval_split: str = "test",
) -> dict[str, float]:
    """FQE of every controller on the ``split`` transitions (a history MDP's dataset), its
    value at the logged ``start_rows`` of ``eval_split``; returned as ``-V`` per sample
    (``-(1 − γ) V``: comparable with a mean |flatness − target|, lower is better)."""
    params = params or FQEParams()
    mdp = meta["mdp"]
    if mdp.get("name") != "history":
        raise ConfigError("FQE of the zoo needs a history MDP's dataset (mdp=history)")
    history, frame = int(mdp["history"]), len(mdp["frame"])
    norm = meta["normalisation"]["policy_observation"]
    mean, std = torch.tensor(norm["mean"]), torch.tensor(norm["std"]).clamp_min(1e-6)
    low, high = Stand.from_meta(meta).action_bounds()
    scale = lambda a: 2 * (a - low) / (high - low) - 1  # noqa: E731
    target = mdp["target"]
    previous = previous_slice(meta)
    part = split_view(td, meta, split)
    obs, nxt = _stacked(part, history)
    logged = absolute_setpoints(part["observation"].float(), part["action"].float(), meta)
    nxt_in_force = part["next", "observation"].float()[:, previous]
    base = TensorDict(
        {
            "observation": (obs - mean) / std,
            "action": scale(logged),
            ("next", "observation"): (nxt - mean) / std,
            ("next", "reward"): part["next", "reward"].float().reshape(-1, 1),
            ("next", "terminated"): torch.zeros(len(obs), 1, dtype=torch.bool),
        },
        [len(obs)],
    )
    ev = split_view(td, meta, eval_split)
    ev_obs, _ = _stacked(ev, history)
    ev_obs, ev_in_force = ev_obs[start_rows], ev["observation"].float()[start_rows][:, previous]
    nxt_strip = strip_at(part, ("next", "coverage"))
    ev_strip = strip_at(ev, rows=start_rows)
    out = {}
    for name, factory in zoo.items():
        data = base.clone()
        data["next", "policy_action"] = scale(
            markov_actions(factory, nxt, nxt_in_force, target, frame, nxt_strip)
        )
        loss = fit_fqe(data, params)
        a0 = scale(markov_actions(factory, ev_obs, ev_in_force, target, frame, ev_strip))
        value = loss.value((ev_obs - mean) / std, a0).mean()
        out[name] = float(-(1 - params.gamma) * value)
    return out
