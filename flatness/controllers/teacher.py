"""A teacher for a network policy: the learned MPC's action at every state it trains on.

``algo.teacher`` distils a controller the project can design but not cheaply run everywhere
(the learned MPC of :mod:`flatness.controllers.mpc`: a bounded QP over the elites of the
offset-free ensemble at every sample) into the plain actor network of SQL, which exports to
a few matrix products. It is imagined-planning distillation (the filtered simulated data of
MORE and DeepThermal; guided policy search, where a planner labels the states a network
visits):

* every training batch, logged or from the learned model's rollouts, carries the teacher's
  action at its observation (``teacher_action``, computed when the batch is drawn, so that
  it is never stale);
* :class:`flatness.objectives.SQLLoss` with ``bc_anchor="teacher"`` clones that action on
  every row, where TD3+BC clones the logged PI's, and its value term, weighted by α as in
  Eq. 8, may improve on it;
* the model's rollouts (``algo.model_based``) visit the states the distilled controller
  reaches under its own control, which the PI's log never shows (``rollouts="actor"``, as
  DAgger) or the teacher's own closed loop (``rollouts="teacher"``);
* on an MDP of setpoint increments (``mdp.action=increment``) the label is the teacher's
  move, ``setpoint - setpoints in force``, scaled by the increments' logged spread
  (:class:`ToIncrement`): the actor then learns the small move the MPC makes rather than
  the setpoint itself, whose scale (the whole setpoint range) is a dozen times coarser.

The deployed policy is the actor alone: the teacher is needed only in training.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> teacher = Teacher(torch.nn.Sequential(torch.nn.Linear(8, 4), torch.nn.Tanh()))
    >>> batch = teacher.label(TensorDict({"observation": torch.randn(5, 8)}, [5]))
    >>> batch["teacher_action"].shape, bool(batch["teacher_action"].abs().max() <= 1)
    (torch.Size([5, 4]), True)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from flatness.controllers.mpc import DesignedMPC, MPCParams
from flatness.models.networks import Unscale
from flatness.params import Params
from flatness.schema import ConfigError

TEACHERS = ("mpc",)
ROLLOUTS = ("actor", "teacher")


@dataclass
class TeacherParams(Params):
    """``algo.teacher.*`` (``flatness/conf/algo/mpc_sql.yaml``)."""

    base: str = "mpc"  # mpc: the learned MPC of the train coils, as algo=mpc designs it
    rollouts: str = "actor"  # who acts in the model's rollouts: the actor (DAgger) or teacher
    mpc: MPCParams = field(default_factory=MPCParams)  # the teacher's design

    def check_values(self, key: str) -> None:
        if self.base not in TEACHERS:
            raise ConfigError(f"{key}.base must be one of {TEACHERS}, got {self.base!r}")
        if self.rollouts not in ROLLOUTS:
            raise ConfigError(
                f"{key}.rollouts must be one of {ROLLOUTS} (who acts in the learned model's "
                f"rollouts), got {self.rollouts!r}"
            )


class ToIncrement(nn.Module):
    """A setpoint scaled to ``[-1, 1]`` between ``low`` and ``high`` → the increment from the
    setpoints in force (entries ``previous = [start, stop)`` of the observation, as
    :class:`flatness.models.networks.Integrate` reads them), scaled to ``[-1, 1]`` between
    ``step_low`` and ``step_high`` (the increments' logged spread) and clamped there: the
    inverse of the increment policy's ``Unscale`` then ``Integrate`` wherever the move fits
    the spread.

    Example:
        >>> import torch
        >>> to = ToIncrement([0, 1], [0.0], [10.0], [-1.0], [1.0])
        >>> to(torch.tensor([[4.0]]), torch.tensor([[0.0]]))  # setpoint 5 from 4: +1 = +1 spread
        tensor([[1.]])
    """

    def __init__(self, previous, low, high, step_low, step_high):
        super().__init__()
        self.start, self.stop = (int(v) for v in previous)
        self.unscale = Unscale(low, high)  # the setpoint, as the policy's own map
        for name, value in (("step_low", step_low), ("step_high", step_high)):
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32))

    def forward(self, observation: torch.Tensor, scaled: torch.Tensor) -> torch.Tensor:
        setpoint = self.unscale(scaled)
        move = setpoint - observation[..., self.start : self.stop].to(setpoint)
        step = 2.0 * (move - self.step_low) / (self.step_high - self.step_low) - 1.0
        return step.clamp(-1.0, 1.0)


class _Acting(nn.Module):
    """``observation -> action`` of the MDP: the teacher's scaled setpoint, or its increment."""

    def __init__(self, net: nn.Module, to_action: ToIncrement | None):
        super().__init__()
        self.net, self.to_action = net, to_action

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        action = self.net(observation).clamp(-1.0, 1.0)
        return action if self.to_action is None else self.to_action(observation, action)


class Teacher:
    """Labels batches with ``net``'s action (``observation -> setpoint`` scaled to [-1, 1],
    as an actor's) at ``"teacher_action"``; with ``to_action`` (a :class:`ToIncrement`), in
    the MDP's increments instead."""

    key = "teacher_action"

    def __init__(self, net: nn.Module, to_action: ToIncrement | None = None):
        self.net = net.eval()
        self.acting = _Acting(self.net, to_action).eval()

    @torch.no_grad()
    def label(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` with the teacher's action at its observations (computed on the CPU,
        moved to the batch's device)."""
        observation = batch.get("observation")
        action = self.acting(observation.to("cpu").float())
        batch.set(self.key, action.to(observation.device))
        return batch

    def actor(self) -> TensorDictModule:
        """The teacher as an actor module (``observation -> action`` of the MDP), for model
        rollouts."""
        return TensorDictModule(self.acting, in_keys=["observation"], out_keys=["action"]).eval()


def teacher_range(teacher: DesignedMPC) -> dict[str, list[float]]:
    """The setpoints the teacher may choose (with ``bounds=logged`` the logged range): a
    distilled policy of increments integrates its moves within them, as the MPC does, so
    that it stays where the log and its teacher's model are."""
    net = teacher.net
    return {"low": net.limit_low.tolist(), "high": net.limit_high.tolist()}


def teacher_of(teacher: DesignedMPC, low, high, increment: dict | None) -> Teacher:
    """The labeller of ``teacher`` for an actor of scaled setpoints between ``low`` and
    ``high`` or, with ``increment`` (:func:`flatness.data.mdp.increment_integration`), of
    increments whose spread ``low``/``high`` are."""
    if increment is None:
        if not (torch.equal(teacher.low, low) and torch.equal(teacher.high, high)):
            raise ConfigError(  # the teacher's scaled action must be the actor's
                "algo.teacher: the teacher's setpoint bounds differ from the dataset's action "
                "normalisation (Table 1 bounds); check the dataset's meta.json"
            )
        return Teacher(teacher.net)
    to_action = ToIncrement(increment["previous"], teacher.low, teacher.high, low, high)
    return Teacher(teacher.net, to_action)
