"""The paper's protocol: a policy and the factory PI from the same coil starts, for
``eval.horizon`` steps, with the same random numbers (:func:`compare_with_pi`), in the
learned model and on the true plant."""

from __future__ import annotations

from typing import Any

import torch

from flatness.controllers.pi import PIParams
from flatness.evaluation.rollout import (
    closed_loop,
    env_target,
    factory_pi,
    flatness_stats,
    next_flatness,
)
from flatness.evaluation.statistics import (
    N_BOOT,
    finite_mean,
    paired_bootstrap,
    percent_change,
)
from flatness.evaluation.testbed import Testbed
from flatness.stand import Stand


def compare_with_pi(
    make_env: Any,
    policy: Any,
    steps: int,
    pi_seed: int,
    env_seed: int,
    pi_params: PIParams | None = None,
    sample_period_s: float = 0.2,
    stand: Stand | None = None,
    n_boot: int = N_BOOT,
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """``policy`` and the factory PI on two fresh envs from ``make_env(seed)``.

    Both envs get ``env_seed``: the same initial states and the same disturbance and noise
    draws where the env's randomness does not depend on the actions (common random
    numbers: PI against itself gives exactly 0 %). ``pi_params`` are the PI's (for the
    simulated mill: the controller that made the data). Returns the comparison — both
    stats, the % change of mean and STD of |flatness| per state with paired bootstrap 95 %
    intervals over episodes, the same split into the head end (the steps in which the PI
    holds its presets) and the rest — and the traces (signed flatness ``[B, T, 4]`` of
    policy and PI, their actions ``[B, T, 4]`` in physical units, the initial observations
    ``[B, obs_dim]`` and the model disagreement where the env reports it).
    """
    params = pi_params if pi_params is not None else PIParams()
    rollouts = {}
    for name in ("policy", "pi"):
        env = make_env(env_seed)
        target = env_target(env)
        actor = (
            policy if name == "policy" else factory_pi(env, pi_seed, params, sample_period_s, stand)
        )
        rollouts[name] = closed_loop(env, actor, steps)
    stats = {k: flatness_stats(v, target) for k, v in rollouts.items()}
    flat = {k: next_flatness(v) for k, v in rollouts.items()}
    err = {k: v - target for k, v in flat.items()}  # what the reward measures
    head = min(steps, int(round(params.start_delay_s / sample_period_s)))
    phases = {}
    for phase, sl in (("head", slice(0, head)), ("rest", slice(head, steps))):
        if sl.start == sl.stop:
            continue
        mp = finite_mean(err["policy"][:, sl].abs(), (0, 1)).tolist()
        mq = finite_mean(err["pi"][:, sl].abs(), (0, 1)).tolist()
        phases[phase] = {
            "steps": [sl.start, sl.stop],
            "policy_mean_abs": mp,
            "pi_mean_abs": mq,
            "mean_abs_change_pct": percent_change(mp, mq),
        }
    result = {
        "policy": stats["policy"],
        "pi": stats["pi"],
        "mean_abs_change_pct": percent_change(stats["policy"]["mean_abs"], stats["pi"]["mean_abs"]),
        "std_abs_change_pct": percent_change(stats["policy"]["std_abs"], stats["pi"]["std_abs"]),
        "ci95": paired_bootstrap(err["policy"].abs(), err["pi"].abs(), n_boot, env_seed),
        "return_gain": stats["policy"]["return"] - stats["pi"]["return"],
        "phases": phases,
        "episodes": int(flat["policy"].shape[0]),
        "steps": steps,
    }
    traces = {f"{k}_flatness": v.clone() for k, v in flat.items()}
    # what the actuators did (the commanded setpoints, physical units, [B, T, 4]) and where
    # the episodes started (the same for both: common random numbers)
    traces.update({f"{k}_action": v["action"].clone() for k, v in rollouts.items()})
    traces["initial_observation"] = rollouts["policy"]["observation"][:, 0].clone()
    for k, v in rollouts.items():
        if ("next", "model_disagreement") in v.keys(True):
            d = v["next", "model_disagreement"].squeeze(-1)
            traces[f"{k}_disagreement"] = d
            result[k]["disagreement_mean"] = float(d.mean())
            result[k]["disagreement_p95"] = float(torch.quantile(d.flatten(), 0.95))
    return result, traces


def in_model(bench: Testbed, policy: Any) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The paper's protocol in the learned model: ``final_episodes`` episodes of ``horizon``
    steps from the evaluation split's coil starts, the policy against the factory PI."""
    p = bench.params
    return compare_with_pi(
        lambda s: bench.pnn_env(p.final_episodes, s),
        policy,
        p.horizon,
        pi_seed=p.seed,
        env_seed=p.seed,
        **bench.pi_kwargs,
    )


def on_plant(bench: Testbed, policy: Any) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The paper's protocol on the true plant: the same coils and random numbers for the
    policy and the factory PI, from the coil starts."""
    p = bench.params
    return compare_with_pi(
        lambda s: bench.mill_env(s, p.horizon),
        policy,
        p.horizon,
        pi_seed=p.seed,
        env_seed=p.seed,
        **bench.pi_kwargs,
    )
