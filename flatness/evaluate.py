"""Closed-loop evaluation: one code path for the true plant and the learned model.

:func:`closed_loop` rolls a policy (the factory PI, or a learned one in physical units) on
an environment — :class:`~flatness.plant.MillEnv` or :class:`~flatness.envs.PNNEnv`,
which it cannot tell apart — and :func:`flatness_stats` reduces the rollout to the
paper's figures: mean and std of |flatness| per state (Figs. 6–7) and the return.

Example:
    >>> from flatness.plant import MillEnv, PIController
    >>> env = MillEnv(batch_size=4, coil_length=100, seed=0)
    >>> rollout = closed_loop(env, PIController(batch_size=4, seed=1), steps=20)
    >>> stats = flatness_stats(rollout)
    >>> len(stats["mean_abs"]), rollout["next", "reward"].shape
    (4, torch.Size([4, 20, 1]))
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from flatness import schema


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
