"""The factory's spray-zone loops: what the bending loops leave, cooled away zone by zone.

Mills run their spray cooling as the last stage of flatness control: the bending and tilting
loops take the shape components they reach, and each spray zone integrates the flatness error
that is left at its place across the width. Per sample, on the zones' measured flatness
``y`` and the target:

1. the residual ``r = (I - S S⁺) (y - target)``: what the four shape components the bending
   and tilting loops act on (``S``: their Legendre basis at the zones) do not explain;
2. each spray zone's error ``e_j``: the residual's mean near its centre (Gaussian weights of
   std ``nominal_spray_width``), through a deadband ``spray_deadband``;
3. pure integral action ``u_j <- u_j - (dt / lambda) e_j / b_j`` with ``lambda =
   spray_closed_loop_time_s`` and ``b_j`` the setup model's effect of a unit of flow on its
   own place (``nominal_spray_efficiency``, deliberately not the simulator's), clamped to the
   bounds; held after the coil head as the other loops are, dithered as they are.

:class:`SprayLoops` is the factory PI's part for the spray zones
(:class:`flatness.controllers.pi.PIController`); a stand without spray zones has none.
"""

from __future__ import annotations

import torch

from flatness.plant.twin import legendre_basis, spray_footprint, spray_zones
from flatness.stand import Stand


class SprayLoops:
    """The spray zones' integral loops of ``stand`` for ``batch`` coils (see the module
    docstring); ``params``: the factory PI's (:class:`~flatness.controllers.pi.PIParams`)."""

    def __init__(self, stand: Stand, params, batch: int, dt: float) -> None:
        self.columns = spray_zones(stand)
        sprays = [stand.actuators[j] for j in self.columns]
        self.n = len(sprays)
        self.low = torch.tensor([a.low for a in sprays])
        self.high = torch.tensor([a.high for a in sprays])
        self.reference = torch.tensor([a.reference for a in sprays])
        self.span = self.high - self.low
        self.integrator = self.reference.expand(batch, self.n).clone()
        if not self.n:
            return
        x = torch.tensor(stand.positions, dtype=torch.float32)
        s = legendre_basis(x)  # [zones, 4]
        self.residual = torch.eye(len(x)) - s @ torch.linalg.pinv(s)  # [zones, zones]
        centres = torch.tensor([a.position for a in sprays], dtype=torch.float32)
        width = params.nominal_spray_width
        w = torch.exp(-0.5 * ((x.unsqueeze(-1) - centres) / width) ** 2)  # [zones, sprays]
        self.weights = w / w.sum(0, keepdim=True)
        own = spray_footprint(centres, centres, width).diagonal()  # a unit's effect there
        self.gain = params.nominal_spray_efficiency * own
        self.deadband = params.spray_deadband
        self.rate = dt / params.spray_closed_loop_time_s
        self.dither = params.dither_frac

    def reset(self, rows: torch.Tensor) -> None:
        """New coils in the rows of ``rows`` (a mask): the flows at their reference."""
        if self.n:
            self.integrator[rows] = self.reference

    def warm_start(self, flows: torch.Tensor) -> None:
        """Take over from the flows in force ``[B, sprays]``."""
        if self.n:
            self.integrator = torch.minimum(torch.maximum(flows.float(), self.low), self.high)

    def control(self, error: torch.Tensor, holding: torch.Tensor, e_dither) -> torch.Tensor:
        """The flows' setpoints ``[B, sprays]`` for the zones' flatness error ``error``
        (measured minus target, ``[B, zones]``); ``holding`` ``[B]``: the loops on hold
        after the coil head; ``e_dither`` ``[B, sprays]`` unit draws."""
        r = error.float() @ self.residual.T
        e = r @ self.weights
        e = torch.sign(e) * torch.clamp(e.abs() - self.deadband, min=0.0)
        step = -self.rate * e / self.gain
        step = torch.where(holding.unsqueeze(-1), torch.zeros(()), step)
        self.integrator = torch.minimum(torch.maximum(self.integrator + step, self.low), self.high)
        flows = self.integrator + self.dither * self.span * e_dither
        return torch.minimum(torch.maximum(flows, self.low), self.high)
