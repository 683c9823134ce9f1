"""A 6-high stand's roll shifting (:data:`flatness.plant.twin.SHIFTS`): the intermediate
roll moved axially, its tapered end nearer the strip edge or farther from it.

Shifting the tapered end inward (+) shortens the rolls' contact beyond the strip edge, so
the roll stack deflects less there: the edges get shorter against the quarters
(:data:`~flatness.plant.twin.SHIFT_SIGNS`), mostly through the quadratic and the quartic
shape components (``MillParams.eff_shift``, I per mm at the reference width; like the
bending's, its efficiency grows with the width, ``MillParams.width_factor``). The shift follows its
setpoint within its rate limit (a slow axial drive; mills move it mostly between coils) and
its bounds, without a lag of its own. No random numbers: a stand with it rolls the strip of
the stand without it.
"""

from __future__ import annotations

import torch

from flatness.plant.twin import ActuatorGroup
from flatness.stand import Stand


class Shifts(ActuatorGroup):
    """The roll shiftings of ``stand`` on a ``batch`` of coils: their positions ``value``
    ``[B, shifts]`` and the shape components they make (:meth:`profile`)."""

    def __init__(self, stand: Stand, params, batch: int, order: int, dtype) -> None:
        super().__init__(stand, "shift", params.sample_period_s, batch, dtype)
        eff = torch.tensor(params.eff_shift, dtype=dtype)  # [4] I per mm, per shape component
        if order > 4:  # no effect on the components beyond the quartic
            eff = torch.cat((eff, eff.new_zeros(order - 4)))
        self.efficiency = eff.expand(self.n, order)  # [shifts, K]

    def profile(self, width_factor: torch.Tensor) -> torch.Tensor:
        """``[B, K]``: the shape components the shifts make, their efficiency scaled by the
        coils' ``width_factor`` ``[B]`` (:meth:`~flatness.plant.mill.MillParams.width_factor`)."""
        return width_factor.unsqueeze(-1) * ((self.value - self.reference) @ self.efficiency)
