"""A teacher for a network policy: the learned MPC's action at every state it trains on.

``algo.teacher`` distils a controller the project can design but not cheaply run everywhere
(the learned MPC of :mod:`flatness.models.mpc`: a bounded QP over the elites of the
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
  DAgger) or the teacher's own closed loop (``rollouts="teacher"``).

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

from flatness.models.mpc import MPCParams, WithMPCDesign
from flatness.schema import ConfigError

TEACHERS = ("mpc",)
ROLLOUTS = ("actor", "teacher")


@dataclass
class TeacherParams(WithMPCDesign):
    """``algo.teacher.*`` (``conf/algo/mpc_sql.yaml``)."""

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


class Teacher:
    """Labels batches with ``net``'s action (``observation -> action`` scaled to [-1, 1], as
    an actor's) at ``"teacher_action"``."""

    key = "teacher_action"

    def __init__(self, net: nn.Module):
        self.net = net.eval()

    @torch.no_grad()
    def label(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` with the teacher's action at its observations (computed on the CPU,
        moved to the batch's device)."""
        observation = batch.get("observation")
        action = self.net(observation.to("cpu").float()).clamp(-1.0, 1.0)
        batch.set(self.key, action.to(observation.device))
        return batch

    def actor(self) -> TensorDictModule:
        """The teacher as an actor module (``observation -> action``), for model rollouts."""
        return TensorDictModule(self.net, in_keys=["observation"], out_keys=["action"]).eval()
