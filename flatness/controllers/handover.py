"""Controllers as the steady-rolling protocol runs them: :class:`Handover` (the factory PI
rolls the head end, then the controller takes over bumplessly), :class:`HoldSetpoints`
(the lower yardstick) and :class:`AsExported` (a policy with the rate limit its export
runs with, taking over from the setpoints in force)."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from flatness.models.networks import ActionGuard


class Handover(TensorDictModuleBase):
    """``warmup`` for the first ``start`` samples of an episode, then ``controller``, taking
    over bumplessly: a controller with a ``warm_start(setpoints)`` method (the PI) gets the
    setpoints in force at the handover; one without (a learned policy, the oracle, holding)
    just acts. The steady-rolling protocol runs every controller through the same head end
    with the factory PI, so that all of them take over from the same state.

    ``controller=None`` keeps ``warmup`` (the factory PI as it ran). ``start=0`` hands over
    at once (``warmup`` may be None), from ``setpoints`` (a tensor, or a callable giving
    one at the handover: e.g. the logged setpoints where a PNNEnv episode started).
    """

    def __init__(self, warmup: Any, controller: Any, start: int, setpoints=None) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["observation", "is_init"], ["action"]
        self.warmup, self.controller, self.start = warmup, controller, int(start)
        self.setpoints = setpoints
        self.t = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        t, self.t = self.t, self.t + 1
        if self.controller is None or t < self.start:
            return self.warmup(tensordict)
        if t == self.start and hasattr(self.controller, "warm_start"):
            setpoints = self.setpoints
            if setpoints is None:
                setpoints = self.warmup.setpoint
            elif callable(setpoints):
                setpoints = setpoints()
            self.controller.warm_start(setpoints)
        if "is_init" in tensordict.keys():  # the controller takes over mid-coil
            tensordict.set("is_init", torch.zeros_like(tensordict.get("is_init")))
        return self.controller(tensordict)


class HoldSetpoints(TensorDictModuleBase):
    """Holding the setpoints in force at the handover (``warm_start``): the yardstick of doing
    nothing."""

    def __init__(self) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["action"]
        self.held = None

    def warm_start(self, setpoints: torch.Tensor) -> None:
        self.held = torch.as_tensor(setpoints, dtype=torch.float32).clone()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("action", self.held.to(tensordict.get("observation")).clone())
        return tensordict


class AsExported(TensorDictModuleBase):
    """A physical-units policy whose :class:`~flatness.models.networks.ActionGuard` takes
    over from the setpoints in force (``warm_start``), as an exported controller does from
    its ``previous_action``: with a rate limit, its first move after a handover is limited
    too."""

    def __init__(self, policy: Any) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = list(policy.in_keys), ["action"]
        guards = [m for m in policy.modules() if isinstance(m, ActionGuard)]
        if len(guards) != 1:
            raise ValueError(f"expected one ActionGuard in the policy, found {len(guards)}")
        self.guard = guards[0]

    def warm_start(self, setpoints: torch.Tensor) -> None:
        self.guard.last = torch.as_tensor(setpoints, dtype=torch.float32).clone()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.policy(tensordict)
