"""The batched SQL losses of a population: Eq. 5 and Eq. 8 for K members at once.

:class:`PopulationLosses` is the loss half of
:class:`~flatness.training.population.stacked.Population` (a mixin: the stacking, the optimiser
state, the update and the per-member failure handling are there): each member's critic and
actor losses, as :class:`~flatness.objectives.SQLLoss` computes them with the mean
reduction, from the members' stacked parameters, with each member's own α, policy noise and
noise clip (:data:`PER_MEMBER`) and its own target-smoothing noise.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives.utils import distance_loss

from flatness.models.functional import run_plan

# the scalars members of one population may differ in (loss option -> SQLLoss attribute)
PER_MEMBER = ("alpha", "policy_noise", "noise_clip")


class PopulationLosses:
    """The members' losses, each ``[K]``, computed at once from the stacked parameters.

    A mixin of :class:`~flatness.training.population.stacked.Population`, which sets what these
    methods read: ``losses`` and ``active`` (the members, the active ones in stack order),
    ``n`` (critics per member), ``device``, ``random`` (the members'
    :class:`~flatness.training.population.stacked.MemberRandom`), ``params`` and
    ``params_detached`` (the stacked parameters), then calls :meth:`_scalars` after each
    stacking.
    """

    def _scalars(self) -> None:
        members = [self.losses[k] for k in self.active]
        for name in PER_MEMBER:
            values = torch.tensor([getattr(m, name) for m in members], device=self.device)
            setattr(self, name, values)
        first = members[0]
        self.min_action, self.max_action = first.min_action, first.max_action
        self.gamma = first.value_estimator.gamma
        self.critic_plan, self.actor_plan = first._critic_plan, first._actor_plan
        self.action_key = first.tensor_keys.action

    # ------------------------------------------------------------------ the losses
    def _critics(self, obs: torch.Tensor, action: torch.Tensor, params: TensorDictBase):
        """All members' N critics: ``obs [K, B, d]``, ``action [K, B, a]`` -> ``[K, N, B]``."""
        k, b = obs.shape[:2]
        inputs = {}
        for key, value in (("observation", obs), (self.action_key, action)):
            inputs[key] = (
                value.unsqueeze(1)
                .expand(k, self.n, *value.shape[1:])
                .reshape(k * self.n, *value.shape[1:])
            )
        args = [
            inputs[self.action_key] if key == self.action_key else inputs["observation"]
            for key in self.critic_plan.in_keys
        ]
        return run_plan(self.critic_plan, params, *args).view(k, self.n, b)

    def _actor(self, obs: torch.Tensor, params: TensorDictBase) -> torch.Tensor:
        return run_plan(self.actor_plan, params, obs)

    def _noise(self, shape: torch.Size) -> torch.Tensor:
        draws = [self.random.noise(k, shape[1:]) for k in self.active]
        noise = torch.stack(draws) * self.policy_noise.view(-1, 1, 1)
        clip = self.noise_clip.view(-1, 1, 1)
        return noise.clamp(-clip, clip)

    def qvalue_losses(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """Eq. 5 per member: ``loss_qvalue`` and its diagnostics, each ``[K]``."""
        obs, action = batch.get("observation"), batch.get(self.action_key)
        noise = self._noise(action.shape)
        with torch.no_grad():
            nxt = batch.get("next")
            next_action = self._actor(
                nxt.get("observation"), self.params["target_actor_network_params"]
            )
            next_action = (next_action + noise).clamp(self.min_action, self.max_action)
            next_q = (
                self._critics(
                    nxt.get("observation"), next_action, self.params["target_qvalue_network_params"]
                )
                .min(1)
                .values
            )
            reward = nxt.get("reward").squeeze(-1)
            not_terminated = (~nxt.get("terminated").squeeze(-1)).int()
            target = reward + self.gamma * not_terminated * next_q  # [K, B]
        q = self._critics(obs, action, self.params["qvalue_network_params"])  # [K, N, B]
        loss = distance_loss(q, target.unsqueeze(1).expand_as(q), loss_function=self.loss_function)
        q_detached = q.detach()
        return {
            "loss_qvalue": loss.sum(1).mean(-1),
            "q_data": q_detached.mean((1, 2)),
            "q_data_spread": q_detached.std(1, correction=0).mean(-1),
            "target_value": target.mean(-1),
        }

    def actor_losses(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """Eq. 8 with the aggregation of Eq. 7 per member: ``loss_actor`` and its
        diagnostics, each ``[K]``."""
        obs = batch.get("observation")
        policy_action = self._actor(obs, self.params["actor_network_params"])
        q = self._critics(obs, policy_action, self.params_detached)  # [K, N, B]
        q_agg = self.losses[0]._aggregate(q.transpose(0, 1))  # SQLLoss's, over the critics
        lmbd = self.alpha / q_agg.abs().mean(-1).detach()  # [K]
        anchor = batch.get(self.action_key)
        bc = ((policy_action - anchor) / self.bc_scale).pow(2).mean(-1)  # [K, B]
        loss = (-lmbd.unsqueeze(-1) * q_agg + bc).mean(-1)
        return {
            "loss_actor": loss,
            "bc_loss": bc.detach().mean(-1),
            "lmbd": lmbd,
            "q_policy": q_agg.detach().mean(-1),
            "q_policy_spread": q.detach().std(1, correction=0).mean(-1),
        }

    @property
    def loss_function(self) -> str:
        return self.losses[0].loss_function

    @property
    def bc_scale(self) -> float:
        return self.losses[0].bc_scale
