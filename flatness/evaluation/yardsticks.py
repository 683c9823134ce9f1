"""The yardsticks beside every "% vs PI" on the true plant: the factory PI without
operators and dither, the re-tuned PI, the oracle one-step MPC
(:class:`flatness.plant.reference.OneStepMPC`, the upper bound), holding the setpoints
(the lower bound) and the simple controller tuned from the log (:class:`IntegralController`:
integral action on the setup model's efficiencies, its gain chosen in the learned model)."""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from flatness import schema
from flatness.evaluation.handover import HoldSetpoints
from flatness.evaluation.rollout import env_target, factory_pi
from flatness.plant.mill import COMPONENT_NAMES, legendre_basis
from flatness.plant.pi import PIParams
from flatness.plant.reference import OneStepMPC


def retuned_pi_params(pi: PIParams, mill: Any) -> PIParams:
    """What a control engineer does with the factory PI in an afternoon, knowing the plant:
    the nominal efficiencies replaced by the true ones at the reference point (``mill``'s
    ``eff_*``: the setup model's mismatch gone, couplings still ignored), every shift tuned
    alike (no slow shift, no jitter), the closed-loop time constants at 1 s, the deadbands
    halved, no operator interventions and no dither."""
    return dataclasses.replace(
        pi,
        nominal_eff_force=list(mill.eff_force),
        nominal_eff_wr=list(mill.eff_wr),
        nominal_eff_ir=list(mill.eff_ir),
        nominal_eff_tilt=list(mill.eff_tilt),
        nominal_time_constant_s=list(mill.actuator_time_constant_s),
        shift_lambda_factors=[1.0, 1.0, 1.0],
        tuning_jitter_sd=0.0,
        closed_loop_time_s=[1.0, 1.0, 1.0, 1.0],
        deadband=[d / 2 for d in pi.deadband],
        operator_rate_per_s=0.0,
        dither_frac=0.0,
    )


def quiet_pi_params(pi: PIParams) -> PIParams:
    """The factory PI without operator interventions and dither."""
    return dataclasses.replace(pi, operator_rate_per_s=0.0, dither_frac=0.0)


def plant_baselines(
    pi_params: PIParams,
    mill: Any,
    seed: int,
    sample_period_s: float,
    bounds: dict[str, tuple[float, float]] | None,
    log_tuned: float | None = None,
) -> dict[str, Any]:
    """The yardsticks of the steady protocol on the true plant, as controller factories:
    the PI without operators and dither, the re-tuned PI, the oracle one-step MPC (the upper
    bound; it reads the plant's true state) and holding the setpoints (the lower bound);
    given ``log_tuned``, the integral controller of that gain (:class:`IntegralController`,
    its gain tuned from the log: :func:`flatness.evaluation.steady.log_tuned_integral`)."""

    def pi(params):
        return lambda env: factory_pi(env, seed, params, sample_period_s, bounds)

    out = {
        "pi_quiet": pi(quiet_pi_params(pi_params)),
        "pi_retuned": pi(retuned_pi_params(pi_params, mill)),
        "oracle": lambda env: OneStepMPC(env, target=env_target(env).tolist()),
        "hold": lambda env: HoldSetpoints(),
    }
    if log_tuned is not None:
        out["integral_log_tuned"] = integral(log_tuned, pi_params, bounds)
    return out


def integral(gain: float, pi: PIParams, bounds) -> Any:
    """A factory of the :class:`IntegralController` of ``gain`` for an env, aimed at its
    target."""
    return lambda env: IntegralController(
        gain, pi, bounds, env_target(env).tolist(), int(env.batch_size[0])
    )


INTEGRAL_GAINS = (0.03, 0.08, 0.2, 0.5, 1.0, 1.6)  # the ranking zoo's and the tuning's grid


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
