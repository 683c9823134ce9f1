"""The yardsticks beside every "% vs PI" on the true plant: the factory PI without
operators and dither, the re-tuned PI, the oracle one-step MPC
(:class:`flatness.plant.reference.OneStepMPC`, the upper bound) and holding the setpoints
(the lower bound)."""

from __future__ import annotations

import dataclasses
from typing import Any

from flatness.evaluation.handover import HoldSetpoints
from flatness.evaluation.rollout import env_target, factory_pi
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
) -> dict[str, Any]:
    """The yardsticks of the steady protocol on the true plant, as controller factories:
    the PI without operators and dither, the re-tuned PI, the oracle one-step MPC (the upper
    bound; it reads the plant's true state) and holding the setpoints (the lower bound)."""

    def pi(params):
        return lambda env: factory_pi(env, seed, params, sample_period_s, bounds)

    return {
        "pi_quiet": pi(quiet_pi_params(pi_params)),
        "pi_retuned": pi(retuned_pi_params(pi_params, mill)),
        "oracle": lambda env: OneStepMPC(env, target=env_target(env).tolist()),
        "hold": lambda env: HoldSetpoints(),
    }
