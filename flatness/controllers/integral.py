"""The simple controller a learned one must beat: integral action on a static law of the
shape (:class:`IntegralController`), the law being the factory PI's shape-component loops with
the setup model's efficiencies (:func:`pi_loop_law`) or, where the PI's setup model is not
known (a mill's own data), the least-squares inverse of the steady gains identified from the
log (:func:`identified_law`); its gain is tuned from the log
(:func:`flatness.evaluation.steady.log_tuned_integral`) or swept by the ranking zoo."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from flatness.controllers.pi import PIParams
from flatness.plant.twin import ACTUATOR_NAMES, COMPONENT_NAMES, shape_inverse
from flatness.stand import Stand

# the actuator another loop owns (gauge control): the simple controller holds it
HELD = ("rolling_force_kN",)


def pi_loop_law(pi: PIParams, stand: Stand) -> torch.Tensor:
    """``[actuators, sensors]``: each looped actuator cancels its shape component
    (``c = S^-1 y``, the stand's sensor model) by the setup model's efficiency, as the
    factory PI's loops pair them."""
    s_inv = shape_inverse(stand.positions)
    eff = pi.nominal_efficiency()
    k = torch.zeros(stand.n_actions, stand.n_flatness)  # actuators x sensors
    for act, comp in pi.loops.items():
        if act not in stand.action_names:
            continue  # no such loop on this stand (the PI's own rule)
        j = stand.action_names.index(act)
        c = COMPONENT_NAMES.index(comp)
        k[j] = s_inv[c] / eff[c, ACTUATOR_NAMES.index(act)]
    return k


def identified_law(gains: torch.Tensor, stand: Stand, held: Sequence[str] = HELD) -> torch.Tensor:
    """``[actuators, sensors]``: the least-squares inverse of the steady gains ``gains``
    (``[sensors, actuators]``, flatness per actuator unit, as the log identifies them) over
    the actuators not ``held``, so that one full step cancels as much of the flatness error
    as those actuators can; the held ones' rows are zero."""
    moved = [j for j, n in enumerate(stand.action_names) if n not in held]
    k = torch.zeros(stand.n_actions, stand.n_flatness)
    k[moved] = torch.linalg.pinv(gains.double()[:, moved]).float()
    return k


class IntegralController(TensorDictModuleBase):
    """A fixed linear controller: pure integral action on a static law ``k`` (``[actuators,
    sensors]``: :func:`pi_loop_law` or :func:`identified_law`), ``s <- s - gain * k (y -
    target)`` per sample, no deadband, the rolling force held (its row of ``k`` is zero).
    ``gain`` is the share of the error the law cancels per sample; with the stand's dead time
    large gains are unstable."""

    def __init__(self, gain: float, k: torch.Tensor, stand: Stand, target, batch_size: int) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["flatness", "is_init"], ["action"]
        self.gain = float(gain)
        self.k = torch.as_tensor(k, dtype=torch.float32)
        if not torch.isfinite(self.k).all():
            raise ValueError("IntegralController: the law k holds a non-finite entry")
        self.low, self.high = stand.action_bounds()
        self.target = torch.as_tensor(target, dtype=torch.float32)
        self.setpoint = None
        self.batch_size = batch_size

    def warm_start(self, setpoints: torch.Tensor) -> None:
        self.setpoint = torch.as_tensor(setpoints, dtype=torch.float32).clone()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.setpoint is None:
            raise RuntimeError("IntegralController acts only after warm_start(setpoints)")
        err = tensordict.get("flatness") - self.target
        sp = self.setpoint - self.gain * err @ self.k.T
        self.setpoint = torch.minimum(torch.maximum(sp, self.low), self.high)
        tensordict.set("action", self.setpoint.clone())
        return tensordict
