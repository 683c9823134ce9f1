"""The yardsticks beside every "% vs PI" on the true plant, as controller factories for an
environment: the factory PI without operators and dither, the re-tuned PI
(:mod:`flatness.controllers.pi`), the oracle (:class:`flatness.controllers.oracle.OneStepMPC`,
a one-step MPC on the true state), holding the setpoints and the simple controller tuned
from the log (:class:`flatness.controllers.integral.IntegralController`: integral action on
the setup model's efficiencies, its gain chosen in the learned model)."""

from __future__ import annotations

from typing import Any

from flatness.controllers.handover import HoldSetpoints
from flatness.controllers.integral import IntegralController, pi_loop_law
from flatness.controllers.oracle import OneStepMPC
from flatness.controllers.pi import PIParams, quiet_pi_params, retuned_pi_params
from flatness.evaluation.rollout import env_target, factory_pi
from flatness.stand import Stand, paper


def plant_baselines(
    pi_params: PIParams,
    mill: Any,
    seed: int,
    sample_period_s: float,
    stand: Stand | None,
    log_tuned: float | None = None,
) -> dict[str, Any]:
    """The yardsticks of the steady protocol on the true plant, as controller factories:
    the PI without operators and dither, the re-tuned PI, the oracle (a one-step MPC that
    reads the plant's true state) and holding the setpoints;
    given ``log_tuned``, the integral controller of that gain (:class:`IntegralController`,
    its gain tuned from the log: :func:`flatness.evaluation.steady.log_tuned_integral`)."""

    def pi(params):
        return lambda env: factory_pi(env, seed, params, sample_period_s, stand)

    out = {
        "pi_quiet": pi(quiet_pi_params(pi_params)),
        "pi_retuned": pi(retuned_pi_params(pi_params, mill)),
        "oracle": lambda env: OneStepMPC(env, target=env_target(env).tolist()),
        "hold": lambda env: HoldSetpoints(),
    }
    if log_tuned is not None:
        law = pi_loop_law(pi_params, paper() if stand is None else stand)
        out["integral_log_tuned"] = integral(log_tuned, law, stand)
    return out


def integral(gain: float, law: Any, stand: Stand | None) -> Any:
    """A factory of the :class:`IntegralController` of ``gain`` on ``law`` (``[actuators,
    sensors]``, :mod:`flatness.controllers.integral`) for an env on ``stand`` (default the
    paper's), aimed at its target."""
    stand = paper() if stand is None else stand
    return lambda env: IntegralController(
        gain, law, stand, env_target(env).tolist(), int(env.batch_size[0])
    )


INTEGRAL_GAINS = (0.03, 0.08, 0.2, 0.5, 1.0, 1.6)  # the ranking zoo's and the tuning's grid
