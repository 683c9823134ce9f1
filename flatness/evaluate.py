"""Closed-loop evaluation: one code path for the true plant and the learned model.

:func:`closed_loop` rolls a policy (the factory PI, or a learned one in physical units) on
an environment — :class:`~flatness.plant.MillEnv` or :class:`~flatness.envs.PNNEnv`,
which it cannot tell apart — and :func:`flatness_stats` reduces the rollout to the
paper's figures: mean and std of |flatness| per state (Figs. 6–7) and the return.
:func:`compare_with_pi` runs a policy and the factory PI from the same initial states
with the same random numbers (the env is re-seeded for each) and gives the per-state
change of mean and STD of |flatness| in percent.

Example:
    >>> from flatness.plant import MillEnv, PIController
    >>> env = MillEnv(batch_size=4, coil_length=100, seed=0)
    >>> rollout = closed_loop(env, PIController(batch_size=4, seed=1), steps=20)
    >>> stats = flatness_stats(rollout)
    >>> len(stats["mean_abs"]), rollout["next", "reward"].shape
    (4, torch.Size([4, 20, 1]))
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from flatness import schema
from flatness.envs.pnn_env import MODES, STARTS
from flatness.params import Params
from flatness.plant.pi import PIController, PIParams


@dataclass
class EvalParams(Params):
    """``eval.*`` (``conf/eval/default.yaml``): how policies are evaluated."""

    episodes: int = 32  # E PNNEnv episodes per evaluation during training
    horizon: int = 50  # H steps per episode (the paper's evaluation episodes)
    final_episodes: int = 128  # episodes of the final comparison with PI (each env)
    mode: str = "ts1"  # PNNEnv: "ts1" (sampled, a random elite per step) or "mean"
    split: str = "test"  # initial states from this split's coils
    start: str = "coil_start"  # ... at coil starts or at "any" step
    plant: bool = True  # also on MillEnv (ground truth) when the data is the simulated mill
    seed: int = 1000  # fixed: every evaluation sees the same initial states and noise

    def check_values(self, key: str) -> None:
        for name in ("episodes", "horizon", "final_episodes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")
        for name, allowed in (("mode", MODES), ("start", STARTS),
                              ("split", ("train", "val", "test"))):  # fmt: skip
            if getattr(self, name) not in allowed:
                raise self.error(key, name, f"must be one of {allowed}")


@torch.no_grad()
def closed_loop(env: EnvBase, policy: Any, steps: int) -> TensorDictBase:
    """Roll ``policy`` on ``env`` for ``steps`` from a reset, without auto-reset.

    The env is wrapped in TorchRL's ``InitTracker`` (the PI sees coil starts in
    ``"is_init"``). To start a :class:`~flatness.envs.PNNEnv` where the true plant started,
    give it those states as its pool with ``draw="in_order"``.
    """
    tracked = TransformedEnv(env, InitTracker())
    start = tracked.reset()
    return tracked.rollout(steps, policy, auto_reset=False, tensordict=start,
                           break_when_any_done=False)  # fmt: skip


def flatness_stats(rollout: TensorDictBase) -> dict[str, Any]:
    """Mean and std of |flatness| per state over all rows and steps, and the mean return."""
    flat = rollout["next", "observation"][..., : schema.N_FLATNESS].abs()
    flat = flat.reshape(-1, schema.N_FLATNESS)
    ret = rollout["next", "reward"].sum(-2).mean()
    return {
        "mean_abs": flat.mean(0).tolist(),
        "std_abs": flat.std(0).tolist(),
        "mean_abs_all": float(flat.mean()),
        "return": float(ret),
    }


def percent_change(value: list[float], reference: list[float]) -> list[float]:
    """``100 (value − reference) / reference`` per entry (negative: a reduction)."""
    return [
        100.0 * (v - r) / r if r else float("nan") for v, r in zip(value, reference, strict=True)
    ]


def compare_with_pi(
    make_env: Any,
    policy: Any,
    steps: int,
    pi_seed: int,
    env_seed: int,
    pi_params: PIParams | None = None,
    sample_period_s: float = 0.2,
    bounds: dict[str, tuple[float, float]] | None = None,
) -> dict[str, Any]:
    """``policy`` and the factory PI on two fresh envs from ``make_env(seed)``.

    Both envs get ``env_seed``: the same initial states and the same disturbance and noise
    draws where the env's randomness does not depend on the actions (common random
    numbers). ``pi_params`` are the PI's (for the simulated mill: the controller that made
    the data). Returns both stats and the % change of the policy against PI.
    """
    env = make_env(env_seed)
    stats_policy = flatness_stats(closed_loop(env, policy, steps))
    env = make_env(env_seed)
    pi = PIController(pi_params, batch_size=int(env.batch_size[0]),
                      sample_period_s=sample_period_s, bounds=bounds, seed=pi_seed)  # fmt: skip
    stats_pi = flatness_stats(closed_loop(env, pi, steps))
    return {
        "policy": stats_policy,
        "pi": stats_pi,
        "mean_abs_change_pct": percent_change(stats_policy["mean_abs"], stats_pi["mean_abs"]),
        "std_abs_change_pct": percent_change(stats_policy["std_abs"], stats_pi["std_abs"]),
        "return_gain": stats_policy["return"] - stats_pi["return"],
    }
