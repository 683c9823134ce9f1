"""What every controller a run designs or trains offers the run: :class:`Controller`, a
policy in physical units behind the actuators' guard (bounds, finite values, the rate limit
where one is given), however it was made — designed from the log (the learned MPC), trained
on it (an actor), or given by known parameters (the factory PI, whose module is its own
policy)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from tensordict.nn import TensorDictModuleBase


@runtime_checkable
class Controller(Protocol):
    """A controller as a run uses it: ``policy(max_rate)`` maps an observation to setpoints
    in physical units within the bounds, with that rate limit per actuator and sample."""

    def policy(self, max_rate: list[float] | None = None) -> TensorDictModuleBase: ...
