"""The MDP builder: from a per-step log to transitions in TorchRL's offline layout.

The signals are the stand's (:class:`flatness.stand.Stand`; the paper's four flatness
zones and four actuators by default). ``paper`` (Deng et al. 2023): observation = the
flatness values, action = the actuator setpoints, reward = ``-mean_i |flatness_i -
target_i|`` of the next observation, ``target`` being ``mdp.target`` (the flatness target at
the zones, in I; default the stand's; the paper's zero gives its Eq. 9). ``markov``: the
observation also holds the actual actuator positions (columns ``<actuator>_actual``), which
makes the state Markov under actuator lag. ``history``: a policy with memory; each sample
gives one *frame* (the flatness values, the setpoints in force when they were measured,
i.e. the previous action, and the actual positions where the log has them) and the policy
observes the last ``mdp.history`` frames side by side, oldest first, as TorchRL's
``CatFrames`` stacks them at run time (padded at a piece's first transition by repeating its
first frame; never across a coil, a piece or a split). The dataset stores the frames once
(``observation`` and ``("next", "observation")`` are frames); the stacked observation is
built where it is used (:func:`history_index`, :func:`stack_history`: the replay buffer on
sampling, ``CatFrames`` in the environments). Every observation and frame ends with the
stand's measured disturbances (``stand.disturbances``: the force under gauge control), which
a policy reads and never sets: the action holds the setpoints of the stand's actuators only.
All of them observe the measured flatness itself, as the paper does; the one target sets the
reward and the factory PI of the simulated mill alike
(:class:`flatness.controllers.pi.PIController`).

Transitions never cross a coil boundary; the last transition of a coil is *truncated*
(rolling goes on), never *terminated*.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
import torch
from tensordict import TensorDict

from flatness.schema import ConfigError, signal_of_column
from flatness.stand import STRIP_WIDTH, Stand, paper

MDPS = ("paper", "markov", "history")
PREVIOUS_PREFIX = "previous_"  # a history frame's setpoints in force: previous_<actuator>
DEFAULT_HISTORY = 8


def signal_of(entry: str) -> str:
    """The stand's signal an observation entry is made of: a history's ``<name>[t-<lag>]``
    its ``<name>``'s, a setpoint in force ``previous_<actuator>`` and an actual position
    ``<actuator>_actual`` their actuator."""
    name = entry.split("[")[0]
    name = name[len(PREVIOUS_PREFIX) :] if name.startswith(PREVIOUS_PREFIX) else name
    return signal_of_column(name)


def previous_names(stand: Stand) -> tuple[str, ...]:
    return tuple(PREVIOUS_PREFIX + name for name in stand.action_names)


def observation_names(mdp: str, actual: bool = True, stand: Stand | None = None) -> tuple[str, ...]:
    """Names of the stored observation entries for ``mdp`` (for ``history``: of one frame,
    with the actual positions if ``actual``, i.e. where the log has them) on ``stand``
    (default the paper's); every one ends with the stand's measured disturbances."""
    stand = paper() if stand is None else stand
    if mdp == "paper":
        own: tuple[str, ...] = stand.flatness_names
    elif mdp == "markov":
        own = stand.flatness_names + stand.actual_names
    elif mdp == "history":
        actual_names = stand.actual_names if actual else ()
        own = stand.flatness_names + previous_names(stand) + actual_names
    else:
        raise ConfigError(f"mdp.name must be one of {MDPS}, got {mdp!r}")
    return own + stand.disturbance_names


def log_columns(mdp: str, actual: bool = True, stand: Stand | None = None) -> tuple[str, ...]:
    """The log's columns an observation of ``mdp`` is made of (for ``history``: the
    flatness and, if ``actual``, the actual positions; the previous setpoints come from the
    setpoint columns)."""
    names = observation_names(mdp, actual, stand)
    return tuple(n for n in names if not n.startswith(PREVIOUS_PREFIX))


Sizes = Stand | Mapping[str, Any] | tuple[int, int]


def frame_sizes(stand: Sizes) -> tuple[int, int]:
    """``(zones, actuators)`` of a stand, of the stand a dataset's ``meta`` records, or
    given as such a pair (or a triple ending in the disturbances)."""
    if isinstance(stand, tuple):
        return int(stand[0]), int(stand[1])
    if isinstance(stand, Stand):
        return stand.n_flatness, stand.n_actions
    record = stand["stand"]
    return len(record["zones"]), len(record["actuators"])


def disturbance_count(stand: Sizes) -> int:
    """How many measured disturbances a stand (as :func:`frame_sizes` takes it) has: the
    last entries of every observation and frame."""
    if isinstance(stand, tuple):
        return int(stand[2]) if len(stand) > 2 else 0
    if isinstance(stand, Stand):
        return stand.n_disturbances
    return len(stand["stand"].get("disturbances") or {})


def disturbance_part(obs: torch.Tensor, stand: Sizes) -> torch.Tensor:
    """The measured disturbances an observation or frame ``[..., n]`` ends with."""
    d = disturbance_count(stand)
    return obs[..., obs.shape[-1] - d :]


def previous_slice(stand: Sizes) -> slice:
    """Where a history frame holds the setpoints in force: after the flatness values."""
    zones, actuators = frame_sizes(stand)
    return slice(zones, zones + actuators)


def actual_slice(stand: Sizes) -> slice:
    """Where a history frame holds the actual positions (where the log has them)."""
    zones, actuators = frame_sizes(stand)
    return slice(zones + actuators, zones + 2 * actuators)


def input_series(frames: torch.Tensor, actual: bool, sizes: Sizes) -> torch.Tensor:
    """The input series ``u`` of history frames ``[..., frame]``: the actual positions
    (``actual``) or the setpoints in force, then the measured disturbances; ``sizes``:
    ``(zones, actuators[, disturbances])`` of the stand, the stand, or a dataset's meta."""
    own = frames[..., (actual_slice if actual else previous_slice)(sizes)]
    if not disturbance_count(sizes):
        return own
    return torch.cat((own, disturbance_part(frames, sizes)), -1)


def absolute_setpoints(obs: torch.Tensor, action: torch.Tensor, meta: Mapping[str, Any]):
    """The setpoints a logged ``action`` set: itself, or for increments the setpoints in
    force (a history frame's ``previous_*`` entries) plus the increment."""
    if meta.get("mdp", {}).get("action_kind", "absolute") == "absolute":
        return action
    return obs[..., previous_slice(meta)] + action


def policy_observation(meta: Mapping[str, Any]) -> tuple[list[str], dict[str, list[float]]]:
    """What a policy of this dataset observes: the entries' names and their normalisation
    (for a history MDP the stacked frames, else the stored observation)."""
    mdp, norm = meta["mdp"], meta["normalisation"]
    if mdp.get("name") == "history":
        return list(mdp["policy_observation"]), dict(norm["policy_observation"])
    return list(mdp["observation"]), dict(norm["observation"])


def increment_integration(meta: Mapping[str, Any]) -> dict[str, Any] | None:
    """For a policy of setpoint increments: where its observation holds the setpoints in
    force (the newest frame's ``previous_*`` entries, ``[start, stop)``) and the setpoint
    bounds the sum is clamped to; None for absolute setpoints."""
    mdp = meta["mdp"]
    if mdp.get("action_kind", "absolute") == "absolute":
        return None
    frame = len(mdp["frame"])
    previous = previous_slice(meta)
    start = frame * (int(mdp["history"]) - 1) + previous.start
    inc = mdp["increment"]
    return {
        "previous": [start, start + previous.stop - previous.start],
        "low": list(inc["setpoint_low"]),
        "high": list(inc["setpoint_high"]),
    }


def needs_previous(mdp: str, action: str) -> bool:
    """Whether a transition needs the previous row's setpoint (increments, history frames):
    the first row of every piece then starts none."""
    return action == "increment" or mdp == "history"


def check_history(history: Any, key: str = "mdp.history") -> int:
    """``mdp.history``: the frames a policy observes, an integer >= 1."""
    if isinstance(history, bool) or not isinstance(history, int) or history < 1:
        raise ConfigError(
            f"{key} must be an integer >= 1 (the samples of memory the policy sees), "
            f"got {history!r}"
        )
    return history


def history_names(frame_names: Sequence[str], history: int) -> tuple[str, ...]:
    """The entries of a stacked observation, in ``CatFrames`` order (oldest frame first):
    ``<name>[t-<lag>]``, the newest frame ``<name>[t]``."""
    lags = [f"t-{lag}" if lag else "t" for lag in range(history - 1, -1, -1)]
    return tuple(f"{name}[{lag}]" for lag in lags for name in frame_names)


def piece_offsets(coil: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """Per transition row, how many rows before it belong to its piece: rows of one piece
    are consecutive rows of one coil with consecutive steps (a coil, a gap or a split starts
    a new one)."""
    coil, step = coil.reshape(-1), step.reshape(-1)
    n = len(coil)
    first = torch.ones(n, dtype=torch.bool)
    first[1:] = (coil[1:] != coil[:-1]) | (step[1:] != step[:-1] + 1)
    rows = torch.arange(n)
    start = torch.cummax(torch.where(first, rows, torch.zeros_like(rows)), 0).values
    return rows - start


def history_index(offsets: torch.Tensor, history: int, rows: torch.Tensor | None = None):
    """``[n, history]`` rows of the frames a stacked observation holds (oldest first), for
    transition ``rows`` (default all): row ``r - lag``, clamped at its piece's first row
    (``CatFrames``' ``"same"`` padding), so that no frame crosses a piece."""
    rows = torch.arange(len(offsets)) if rows is None else rows
    lags = torch.arange(history - 1, -1, -1)
    return rows.unsqueeze(-1) - torch.minimum(lags, offsets[rows].unsqueeze(-1))


def stack_history(
    frames: torch.Tensor, next_frames: torch.Tensor, index: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The stacked observations ``[n, history * F]`` of transitions whose frame rows are
    ``index`` (:func:`history_index`) and of their next states (the history shifted by one,
    ending in the transition's next frame) from the stored ``frames`` ``[N, F]`` and
    ``next_frames`` (the ``("next", "observation")`` of ``index[:, -1]``'s rows)."""
    n, k = index.shape
    obs = frames[index].reshape(n, -1)
    nxt = frames[index[:, 1:]] if k > 1 else frames[index[:, :0]]
    nxt = torch.cat((nxt, next_frames.unsqueeze(1)), 1).reshape(n, -1)
    return obs, nxt


ACTIONS = ("absolute", "increment")


def check_mdp(
    mdp: str,
    action: str = "absolute",
    target: Sequence[float] | None = None,
    stand: Stand | None = None,
) -> tuple[float, ...]:
    """Reject an unknown mdp or action kind, or a target that is not one finite value per
    zone inside its range (the stand's, default the paper's), naming the config key;
    returns the target (default the stand's)."""
    stand = paper() if stand is None else stand
    observation_names(mdp)
    if action not in ACTIONS:
        raise ConfigError(f"mdp.action must be one of {ACTIONS}, got {action!r}")
    if action == "increment" and mdp != "history":
        raise ConfigError(
            f"mdp.action=increment needs mdp=history (got mdp={mdp}): a policy of setpoint "
            "increments must observe the setpoints in force, which only the history MDP's "
            "frames hold"
        )
    if target is None:
        return stand.target
    try:
        values = [float(v) for v in target]
    except (TypeError, ValueError) as err:
        raise ConfigError(
            f"mdp.target must be {stand.n_flatness} numbers [I], got {target!r}"
        ) from err
    return stand.check_target(values, "mdp.target")


def reward(
    next_flatness: np.ndarray, target: Sequence[float], coverage: np.ndarray | None = None
) -> np.ndarray:
    """``-mean_i |flatness_i - target_i|`` per row over the zones of ``target`` (the first
    entries of ``next_flatness``; paper Eq. 9 at zero target), ``[n, 1]``; where
    ``coverage`` ``[n, zones]`` says which zones the strip covers, over those only (0 where
    it covers none)."""
    err = np.abs(next_flatness[:, : len(target)] - np.asarray(target, np.float32))
    if coverage is None:
        return -err.mean(-1, keepdims=True).astype(np.float32)
    count = np.maximum(coverage.sum(-1, keepdims=True), 1)
    return -(np.where(coverage, err, 0.0).sum(-1, keepdims=True) / count).astype(np.float32)


def action_bounds(action: str, stand: Stand | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of the stored action: the stand's (default the paper's), or +-range for
    increments."""
    low, high = (paper() if stand is None else stand).action_bounds()
    if action == "increment":
        span = high - low
        return -span, span
    return low, high


def transition_rows(
    piece: np.ndarray, action: str = "absolute", previous: bool = False
) -> np.ndarray:
    """Rows ``i`` that start a transition ``i -> i + 1`` (both rows in one piece; row
    ``i - 1`` too for increments or ``previous``: the previous setpoint exists)."""
    same = piece[1:] == piece[:-1]  # row i and i + 1 in one piece
    if (action == "increment" or previous) and len(same):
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
    action: str,
    target: Sequence[float],
    previous: bool = False,
    width: np.ndarray | None = None,
) -> dict[tuple[str, ...], np.ndarray]:
    """:func:`transitions` as numpy arrays keyed like the TensorDict (tuples of names).
    ``previous``: the observation is a history frame, the previous row's setpoints after
    the flatness values, one per zone of ``target`` (``obs``: flatness, then the actual
    positions if any). ``width``: a measuring roll's stand's strip width per row [mm],
    whose zones without a value (NaN after validation) are those the strip does not cover:
    they hold the target in the observation, ``coverage`` (and ``("next", "coverage")``)
    says which zones are covered, the reward averages over those only, and the width is
    kept beside (:data:`flatness.stand.STRIP_WIDTH`: the factory PI's decomposition)."""
    zones = len(target)
    covered = None
    if width is not None:
        covered = np.isfinite(obs[:, :zones])
        obs = obs.copy()
        obs[:, :zones] = np.where(covered, obs[:, :zones], np.asarray(target, obs.dtype))
    i = transition_rows(piece, action, previous)
    if previous:
        prev = np.concatenate((setpoint[:1], setpoint[:-1]))
        obs = np.concatenate((obs[:, :zones], prev, obs[:, zones:]), 1)
    same = piece[1:] == piece[:-1]
    last = np.ones(len(piece), dtype=bool)
    last[:-1] = ~same  # the last row of its piece
    n = len(i)
    act = setpoint[i] - setpoint[i - 1] if action == "increment" else setpoint[i]
    truncated = last[i + 1][:, None]

    def false() -> np.ndarray:
        return np.zeros((n, 1), dtype=bool)

    next_covered = None if covered is None else covered[i + 1]
    out = {
        ("observation",): np.ascontiguousarray(obs[i], np.float32),
        ("action",): np.ascontiguousarray(act, np.float32),
        ("done",): false(),
        ("terminated",): false(),
        ("truncated",): false(),
        ("next", "observation"): np.ascontiguousarray(obs[i + 1], np.float32),
        ("next", "reward"): reward(obs[i + 1], target, next_covered),
        ("next", "done"): truncated.copy(),
        ("next", "terminated"): false(),
        ("next", "truncated"): truncated,
        ("coil_id",): coil[i].astype(np.int64),
        ("step",): step[i].astype(np.int64),
    }
    if covered is not None:
        out[("coverage",)] = np.ascontiguousarray(covered[i])
        out[("next", "coverage")] = np.ascontiguousarray(next_covered)
        out[(STRIP_WIDTH,)] = np.ascontiguousarray(width[i, None], np.float32)
    return out


def transitions(
    obs: np.ndarray,
    setpoint: np.ndarray,
    piece: np.ndarray,
    coil: np.ndarray,
    step: np.ndarray,
    action: str,
    target: Sequence[float],
    previous: bool = False,
) -> TensorDict:
    """Transitions between consecutive rows of the same piece (episode) of a coil.

    Args:
        obs: ``[N, d]`` observation rows, physical units.
        setpoint: ``[N, actuators]`` actuator setpoints of the same rows.
        piece: ``[N]`` episode index; rows of a piece are consecutive samples.
        coil: ``[N]`` coil code stored as ``coil_id``.
        step: ``[N]`` sample index within the coil.
        action: ``"absolute"`` (the setpoint) or ``"increment"`` (setpoint minus the
            previous setpoint; the first row of a piece then has no transition).
        target: the flatness target at the zones [I] the reward measures against.
        previous: history frames (see :func:`transition_arrays`).
    """
    arrays = transition_arrays(obs, setpoint, piece, coil, step, action, target, previous)
    td = TensorDict(batch_size=[len(arrays[("step",)])])
    for key, value in arrays.items():
        td.set(key, torch.from_numpy(value))
    return td


def build_transitions(
    log: pd.DataFrame,
    mdp: str = "paper",
    action: str = "absolute",
    target: Sequence[float] | None = None,
    stand: Stand | None = None,
) -> tuple[TensorDict, list]:
    """Turn a clean per-step log held in memory into a transition TensorDict.

    The streaming path for files (:mod:`flatness.data.ingest`) validates first and ends in
    the same :func:`transitions`; this one trusts the log (each coil one piece).

    Args:
        log: per-step log (the historian format of docs/architecture.md), any row order.
        mdp: ``"paper"``, ``"markov"`` or ``"history"`` (frames, with the actual positions
            where the log has them).
        action: ``"absolute"`` or ``"increment"``.
        target: ``mdp.target``, the flatness target of the reward [I] (default the
            stand's).
        stand: the stand whose signals the log holds (default the paper's).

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
    stand = paper() if stand is None else stand
    target = check_mdp(mdp, action, target, stand)
    obs_names = log_columns(mdp, all(n in log for n in stand.actual_names), stand)
    missing = [c for c in ("coil_id", "step", *obs_names, *stand.action_names) if c not in log]
    if missing:
        raise ValueError(f"mdp {mdp!r} needs column(s) {missing}, which the log does not have")
    log = log.sort_values(["coil_id", "step"], kind="stable")
    codes, coil_ids = pd.factorize(log["coil_id"], sort=True)
    td = transitions(
        log[list(obs_names)].to_numpy(np.float32),
        log[list(stand.action_names)].to_numpy(np.float32),
        codes,
        codes,
        log["step"].to_numpy(np.int64),
        action,
        target,
        mdp == "history",
    )
    return td, [v.item() if hasattr(v, "item") else v for v in coil_ids]
