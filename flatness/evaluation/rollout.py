"""Closed-loop rollouts: one code path for the true plant and the learned models.

:func:`closed_loop` rolls a policy (the factory PI, or a learned one in physical units) on
an environment — :class:`~flatness.envs.MillEnv` or :class:`~flatness.envs.PNNEnv`,
which it cannot tell apart — and :func:`flatness_stats` reduces the rollout to the
paper's figures: mean and std of |flatness| per state (Figs. 6–7) and the return.
:func:`factory_pi` builds the PI a comparison runs, aimed at the environment's own target.

Example:
    >>> from flatness.envs import MillEnv
    >>> from flatness.controllers.pi import PIController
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
from torchrl.envs import CatFrames, Compose, EnvBase, InitTracker, TransformedEnv

from flatness.controllers.pi import PIController, PIParams
from flatness.stand import Stand


@torch.no_grad()
def closed_loop(env: EnvBase, policy: Any, steps: int) -> TensorDictBase:
    """Roll ``policy`` on ``env`` for ``steps`` from a reset, without auto-reset.

    The env is wrapped in TorchRL's ``InitTracker`` (the PI sees coil starts in
    ``"is_init"``) and, for an env of the history MDP (``env.history``), in ``CatFrames``,
    which stacks its frames at ``"observation"`` (the policy's observation; the PI reads
    ``"flatness"``). To start a :class:`~flatness.envs.PNNEnv` where the true plant started,
    give it those states as its pool with ``draw="in_order"``.
    """
    tracked = TransformedEnv(env, history_transform(getattr(env, "history", None)))
    start = tracked.reset()
    return tracked.rollout(
        steps, policy, auto_reset=False, tensordict=start, break_when_any_done=False
    )


def history_transform(history: int | None) -> Compose:
    """What :func:`closed_loop` puts on an env: ``InitTracker`` and, for a history MDP
    (``history`` frames), ``CatFrames`` stacking ``"observation"`` in place, oldest first
    (the stacking :func:`flatness.data.mdp.history_index` reproduces for the dataset)."""
    parts = [InitTracker()]
    if history is not None:
        parts.append(CatFrames(history, -1, in_keys=["observation"], out_keys=["observation"]))
    return Compose(*parts)


def next_flatness(rollout: TensorDictBase) -> torch.Tensor:
    """The measured flatness after each step, ``("next", "flatness")`` (every flatness env
    gives it); NaN at a zone the strip does not cover (``("next", "coverage")``, a measuring
    roll's), so that no statistic reads it as flatness."""
    flat = rollout["next", "flatness"]
    if ("next", "coverage") not in rollout.keys(True):
        return flat
    return torch.where(rollout["next", "coverage"], flat, torch.nan)


def flatness_stats(rollout: TensorDictBase, target: torch.Tensor | None = None) -> dict[str, Any]:
    """Mean and std of |flatness - target| per state over all rows and steps (``target``:
    ``mdp.target``, default zero at every zone; what the reward measures), and the mean
    return."""
    flat = next_flatness(rollout)
    target = torch.zeros(flat.shape[-1]) if target is None else target
    ret = rollout["next", "reward"].sum(-2).mean()
    return {**error_stats((flat - target.to(flat)).abs()), "return": float(ret)}


def error_stats(err: torch.Tensor) -> dict[str, Any]:
    """Mean and std per state of |flatness - target| samples ``err`` (``[..., zones]``, over
    every row and step), and the mean over all of them; a sample that is NaN (a zone off
    the strip) is not one (a state without any: NaN)."""
    flat = err.reshape(-1, err.shape[-1])
    ok = torch.isfinite(flat)
    if ok.all():
        return {
            "mean_abs": flat.mean(0).tolist(),
            "std_abs": flat.std(0).tolist(),
            "mean_abs_all": float(flat.mean()),
        }
    n = ok.sum(0).to(flat.dtype)
    x = torch.where(ok, flat, 0.0)
    mean = x.sum(0) / n
    var = torch.where(ok, flat - mean, 0.0).square().sum(0) / (n - 1)
    return {
        "mean_abs": mean.tolist(),
        "std_abs": var.sqrt().tolist(),
        "mean_abs_all": float(x.sum() / ok.sum()),
    }


def pi_return(
    env: EnvBase,
    steps: int,
    pi_seed: int,
    pi_params: PIParams | None = None,
    sample_period_s: float = 0.2,
    stand: Stand | None = None,
) -> float:
    """The factory PI's mean return on ``env``: the baseline of the learning curve when
    ``env`` is built like the curve's evaluation env (same episodes, same random numbers)."""
    pi = factory_pi(env, pi_seed, pi_params, sample_period_s, stand)
    return flatness_stats(closed_loop(env, pi, steps), env_target(env))["return"]


def factory_pi(
    env: EnvBase,
    pi_seed: int,
    pi_params: PIParams | None = None,
    sample_period_s: float = 0.2,
    stand: Stand | None = None,
    target: list[float] | None = None,
) -> PIController:
    """The factory PI (``pi_params``, default :class:`PIParams`) for every row of ``env``
    on ``stand`` (default the paper's), regulating to the env's own target (``mdp.target``:
    one target for reward and PI) or to ``target``; on the simulated mill, on its pass
    schedule."""
    plant = getattr(getattr(env, "base_env", env), "plant", None)
    return PIController(
        pi_params if pi_params is not None else PIParams(),
        batch_size=int(env.batch_size[0]),
        sample_period_s=sample_period_s,
        stand=stand,
        seed=pi_seed,
        observation_key="flatness",
        target=env_target(env).tolist() if target is None else list(target),
        mill=None if plant is None else plant.params,
    )


def env_target(env: EnvBase) -> torch.Tensor:
    """The flatness target an environment's reward measures against (``mdp.target``)."""
    base = getattr(env, "base_env", env)
    target = getattr(base, "target", None)
    if target is None:
        raise ValueError(f"{type(base).__name__} has no flatness target (env.target)")
    return target.detach().cpu()
