"""The out-of-data warning: does a policy's rollout in the learned model stay where the log
supports the model?

Calibrated on the data (:func:`ood_reference`): the 99th percentile of the model's
disagreement at logged (state, setpoint) pairs of the evaluation coils, the range of the
logged setpoints on the train coils and the largest logged setpoint change per sample. A step
of a rollout is *outside* when the model's disagreement exceeds that percentile or the
setpoints leave the logged range or move faster than the log ever did
(:func:`ood_share`). By construction about 1 % of the logged steps are outside; a policy
whose rollouts have more than ``max_share`` (default 5 %) of their steps outside is flagged
(:func:`ood_verdict`): its scores in the model are extrapolations.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from flatness.data.limits import train_setpoints
from flatness.data.mdp import PREVIOUS

MAX_SHARE = 0.05  # share of outside steps above which a policy is flagged (5x the log's 1 %)
QUANTILE = 0.99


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
        "max_share": MAX_SHARE,
    }
    if meta["mdp"].get("name") == "history":  # the setpoints in force are in the frames
        step = (sp - obs[:, PREVIOUS]).abs().max(0).values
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


def ood_verdict(share: dict[str, float], ref: dict[str, Any]) -> str | None:
    """The warning text when a rollout's share of outside steps exceeds ``max_share``."""
    if share["share"] <= ref["max_share"]:
        return None
    reasons = [
        f"{100 * share[k]:.0f} % {label}"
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
        f"{100 * share['share']:.0f} % of its steps leave what the data supports "
        f"(> {100 * ref['max_share']:.0f} %): " + ", ".join(reasons) + "; its scores in the "
        "learned model are extrapolations"
    )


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
