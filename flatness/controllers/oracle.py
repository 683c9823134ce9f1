"""Reference controllers that know the true plant: how much room PI leaves.

:class:`OneStepMPC` is a one-step model-predictive controller on the *true* model of a
:class:`~flatness.envs.MillEnv` (any object whose ``plant`` is a
:class:`~flatness.plant.mill.MillPlant`). At every sample it reads the plant's true state
(actuator positions, operating point, disturbance states) and picks the setpoints whose
roll-bite profile one sample ahead is closest, at the four sensors, to the flatness target
(``mdp.target``, the one the factory PI and the reward use), with a small move penalty:

    min_a'  || S (d_hat + E(a) (a' - a_ref)) - target ||^2 + rho || (a' - a) / span ||^2

where ``d_hat`` is the one-step prediction of the disturbance profile (no future
innovations), ``E(a)`` the true efficiency matrix linearised at the current operating
point and ``a'`` the actuator positions after one sample. The solution is clipped to what
the actuators can reach in one sample (lag, rate limit, bounds) and turned into a
setpoint by inverting the first-order lag.

It moves the stand's bending and tilting actuators only (the plant's ``manipulated``); the
others (the force under gauge control) it takes as they stand, held over the sample, and it
holds the spray zones' flows where they are (their thermal lag is beyond a one-sample look)
and a trim of the force and a roll shifting where they are.

It is an oracle: it sees disturbance states that no sensor measures. It is no bound on what
a controller can reach: it looks one sample ahead, so a multi-step controller on measured
flatness beats it where the dead time is long (``docs/results.md``). It is a yardstick of
the steady protocol, is used by the headroom check (``tests/test_plant.py``) and by nothing
a user deploys.

Example:
    >>> from flatness.envs import MillEnv
    >>> from flatness.controllers.oracle import OneStepMPC
    >>> env = MillEnv(batch_size=2, coil_length=10, seed=0)
    >>> td = env.rollout(10, OneStepMPC(env), break_when_any_done=False)
    >>> bool((td["action"] >= env.plant.low).all() and (td["action"] <= env.plant.high).all())
    True
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from flatness.plant.mill import MillPlant
from flatness.plant.twin import in_stand_order


class OneStepMPC(TensorDictModuleBase):
    """One-step MPC on the true plant of ``env`` (an oracle; see the module docstring).

    Args:
        env: the :class:`~flatness.envs.MillEnv` (or any object with a ``plant``, a
            :class:`MillPlant`) whose true state is read at each call.
        target: the flatness target at the four sensors [I]; default
            the stand's (the factory PI's).
        move_penalty: ``rho``, weight of the move per full actuator range.
    """

    def __init__(
        self,
        env: Any,
        target: list[float] | None = None,
        move_penalty: float = 1.0,
    ) -> None:
        super().__init__()
        self.in_keys = ["observation"]
        self.out_keys = ["action"]
        self.plant: MillPlant = env.plant
        target = self.plant.stand.target if target is None else target
        self.target = torch.tensor(list(target), dtype=self.plant.dtype)
        self.own = self.plant.manipulated
        self.others = torch.tensor(
            [j for j in range(4) if j not in self.own.tolist()], dtype=torch.long
        )
        span = (self.plant.high - self.plant.low)[self.own]
        self.penalty = move_penalty * torch.diag(1.0 / span**2)

    def setpoint(self) -> torch.Tensor:
        """Setpoints of the stand's actuators ``[B, actuators]`` for the plant's current
        state."""
        plant, own = self.plant, self.own
        s = plant.sensor_matrix
        a = plant.position
        m = s @ plant.efficiency(a)  # [B, sensors, the twin's actuators]
        r = plant.read(plant.expected_disturbance_next()) - self.target  # [B, sensors]
        r = r * plant.covered  # a zone off the strip (a measuring roll's) counts for nothing
        if plant.shifts.n:  # a roll shifting, held: what it makes stays
            r = r + plant.read(plant.shifts.profile(plant.params.width_factor(plant.width_mm)))
        if len(self.others):  # what the stand does not move, held where it is
            held = (a - plant.a_ref)[:, self.others].unsqueeze(-1)
            r = r + (m[:, :, self.others] @ held).squeeze(-1)
        m, a, ref = m[:, :, own], a[:, own], plant.a_ref[own]
        z0 = a - ref
        lhs = m.transpose(-1, -2) @ m + self.penalty
        rhs = -(m.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1) + z0 @ self.penalty
        want = ref + torch.linalg.solve(lhs, rhs)
        # what one sample can reach: lag towards a bound, rate limit
        lag, rate = plant._lag[own], plant._max_rate[own]
        low, high = plant.low[own], plant.high[own]
        lo = a + torch.maximum(lag * (low - a), -rate)
        hi = a + torch.minimum(lag * (high - a), rate)
        reach = torch.minimum(torch.maximum(want, lo), hi)
        sp = a + (reach - a) / lag
        sp = torch.minimum(torch.maximum(sp, low), high)
        # the sprays, a trim and a shifting held where they are
        return in_stand_order(
            sp, plant.stand, plant.sprays.value, plant.trims.value, plant.shifts.value
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("action", self.setpoint().to(tensordict.get("observation").dtype))
        return tensordict
