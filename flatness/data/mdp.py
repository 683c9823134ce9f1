"""The MDP builder: from a per-step log to transitions in TorchRL's offline layout.

``paper`` (Deng et al. 2023): observation = the four flatness values, action = the four
actuator setpoints, reward = ``-mean_i |flatness_i - target_i|`` of the next observation,
``target`` being ``mdp.target`` (the flatness target at the four sensors, in I; default
:data:`flatness.schema.DEFAULT_TARGET`; the paper's zero gives its Eq. 9). ``markov``: the
observation also holds the four actual actuator positions (columns ``<actuator>_actual``),
which makes the state Markov under actuator lag. Both observe the measured flatness itself,
as the paper does; the one target sets the reward and the factory PI of the simulated mill
alike (:class:`flatness.plant.PIController`).

Transitions never cross a coil boundary; the last transition of a coil is *truncated*
(rolling goes on), never *terminated*.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd
import torch
from tensordict import TensorDict

from flatness import schema
from flatness.schema import ConfigError

MDPS = ("paper", "markov")


def observation_names(mdp: str) -> tuple[str, ...]:
    """Names of the observation entries for ``mdp``."""
    if mdp == "paper":
        return schema.FLATNESS_NAMES
    if mdp == "markov":
        return schema.FLATNESS_NAMES + schema.ACTUAL_NAMES
    raise ConfigError(f"mdp.name must be one of {MDPS}, got {mdp!r}")


ACTIONS = ("absolute", "increment")


def check_mdp(
    mdp: str,
    action: str = "absolute",
    target: Sequence[float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
) -> tuple[float, ...]:
    """Reject an unknown mdp or action kind, or a target that is not four finite values
    inside the flatness ranges (Table 1, or ``bounds``), naming the config key; returns
    the target (default :data:`flatness.schema.DEFAULT_TARGET`)."""
    observation_names(mdp)
    if action not in ACTIONS:
        raise ConfigError(f"mdp.action must be one of {ACTIONS}, got {action!r}")
    target = schema.DEFAULT_TARGET if target is None else target
    try:
        values = tuple(float(v) for v in target)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"mdp.target must be 4 numbers [I], got {target!r}") from err
    if len(values) != schema.N_FLATNESS or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"mdp.target must be 4 finite numbers [I], got {list(target)!r}")
    ranges = schema.resolve_bounds(dict(bounds or {}))
    for name, v in zip(schema.FLATNESS_NAMES, values, strict=True):
        low, high = ranges[name]
        if not low <= v <= high:
            raise ConfigError(
                f"mdp.target: {v} I for {name} is outside its plausible range [{low}, {high}] "
                "(Table 1 or bounds.<signal>); give the flatness target at the 4 sensors in I"
            )
    return values


def reward(
    next_flatness: np.ndarray, target: Sequence[float] = schema.DEFAULT_TARGET
) -> np.ndarray:
    """``-mean_i |flatness_i - target_i|`` per row (paper Eq. 9 at zero target), ``[n, 1]``."""
    err = next_flatness[:, : schema.N_FLATNESS] - np.asarray(target, np.float32)
    return -np.abs(err).mean(-1, keepdims=True).astype(np.float32)


def action_bounds(
    action: str, bounds: dict[str, tuple[float, float]] | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of the stored action: the schema bounds, or +-range for increments."""
    low, high = schema.action_bounds(bounds)
    if action == "increment":
        span = high - low
        return -span, span
    return low, high


def transition_rows(piece: np.ndarray, action: str = "absolute") -> np.ndarray:
    """Rows ``i`` that start a transition ``i -> i + 1`` (both rows in one piece)."""
    same = piece[1:] == piece[:-1]  # row i and i + 1 in one piece
    if action == "increment" and len(same):
        prev = same[:-1].copy()
        same[1:] &= prev  # row i - 1 in the piece too: the previous setpoint exists
        same[0] = False
    return np.flatnonzero(same)


def transition_arrays(
    obs: np.ndarray,
    setpoint: np.ndarray,
    piece: np.ndarray,
    coil: np.ndarray,
    step: np.ndarray,
    action: str = "absolute",
    target: Sequence[float] = schema.DEFAULT_TARGET,
) -> dict[tuple[str, ...], np.ndarray]:
    """:func:`transitions` as numpy arrays keyed like the TensorDict (tuples of names)."""
    i = transition_rows(piece, action)
    same = piece[1:] == piece[:-1]
    last = np.ones(len(piece), dtype=bool)
    last[:-1] = ~same  # the last row of its piece
    n = len(i)
    act = setpoint[i] - setpoint[i - 1] if action == "increment" else setpoint[i]
    truncated = last[i + 1][:, None]

    def false() -> np.ndarray:
        return np.zeros((n, 1), dtype=bool)

    return {
        ("observation",): np.ascontiguousarray(obs[i], np.float32),
        ("action",): np.ascontiguousarray(act, np.float32),
        ("done",): false(),
        ("terminated",): false(),
        ("truncated",): false(),
        ("next", "observation"): np.ascontiguousarray(obs[i + 1], np.float32),
        ("next", "reward"): reward(obs[i + 1], target),
        ("next", "done"): truncated.copy(),
        ("next", "terminated"): false(),
        ("next", "truncated"): truncated,
        ("coil_id",): coil[i].astype(np.int64),
        ("step",): step[i].astype(np.int64),
    }


def transitions(
    obs: np.ndarray,
    setpoint: np.ndarray,
    piece: np.ndarray,
    coil: np.ndarray,
    step: np.ndarray,
    action: str = "absolute",
    target: Sequence[float] = schema.DEFAULT_TARGET,
) -> TensorDict:
    """Transitions between consecutive rows of the same piece (episode) of a coil.

    Args:
        obs: ``[N, d]`` observation rows, physical units.
        setpoint: ``[N, 4]`` actuator setpoints of the same rows.
        piece: ``[N]`` episode index; rows of a piece are consecutive samples.
        coil: ``[N]`` coil code stored as ``coil_id``.
        step: ``[N]`` sample index within the coil.
        action: ``"absolute"`` (the setpoint) or ``"increment"`` (setpoint minus the
            previous setpoint; the first row of a piece then has no transition).
        target: the flatness target at the 4 sensors [I] the reward measures against.
    """
    arrays = transition_arrays(obs, setpoint, piece, coil, step, action, target)
    td = TensorDict(batch_size=[len(arrays[("step",)])])
    for key, value in arrays.items():
        td.set(key, torch.from_numpy(value))
    return td


def build_transitions(
    log: pd.DataFrame,
    mdp: str = "paper",
    action: str = "absolute",
    target: Sequence[float] | None = None,
) -> tuple[TensorDict, list]:
    """Turn a clean per-step log held in memory into a transition TensorDict.

    The streaming path for files (:mod:`flatness.data.ingest`) validates first and ends in
    the same :func:`transitions`; this one trusts the log (each coil one piece).

    Args:
        log: per-step log (the historian format of docs/architecture.md), any row order.
        mdp: ``"paper"`` or ``"markov"``.
        action: ``"absolute"`` or ``"increment"``.
        target: ``mdp.target``, the flatness target of the reward [I] (default
            :data:`flatness.schema.DEFAULT_TARGET`).

    Returns:
        ``(td, coil_ids)``: ``td`` has batch ``[n]`` and keys ``observation``, ``action``,
        ``done/terminated/truncated`` and under ``next``: ``observation``, ``reward``,
        ``done``, ``terminated``, ``truncated``; plus ``coil_id`` (an index into
        ``coil_ids``, the sorted original ids) and ``step``.

    Example:
        >>> from flatness.plant.simulate import simulate_log
        >>> td, coils = build_transitions(simulate_log(num_coils=2, coil_length=4))
        >>> td.batch_size, int(td["next", "truncated"].sum()), coils
        (torch.Size([6]), 2, [1, 2])
    """
    target = check_mdp(mdp, action, target)
    obs_names = observation_names(mdp)
    missing = [c for c in ("coil_id", "step", *obs_names, *schema.ACTION_NAMES) if c not in log]
    if missing:
        raise ValueError(f"mdp {mdp!r} needs column(s) {missing}, which the log does not have")
    log = log.sort_values(["coil_id", "step"], kind="stable")
    codes, coil_ids = pd.factorize(log["coil_id"], sort=True)
    td = transitions(
        log[list(obs_names)].to_numpy(np.float32),
        log[list(schema.ACTION_NAMES)].to_numpy(np.float32),
        codes,
        codes,
        log["step"].to_numpy(np.int64),
        action,
        target,
    )
    return td, [v.item() if hasattr(v, "item") else v for v in coil_ids]
