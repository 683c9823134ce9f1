"""A stand's trims of what another loop owns: the deviation the flatness controller may add
to gauge control's own force setpoint (:func:`flatness.plant.twin.trim_columns`).

The twin's force then follows the sum of the two, as one hydraulic actuator does: gauge
control's part (its pass schedule and wander, :meth:`~flatness.plant.mill.MillPlant.twin_setpoint`)
and the trim, each through the force's first-order lag, the trim within its own declared
bounds and rate limit. What the shapemeter's controller measures as the disturbance is gauge
control's part (the force less the trim); the trim's actual value is its own position. A
trim's setpoint outside its bounds is clamped to them: whatever a controller commands, the
force never leaves gauge control's own by more than the declared trim. No random numbers.
"""

from __future__ import annotations

import torch

from flatness.plant.twin import ActuatorGroup, trim_columns, twin_index
from flatness.stand import Stand


class Trims(ActuatorGroup):
    """The trims of ``stand`` on a ``batch`` of coils: their actual values ``value`` ``[B,
    trims]``, following their setpoints (:meth:`move`) through the lag of the actuator they
    trim (``lag`` ``[4]``: the twin's actuators' one-sample lag factors)."""

    def __init__(self, stand: Stand, lag: torch.Tensor, dt: float, batch: int, dtype) -> None:
        self.disturbances = trim_columns(stand)[1]  # which of the stand's each trims
        # where the trimmed actuators sit among the twin's four: they follow through its lag
        self.twin = twin_index(tuple(stand.disturbance_names[k] for k in self.disturbances))
        super().__init__(stand, "trim", dt, batch, dtype, lag=lag[self.twin].to(dtype))
