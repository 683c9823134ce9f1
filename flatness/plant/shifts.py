"""A 6-high stand's roll shifting (:data:`flatness.plant.twin.SHIFTS`): the intermediate
roll moved axially, its tapered end nearer the strip edge or farther from it.

Shifting the tapered end inward (+) shortens the rolls' contact beyond the strip edge, so
the roll stack deflects less there: the edges get shorter against the quarters
(:data:`~flatness.plant.twin.SHIFT_SIGNS`), mostly through the quadratic and the quartic
shape components (``MillParams.eff_shift``, I per mm at the reference width; like the
bending's, its efficiency grows with the width, ``width_exponent``). The shift follows its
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
        super().__init__(stand, "shift", params.sample_period_s, dtype)
        eff = torch.tensor(params.eff_shift, dtype=dtype)  # [4] I per mm, per shape component
        if order > 4:  # no effect on the components beyond the quartic
            eff = torch.cat((eff, eff.new_zeros(order - 4)))
        self.efficiency = eff.expand(self.n, order)  # [shifts, K]
        self.width_exponent = params.width_exponent
        self.width_ref_mm = params.width_ref_mm
        self.value = self.reference.expand(batch, self.n).clone()

    def reset(self, idx: torch.Tensor) -> None:
        """New coils in the rows ``idx``: the shifts at their reference."""
        self.value[idx] = self.reference

    def step(self, setpoint: torch.Tensor) -> torch.Tensor:
        """One sample for the shifts' ``setpoint`` ``[B, shifts]``: clamped to the bounds,
        within the rate limit; returns the new ``value``."""
        self.value = self.follow(self.value, setpoint)
        return self.value

    def profile(self, width_mm: torch.Tensor) -> torch.Tensor:
        """``[B, K]``: the shape components the shifts make at strip width ``width_mm``."""
        scale = (width_mm / self.width_ref_mm) ** self.width_exponent
        return scale.unsqueeze(-1) * ((self.value - self.reference) @ self.efficiency)
