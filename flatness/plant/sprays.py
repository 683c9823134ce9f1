"""The spray zones of the work rolls' cooling: local actuators across the width.

A cold mill cools its work rolls with sprays in zones across the barrel; more coolant in a
zone cools the roll there, its diameter shrinks, the strip is reduced less at that place and
its fibres there come out shorter: a local influence that bending, whose shapes span the
whole width, cannot give. The physics, per spray zone ``j`` with centre ``p_j`` (the stand's
``position``) and coolant flow ``u_j`` (the stand's unit, %):

* the valves follow their setpoints within the stand's rate limit and bounds, at once;
* the roll's surface answers with a first-order thermal lag (``spray_time_constant_s``):
  ``h_j <- h_j + (1 - exp(-dt / tau)) (u_j - u_ref_j - h_j)``;
* the flatness it makes at zone ``k`` is ``spray_efficiency * G[k, j] * h_j``, ``G`` the
  zone's Gaussian footprint of std ``spray_width`` less its mean across the strip
  (:func:`flatness.plant.twin.spray_footprint`), on the shapemeter as late as the rest of
  the profile.

No random numbers: a stand without spray zones rolls as before, and one with them rolls the
same strip.
"""

from __future__ import annotations

import math

import torch

from flatness.plant.twin import ActuatorGroup, spray_footprint
from flatness.stand import Stand


class SprayZones(ActuatorGroup):
    """The spray zones of ``stand`` (its actuators with a position) on a ``batch`` of coils:
    flows (``value``), the roll's thermal state, and the flatness they make at the zones, delayed by
    ``delay`` samples."""

    def __init__(self, stand: Stand, params, batch: int, delay: int, dtype=torch.float32):
        super().__init__(stand, "spray", params.sample_period_s, batch, dtype)
        centres = [stand.actuators[j].position for j in self.columns]
        self.influence = params.spray_efficiency * spray_footprint(
            stand.positions, centres, params.spray_width
        ).to(dtype)  # [zones, sprays], I per unit of flow
        self._gain = 1.0 - math.exp(-params.sample_period_s / params.spray_time_constant_s)
        self.dtype = dtype
        self.heat = torch.zeros(batch, self.n, dtype=dtype)
        self.buffer = torch.zeros(delay + 1, batch, stand.n_flatness, dtype=dtype)  # [0] newest

    def reset(self, idx: torch.Tensor) -> None:
        """New coils in the rows ``idx``: the flows at their reference, the rolls' surface at
        its steady state."""
        super().reset(idx)
        self.heat[idx] = 0.0
        self.buffer[:, idx] = 0.0

    def step(self, setpoint: torch.Tensor) -> torch.Tensor:
        """One sample for the flows' ``setpoint`` ``[B, sprays]``: the flatness they make at
        the zones as the shapemeter sees it now ``[B, zones]``."""
        flow = self.move(setpoint.to(self.dtype))
        self.heat = self.heat + self._gain * (flow - self.reference - self.heat)
        now = self.heat @ self.influence.T
        self.buffer = torch.cat((now.unsqueeze(0), self.buffer[:-1]), 0)
        return self.buffer[-1]
