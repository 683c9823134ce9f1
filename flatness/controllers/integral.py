"""The simple controller a learned one must beat: integral action on the factory PI's
shape-component loops with the setup model's efficiencies (:class:`IntegralController`); its
gain is tuned from the log (:func:`flatness.evaluation.steady.log_tuned_integral`) or swept
by the ranking zoo."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from flatness import schema
from flatness.controllers.pi import PIParams
from flatness.plant.mill import COMPONENT_NAMES, legendre_basis


class IntegralController(TensorDictModuleBase):
    """A fixed linear controller: pure integral action on the PI's shape-component loops with
    the setup model's efficiencies, ``s ← s − gain · c_k / b_k`` per sample (``c = S⁻¹ (y −
    target)``, no deadband), the rolling force held. ``gain`` is the share of the nominal
    error cancelled per sample; with the stand's dead time large gains are unstable."""

    def __init__(self, gain: float, pi: PIParams, bounds, target, batch_size: int) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["flatness", "is_init"], ["action"]
        self.gain = float(gain)
        s_inv = torch.linalg.inv(legendre_basis(torch.tensor(pi.sensor_positions)))
        eff = pi.nominal_efficiency()
        k = torch.zeros(schema.N_ACTIONS, schema.N_FLATNESS)  # actuators x sensors
        for act, comp in pi.loops.items():
            j = schema.ACTION_NAMES.index(act)
            c = COMPONENT_NAMES.index(comp)
            k[j] = s_inv[c] / eff[c, j]
        self.k = k
        self.low, self.high = schema.action_bounds(bounds)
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
