"""A trained policy on disk: the actor, its normalisation and the mill's action bounds.

``policy.pt`` holds what it takes to rebuild the policy without the training config: the
actor kind and layers, its parameters (observation normalisation included), the action
bounds and the names of the observation and action entries. :func:`load_policy` returns
a TensorDict module that reads ``"observation"`` and writes ``"action"`` in physical
units, clamped to the bounds — what a mill would run, and what ``flatness-export`` reads.
A policy of setpoint increments (``mdp=history mdp.action=increment``) also writes
setpoints: the setpoints in force, read from its observation, plus its increment.

Example:
    >>> import torch, tempfile
    >>> from tensordict import TensorDict
    >>> from flatness.models import make_actor
    >>> stats = {"mean": [0.0] * 4, "std": [1.0] * 4}
    >>> actor = make_actor(stats, 4, hidden_sizes=[16])
    >>> low, high = torch.zeros(4), torch.ones(4) * 10
    >>> path = tempfile.mktemp(suffix=".pt")
    >>> save_policy(path, actor, "deterministic", {"hidden_sizes": [16], "activation": "relu"},
    ...             stats, low, high, {"algo": "sql"})
    >>> policy = load_policy(path)
    >>> a = policy(TensorDict({"observation": torch.randn(3, 4)}, [3]))["action"]
    >>> bool(((a >= low) & (a <= high)).all())
    True
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from flatness.cache import replace_atomically
from flatness.controllers.mpc import make_mpc_actor
from flatness.controllers.residual import make_residual_actor
from flatness.models.networks import make_actor, make_tanh_normal_actor, physical_policy

FORMAT_VERSION = 1
BUILDERS = {
    "deterministic": make_actor,
    "tanh_normal": make_tanh_normal_actor,
    "mpc": make_mpc_actor,  # a learned-model predictive controller (algo=mpc)
    "residual": make_residual_actor,  # a bounded correction on the learned MPC (algo.residual)
}


def save_policy(
    path: str | Path,
    actor: TensorDictModule,
    kind: str,
    networks: Mapping[str, Any],
    obs_stats: Mapping[str, Sequence[float]],
    low: torch.Tensor,
    high: torch.Tensor,
    info: Mapping[str, Any] | None = None,
    observation_names: Sequence[str] | None = None,
    increment: Mapping[str, Any] | None = None,
    action_names: Sequence[str] | None = None,
    stand: Mapping[str, Any] | None = None,
) -> None:
    """Write the policy file atomically (``info``: provenance, e.g. algo and run dir).
    ``increment``: a policy of setpoint increments, how it integrates them
    (:func:`flatness.data.mdp.increment_integration`; ``low``/``high`` are then the
    increments' spread). ``observation_names`` and ``action_names``: the entries' names
    (the stand's signals; default ``observation_<i>`` and ``action_<j>``); ``stand``: the
    description of the stand they belong to (:meth:`flatness.stand.Stand.to_dict`), for the
    export's units and plausibility ranges."""
    path = Path(path)
    n_obs, n_act = len(obs_stats.get("mean", [])), len(torch.as_tensor(low).reshape(-1))
    if observation_names is None:
        observation_names = [f"observation_{i}" for i in range(n_obs)]
    if action_names is None:
        action_names = [f"action_{j}" for j in range(n_act)]
    blob = {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "networks": dict(networks),
        "obs_stats": {k: list(map(float, v)) for k, v in obs_stats.items()},
        "low": torch.as_tensor(low, dtype=torch.float32).tolist(),
        "high": torch.as_tensor(high, dtype=torch.float32).tolist(),
        "observation_names": list(observation_names),
        "increment": None if increment is None else dict(increment),
        "action_names": list(action_names),
        "stand": None if stand is None else dict(stand),
        "state_dict": {k: v.detach().cpu() for k, v in actor.state_dict().items()},
        "info": dict(info or {}),
    }
    replace_atomically(path, lambda tmp: torch.save(blob, tmp))


def load_policy(
    path: str | Path, on_nonfinite: str = "raise", max_rate: Sequence[float] | None = None
) -> TensorDictSequential:
    """The physical-units policy saved by :func:`save_policy` (eval mode).

    ``on_nonfinite`` (``"raise"`` or ``"hold"``) and ``max_rate`` (per actuator, physical
    units per step) configure its :class:`~flatness.models.networks.ActionGuard`.
    """
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if blob.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: not a flatness policy file (format {blob.get('format_version')})"
        )
    actor = BUILDERS[blob["kind"]](blob["obs_stats"], len(blob["low"]), **blob["networks"])
    actor.load_state_dict(blob["state_dict"])
    policy = physical_policy(
        actor,
        torch.tensor(blob["low"]),
        torch.tensor(blob["high"]),
        on_nonfinite,
        max_rate,
        blob.get("increment"),
    )
    return policy.eval()


def policy_info(path: str | Path) -> dict[str, Any]:
    """The metadata of a policy file (everything but the parameters)."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    return {k: v for k, v in blob.items() if k != "state_dict"}
