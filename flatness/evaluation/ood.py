"""The out-of-data warning: does a policy's rollout in the learned model stay where the log
supports the model, as well as the controller it is compared with?

Calibrated on the data (:func:`ood_reference`): the 99th percentile of the model's
disagreement at logged (state, setpoint) pairs of the evaluation coils, the range of the
logged setpoints on the train coils and the largest logged setpoint change per sample. A step
of a rollout is *outside* when the model's disagreement exceeds that percentile or the
setpoints leave the logged range or move faster than the log ever did
(:func:`ood_share`). By construction about 1 % of the logged steps are outside.

A share of outside steps is evidence against a policy only where it is the policy's and not
the model's: a model that strays from the data along any closed loop puts the mill's own
controller outside too. So the line is drawn against the policy's *baseline*, the controller
the steady comparison plays in its place on the same rollouts (the same coils, the same
random numbers): the factory PI on the simulated mill; on a mill's own data the behaviour
clone of its logged controller (the mill's controller as the model plays it) and, without a
clone, the logged behaviour over the same windows (its one-step share: the model's
disagreement at each logged pair, the logged setpoints' range and moves). A policy whose
share ``p`` exceeds its baseline's ``b`` by both

    p > b + MARGIN   and   p > RATIO * b

is flagged (:func:`ood_flagged`, :func:`ood_verdict`): its scores in the model are
extrapolations the baseline's are not. ``MARGIN`` (4 points): where the baseline stays as
close to the data as the log itself (``b`` at the log's 1 %), the line is 5 %, five times
the log's share; ``RATIO`` (2): where the model already leaves the data on many of the
baseline's own steps, the policy must add at least as many outside steps again as the
baseline's scores rest on. The same controller as policy and baseline is never flagged,
whatever its share.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from flatness.data.limits import train_setpoints
from flatness.data.mdp import previous_slice

QUANTILE = 0.99
MARGIN = 0.04  # points of outside steps a policy may have beyond its baseline's share
RATIO = 2.0  # ... and times its baseline's share: flagged only above both


def ood_reference(
    td: TensorDictBase, meta: dict[str, Any], logged_disagreement: torch.Tensor
) -> dict[str, Any]:
    """The calibration: ``logged_disagreement`` (the model's one-step disagreement at logged
    pairs of the evaluation coils) and the train coils' setpoints."""
    obs, sp = train_setpoints(td, meta)
    ref = {
        "quantile": QUANTILE,
        "disagreement": float(torch.quantile(logged_disagreement.flatten(), QUANTILE)),
        "setpoint_low": sp.min(0).values.tolist(),
        "setpoint_high": sp.max(0).values.tolist(),
        "margin": MARGIN,
        "ratio": RATIO,
    }
    if meta["mdp"].get("name") == "history":  # the setpoints in force are in the frames
        step = (sp - obs[:, previous_slice(meta)]).abs().max(0).values
        ref["max_change"] = step.tolist()
    return ref


def ood_share(window: TensorDictBase, ref: dict[str, Any]) -> dict[str, float]:
    """The share of a rollout window's steps outside the data (any reason), and by reason."""
    disagreement = window["next", "model_disagreement"].squeeze(-1)
    high_d = disagreement > ref["disagreement"]
    action = window["action"]
    low, high = (torch.tensor(ref[k]).to(action) for k in ("setpoint_low", "setpoint_high"))
    span = (high - low).clamp_min(1e-12)
    outside_range = ((action < low - 1e-3 * span) | (action > high + 1e-3 * span)).any(-1)
    fast = torch.zeros_like(outside_range)
    if "max_change" in ref:
        change = action.diff(dim=1).abs()
        limit = torch.tensor(ref["max_change"]).to(action) * 1.001
        fast[:, 1:] = (change > limit).any(-1)
    outside = high_d | outside_range | fast
    return {
        "share": float(outside.float().mean()),
        "disagreement": float(high_d.float().mean()),
        "setpoint_range": float(outside_range.float().mean()),
        "setpoint_change": float(fast.float().mean()),
    }


def ood_limit(baseline: float) -> float:
    """The share of outside steps above which a policy is flagged, given its baseline's share
    on the same rollouts (the module docstring's rule)."""
    return max(baseline + MARGIN, RATIO * baseline)


def ood_flagged(share: float, baseline: float) -> bool:
    """Whether a policy with ``share`` of its steps outside leaves the data beyond its
    baseline, which has ``baseline`` of its steps outside on the same rollouts."""
    return share > ood_limit(baseline)


def _pct(share: float) -> str:
    return f"{100 * share:.1f} %"


def ood_verdict(
    share: dict[str, float], baseline: dict[str, float], name: str, ref: dict[str, Any]
) -> str | None:
    """The warning text where the policy's rollouts leave the data beyond its baseline's
    (:func:`ood_flagged`), naming both shares; None where they do not. ``share``,
    ``baseline``: :func:`ood_share` of the policy's and of its baseline's rollouts; ``name``:
    the baseline as the text names it (``"the factory PI"``)."""
    if not ood_flagged(share["share"], baseline["share"]):
        return None
    reasons = [
        f"{_pct(share[k])} {label}"
        for k, label in (
            (
                "disagreement",
                f"with model disagreement above the log's {100 * ref['quantile']:.0f}th percentile",
            ),
            ("setpoint_range", "with setpoints outside the logged range"),
            ("setpoint_change", "with setpoint changes faster than logged"),
        )
        if share[k] > 0
    ]
    return (
        f"{_pct(share['share'])} of its steps leave what the data supports against "
        f"{_pct(baseline['share'])} of {name}'s on the same windows (flagged above "
        f"{_pct(ood_limit(baseline['share']))}: {100 * MARGIN:.0f} points and {RATIO:g} times "
        "its baseline's share): " + ", ".join(reasons) + "; its scores in the learned model "
        "are extrapolations"
    )


def ood_check(share: dict[str, float], baseline: dict[str, float], name: str) -> dict[str, Any]:
    """What the summary keeps of the check: the policy's and its baseline's (``name``) shares
    of outside steps on the same rollouts, the line drawn from the baseline's
    (:func:`ood_limit`) and whether the policy is above it."""
    return {
        "name": name,
        "policy_share": share["share"],
        "baseline_share": baseline["share"],
        "limit": ood_limit(baseline["share"]),
        "flagged": ood_flagged(share["share"], baseline["share"]),
    }


@torch.no_grad()
def logged_disagreement(env_factory: Any, observation: torch.Tensor, action: torch.Tensor):
    """The PNN's disagreement at logged (observation, action) pairs: the reference that
    tells whether a policy drives the model beyond the data (mean and 95th percentile)."""
    env = env_factory(observation)
    start = env.reset()
    start["action"] = action
    d = env.step(start)["next", "model_disagreement"].flatten()
    return {
        "mean": float(d.mean()),
        "p95": float(torch.quantile(d, 0.95)),
        "p99": float(torch.quantile(d, 0.99)),
        "values": d,
    }


def disagreement_reference(pnn: dict[str, Any]) -> float:
    """The disagreement the data itself shows: the larger 95th percentile of the PNN's
    disagreement at logged (observation, action) pairs and along the PI's rollouts (of the
    paper protocol, ``pnn["paper"]``, where the PNN results are split by protocol)."""
    pi = pnn.get("paper", pnn)["pi"]
    return max(pnn["disagreement_logged"]["p95"], pi.get("disagreement_p95", 0.0))
