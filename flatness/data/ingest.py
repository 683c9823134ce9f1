"""From log files to a dataset directory, streamed in two passes with bounded memory.

Pass 1 reads the files chunk by chunk through the :class:`~flatness.data.validate.Cleaner`
and only counts: findings, coils, transitions per coil. If a finding's policy is
``error``, it stops there with the report, before anything is written. Otherwise the coils
are split into train / val / test and pass 2 reads the files again through a fresh,
identical cleaner and writes each coil's transitions straight into memory-mapped files at
their final place: the train coils first, then val, then test, so each split is one
contiguous slice (``meta["split_ranges"]``). Normalisation statistics accumulate over the
train transitions only, in float64.

Both the embedded simulator (whose Parquet log is written first) and a mill's historian
export come through here, so they give the same transitions for the same log.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tensordict import TensorDict

from flatness.cache import files_sha256, write_json_atomic
from flatness.data.dataset import FORMAT_VERSION, SPLITS, split_coils
from flatness.data.historian import (
    DataError,
    HistorianSpec,
    check_header,
    file_header,
    iter_chunks,
)
from flatness.data.mdp import (
    DEFAULT_HISTORY,
    action_bounds,
    check_history,
    check_mdp,
    history_names,
    log_columns,
    needs_previous,
    observation_names,
    transition_arrays,
    transition_rows,
)
from flatness.data.validate import CleanBatch, Cleaner, ValidationParams, ValidationReport
from flatness.schema import ConfigError
from flatness.stand import STRIP_WIDTH, Stand, paper


def _sort_key(coil: Any) -> tuple[str, Any]:
    return (type(coil).__name__, coil)


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


class Moments:
    """Streaming mean and std (population) per feature, in float64."""

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.sum = np.zeros(dim)
        self.sumsq = np.zeros(dim)

    def update(self, x: np.ndarray) -> None:
        self.n += len(x)
        self.sum += x.sum(0, dtype=np.float64)
        self.sumsq += np.einsum("ij,ij->j", x, x, dtype=np.float64)

    def result(self) -> dict[str, list[float]]:
        if not self.n:
            return {"mean": [0.0] * len(self.sum), "std": [1.0] * len(self.sum)}
        mean = self.sum / self.n
        var = np.maximum(self.sumsq / self.n - mean**2, 0.0)
        return {"mean": mean.tolist(), "std": np.maximum(np.sqrt(var), 1e-6).tolist()}


class TransitionWriter:
    """Preallocated memory-mapped transition storage, filled by plain file writes.

    The layout is ``TensorDict.memmap``'s (``TensorDict.load_memmap`` opens it); writing
    through file handles instead of a mapping keeps the process's memory flat.
    """

    def __init__(self, prefix: Path, n: int, obs_dim: int, action_dim: int, zones: int = 0) -> None:
        f32 = torch.zeros((), dtype=torch.float32)
        flag = torch.zeros((), dtype=torch.bool)
        i64 = torch.zeros((), dtype=torch.int64)
        layout = TensorDict(
            {
                "observation": f32.expand(n, obs_dim),
                "action": f32.expand(n, action_dim),
                "done": flag.expand(n, 1),
                "terminated": flag.expand(n, 1),
                "truncated": flag.expand(n, 1),
                "next": {
                    "observation": f32.expand(n, obs_dim),
                    "reward": f32.expand(n, 1),
                    "done": flag.expand(n, 1),
                    "terminated": flag.expand(n, 1),
                    "truncated": flag.expand(n, 1),
                },
                "coil_id": i64.expand(n),
                "step": i64.expand(n),
            },
            batch_size=[n],
        )
        if zones:  # a measuring roll's: which zones each row's strip covers
            layout["coverage"] = flag.expand(n, zones)
            layout["next", "coverage"] = flag.expand(n, zones)
            layout[STRIP_WIDTH] = f32.expand(n, 1)
        mapped = layout.memmap_like(prefix)
        self.files = {}
        self.row_bytes = {}
        for key in mapped.keys(True, True):
            t = mapped.get(key)
            self.files[key] = open(t.filename, "r+b")  # noqa: SIM115 (closed in close())
            self.row_bytes[key] = t[0].numel() * t.element_size() if n else 0
        del mapped

    def write(self, start: int, arrays: Mapping[tuple[str, ...], np.ndarray]) -> None:
        """Write rows ``start, start + 1, ...`` of every key from ``arrays``."""
        for key, f in self.files.items():
            f.seek(start * self.row_bytes[key])
            f.write(np.ascontiguousarray(arrays[key if isinstance(key, tuple) else (key,)]).data)

    def close(self) -> None:
        for f in self.files.values():
            f.close()

    def content_hash(self) -> str:
        """sha256 over every stored tensor (sorted keys), read from the files in chunks.

        Plain reads, not the memory map, so hashing a large dataset does not fill the
        process's resident memory (:func:`flatness.data.dataset.verify_dataset` checks it).
        """
        return files_sha256({key: f.name for key, f in self.files.items()})


def _arrays(batch, names: Sequence[str]) -> np.ndarray:
    return np.stack([batch.values[n] for n in names], axis=-1).astype(np.float32)


@dataclass(frozen=True)
class _Inputs:
    """The files and how both passes read and check them."""

    files: list[Path]
    spec: HistorianSpec
    stand: Stand
    names: list[str]  # what the report calls the files
    columns: dict[str, str]  # signal name -> file column
    previous: bool = False  # transitions need the previous setpoint (increments, history)

    def cleaner(self, validation: ValidationParams, need_values: bool = True) -> Cleaner:
        return Cleaner(
            validation,
            self.stand,
            self.names,
            self.columns,
            need_values=need_values,
            units=self.spec.units,
        )

    def batches(self, cleaner: Cleaner) -> Iterator[CleanBatch]:
        return cleaner.run(iter_chunks(self.files, self.spec))


@dataclass
class _Layout:
    """Where every coil's transitions go: the train coils first, then val, then test."""

    coil_ids: list[Any]  # sorted; a coil's code is its index here
    split: dict[str, list[Any]]
    cursor: dict[int, int]  # coil code -> row of its next transition (advanced by pass 2)
    ranges: dict[str, list[int]]  # split -> [first row, end row)
    n: int  # transitions in all
    train_codes: np.ndarray  # codes of the train coils, sorted


def ingest(
    files: list[Path],
    spec: HistorianSpec,
    validation: ValidationParams,
    out_dir: Path,
    *,
    mdp: str = "paper",
    action: str = "absolute",
    target: Sequence[float] | None = None,
    split_fractions: Mapping[str, float],
    seed: int = 0,
    stand: Stand | None = None,
    source: Mapping[str, Any] | None = None,
    report_path: Path | None = None,
    names: Sequence[str] | None = None,
    history: int = DEFAULT_HISTORY,
) -> tuple[dict[str, Any], ValidationReport]:
    """Validate ``files`` and write the dataset's ``td/`` under ``out_dir``.

    Returns ``(meta, report)``; the caller writes ``meta.json`` (last, see
    :func:`flatness.cache.atomic_directory`). Raises :class:`DataError` with the
    report's summary when a finding's policy is ``error`` or a fix touches too much of a
    signal (``data.validation.max_fix_fraction``); the report is then saved to
    ``report_path`` if given. ``names``: what the report calls the files (default: their
    paths), e.g. the final path of a file written in a temporary directory. ``history``:
    ``mdp.history``, the frames a policy of ``mdp="history"`` observes (their frames hold the
    actual positions where the files have them mapped). ``stand``: the stand whose signals
    the files hold (default the paper's); ``spec`` maps them (:meth:`HistorianSpec.for_stand`).
    """
    stand = paper() if stand is None else stand
    target = check_mdp(mdp, action, target, stand)
    if mdp == "history":
        check_history(history)
    names = [str(f) for f in files] if names is None else list(names)
    spec = spec.for_stand(stand)
    spec, column_use = resolve_columns(files, spec, mdp, names[0] if names else None, stand)
    columns = spec.file_columns()
    actual = all(n in columns for n in stand.actual_names)
    log_names = log_columns(mdp, actual, stand)
    _check_mapped(columns, mdp, log_names)
    inputs = _Inputs(files, spec, stand, names, columns, needs_previous(mdp, action))
    per_coil, report, shortest = _count_transitions(inputs, validation, action)
    report.columns = column_use
    _stop_if_failed(report, report_path)
    coil_ids = _coils_with_transitions(per_coil, report, len(files))
    if mdp == "history":
        _check_history_fits(history, shortest)
    layout = _layout(coil_ids, per_coil, split_fractions, seed)
    frame_names = observation_names(mdp, actual, stand)
    moments, content_hash = _write_transitions(
        inputs,
        validation,
        report,
        Path(out_dir) / "td",
        layout,
        (log_names, frame_names),
        (action, target),
    )
    meta = _meta(layout, moments, content_hash, report, mdp, frame_names, action, stand, source)
    meta["mdp"]["target"] = list(target)
    if mdp == "history":
        _add_history(meta, history)
    if action == "increment":
        _add_increment_spread(meta, Path(out_dir) / "td", stand)
    return meta, report


def resolve_columns(
    files: Sequence[Path],
    spec: HistorianSpec,
    mdp: str,
    name: str | None = None,
    stand: Stand | None = None,
) -> tuple[HistorianSpec, dict[str, Any]]:
    """``spec`` for these files and this MDP, and what the report says about the columns.

    The first file's header decides which optional signals under their own names (``step``,
    the actual positions) are read (:meth:`HistorianSpec.resolve`): the ones ``mdp``
    observes, where the file has them. Returned beside: ``read`` (signal -> column),
    ``not_read`` (the file's columns no signal is read from) and ``not_used`` (signals the
    file has that ``mdp`` does not observe, with the MDPs that would), so that nothing the
    file holds is left out without a word. ``name``: what the report calls the first file.
    """
    present = file_header(files[0], spec)
    everything = spec.resolve(present)  # every signal the file has, or is said to have
    check_header(files[0], present, everything)  # a column mapped by hand must be there
    stand = paper() if stand is None else stand
    used = log_columns(mdp, True, stand)
    wanted = ("step", *(n for n in stand.actual_names if n in used))
    resolved = spec.resolve(present, wanted)
    read = resolved.file_columns()
    has = everything.file_columns()
    unused = [n for n in has if n not in read and has[n] in present]
    return resolved, {
        "file": name or str(files[0]),
        "read": read,
        "not_read": [c for c in present if c not in everything.header_columns().values()],
        "not_used": unused,
        "not_used_by": mdp,
    }


def _check_history_fits(history: int, shortest: tuple[int, Any] | None) -> None:
    """``mdp.history`` no longer than the shortest piece of a coil (in transitions)."""
    if shortest is not None and history > shortest[0]:
        raise ConfigError(
            f"mdp.history={history} is longer than the shortest coil piece, {shortest[0]} "
            f"transitions (coil {shortest[1]!r}): lower mdp.history, or drop short pieces with "
            f"data.validation.min_coil_length > {shortest[0] + 1}"
        )


def _add_history(meta: dict[str, Any], history: int) -> None:
    """What a policy of the history MDP observes: the stored frames stacked ``history``
    deep, oldest first (``CatFrames`` order), and their normalisation (the frames', tiled)."""
    frames = meta["mdp"]["observation"]
    meta["mdp"]["history"] = history
    meta["mdp"]["frame"] = list(frames)
    meta["mdp"]["policy_observation"] = list(history_names(frames, history))
    stats = meta["normalisation"]["observation"]
    meta["normalisation"]["policy_observation"] = {k: v * history for k, v in stats.items()}


INCREMENT_PERCENTILE = 99.0


def _add_increment_spread(meta: dict[str, Any], prefix: Path, stand: Stand) -> None:
    """Increments are scaled by their logged spread: the ``INCREMENT_PERCENTILE`` of
    |setpoint change per sample| over the train split, per actuator (the action bounds of
    the losses are then +-spread); raises when an actuator never moved."""
    a, b = meta["split_ranges"]["train"]
    moves = np.abs(TensorDict.load_memmap(prefix)["action"][a:b].numpy())
    spread = (
        np.percentile(moves, INCREMENT_PERCENTILE, axis=0)
        if len(moves)
        else np.zeros(stand.n_actions)
    )
    flat = [n for n, v in zip(stand.action_names, spread, strict=True) if not v > 0]
    if flat:
        raise DataError(
            f"mdp.action=increment: the setpoints of {flat} do not move in the train coils "
            f"(the {INCREMENT_PERCENTILE:g}th percentile of |change per sample| is 0), so "
            "there is no spread to scale their increments by; use mdp.action=absolute, or "
            "data with those actuators in use"
        )
    meta["normalisation"]["action"].update(low=(-spread).tolist(), high=spread.tolist())
    low, high = stand.action_bounds()
    meta["mdp"]["increment"] = {
        "spread": spread.tolist(),
        "percentile": INCREMENT_PERCENTILE,
        "setpoint_low": low.tolist(),
        "setpoint_high": high.tolist(),
    }


def _check_mapped(columns: Mapping[str, str], mdp: str, obs_names: Sequence[str]) -> None:
    """Raise if the observation of ``mdp`` needs a column that ``columns`` does not map."""
    missing = [n for n in obs_names if n not in columns]
    if missing:
        raise DataError(
            f"mdp {mdp!r} needs {missing}: map them with data.columns.<name>=<file column>"
        )


def _count_transitions(
    inputs: _Inputs, validation: ValidationParams, action: str
) -> tuple[dict[Any, int], ValidationReport, tuple[int, Any] | None]:
    """Pass 1: validate and count the transitions of every coil; returns them, the report
    and the shortest piece (its transitions and coil; None if there is none)."""
    cleaner = inputs.cleaner(validation, need_values=False)
    per_coil: dict[Any, int] = {}
    shortest = None
    for batch in inputs.batches(cleaner):
        counts, short = _transitions_per_coil(batch, action, inputs.previous)
        for coil, k in counts.items():
            per_coil[coil] = per_coil.get(coil, 0) + k
        if short is not None and (shortest is None or short[0] < shortest[0]):
            shortest = short
    return per_coil, cleaner.report, shortest


def _stop_if_failed(report: ValidationReport, report_path: Path | None) -> None:
    """Raise the report's summary (saved to ``report_path`` first) if the run must stop."""
    if report.failed:
        if report_path is not None:
            write_json_atomic(report_path, report.to_dict())
        raise DataError(report.error_message(str(report_path) if report_path else None))


def _coils_with_transitions(
    per_coil: Mapping[Any, int], report: ValidationReport, n_files: int
) -> list:
    """The coils that give transitions, sorted; raises if there are none."""
    coil_ids = sorted((c for c, k in per_coil.items() if k > 0), key=_sort_key)
    if not coil_ids:
        raise DataError(
            f"no transitions left after validation of {n_files} file(s) "
            f"({report.rows_read} rows read, {report.rows_kept} kept); see the report"
        )
    return coil_ids


def _layout(
    coil_ids: list, per_coil: Mapping[Any, int], split_fractions: Mapping[str, float], seed: int
) -> _Layout:
    """Split the coils and give each split one contiguous slice, each coil its first row."""
    split = split_coils(coil_ids, split_fractions, seed)
    code_of = {c: i for i, c in enumerate(coil_ids)}
    cursor, ranges, start = {}, {}, 0
    for name in SPLITS:
        first = start
        for c in split[name]:
            cursor[code_of[c]] = start
            start += per_coil[c]
        ranges[name] = [first, start]
    train_codes = np.array(sorted(code_of[c] for c in split["train"]), dtype=np.int64)
    return _Layout(coil_ids, split, cursor, ranges, start, train_codes)


def _write_transitions(
    inputs: _Inputs,
    validation: ValidationParams,
    report: ValidationReport,
    prefix: Path,
    layout: _Layout,
    names: tuple[Sequence[str], Sequence[str]],
    mdp_kind: tuple[str, Sequence[float]],
) -> tuple[dict[str, Moments], str]:
    """Pass 2: read the files again at pass 1's sample period and write every coil's
    transitions at its place; returns the train moments and the content hash.
    ``names``: the log columns of the observation and the stored observation's entries."""
    obs_names, frame_names = names
    actions = inputs.stand.action_names
    zones = inputs.stand.n_flatness if inputs.stand.partial else 0
    writer = TransitionWriter(prefix, layout.n, len(frame_names), len(actions), zones)
    moments = {
        "observation": Moments(len(frame_names)),
        "action": Moments(len(actions)),
        "reward": Moments(1),
    }
    fixed = ValidationParams(**{**validation.__dict__, "sample_period_s": report.sample_period_s})
    try:
        cleaner = inputs.cleaner(fixed)
        kind = (
            *mdp_kind,
            inputs.previous and len(frame_names) > len(obs_names),
            inputs.stand.partial,
        )
        for batch in inputs.batches(cleaner):
            _write_batch(writer, moments, batch, layout, (obs_names, actions), kind)
    finally:
        writer.close()
    return moments, writer.content_hash()


def _write_batch(
    writer: TransitionWriter,
    moments: dict[str, Moments],
    batch: CleanBatch,
    layout: _Layout,
    names: tuple[Sequence[str], Sequence[str]],
    mdp_kind: tuple[str, Sequence[float], bool, bool],
) -> None:
    """Write the transitions of one batch at their places; the train ones go into ``moments``.
    ``names``: the log columns of the observation and of the setpoints; ``mdp_kind``: the
    action kind, the reward's target, whether observations are history frames and whether
    the strip may leave zones uncovered (a measuring roll's)."""
    action, target, frames, partial = mdp_kind
    width = batch.values[STRIP_WIDTH] if partial else None
    obs_names, action_names = names
    codes = pd.Index(layout.coil_ids).get_indexer(batch.coil).astype(np.int64)
    arrays = transition_arrays(
        _arrays(batch, obs_names),
        _arrays(batch, action_names),
        batch.piece,
        codes,
        batch.step,
        action,
        target,
        frames,
        width,
    )
    c = arrays[("coil_id",)]
    if not len(c):
        return
    dest, order = _destinations(c, layout.cursor)
    if not (order == np.arange(len(c))).all():
        arrays = {k: v[order] for k, v in arrays.items()}
    runs = np.r_[np.flatnonzero(np.r_[True, np.diff(dest) != 1]), len(dest)]
    for a, b in zip(runs[:-1], runs[1:], strict=True):
        writer.write(int(dest[a]), {k: v[a:b] for k, v in arrays.items()})
    train = np.isin(arrays[("coil_id",)], layout.train_codes)
    if train.any():
        moments["observation"].update(arrays[("observation",)][train])
        moments["action"].update(arrays[("action",)][train])
        moments["reward"].update(arrays[("next", "reward")][train])


def _destinations(c: np.ndarray, cursor: dict[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The row of every transition (coil codes ``c``, each coil's in one run): its coil's
    cursor + its rank in the coil; advances the cursors. Returns the rows sorted and the
    order that sorts them."""
    starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
    lengths = np.diff(np.r_[starts, len(c)])
    first = np.array([cursor[int(g)] for g in c[starts]], dtype=np.int64)
    for g, k in zip(c[starts].tolist(), lengths.tolist(), strict=True):
        cursor[g] += k
    dest = np.repeat(first - starts, lengths) + np.arange(len(c))
    order = np.argsort(dest, kind="stable")
    return dest[order], order


def _meta(
    layout: _Layout,
    moments: Mapping[str, Moments],
    content_hash: str,
    report: ValidationReport,
    mdp: str,
    obs_names: Sequence[str],
    action: str,
    stand: Stand,
    source: Mapping[str, Any] | None,
) -> dict[str, Any]:
    """The dataset's ``meta.json`` content (without what the caller adds)."""
    low, high = action_bounds(action, stand)
    ranges = layout.ranges
    return {
        "format_version": FORMAT_VERSION,
        "source": dict(source or {}),
        "stand": stand.to_dict(),
        "mdp": {
            "name": mdp,
            "observation": list(obs_names),
            "action": list(stand.action_names),
            "action_kind": action,
            "reward": "-mean_i |flatness_i - target_i| of the next observation (paper Eq. 9 "
            "at zero target)",
        },
        "sample_period_s": report.sample_period_s,
        "n_transitions": layout.n,
        "n_coils": len(layout.coil_ids),
        "coil_ids": [_plain(c) for c in layout.coil_ids],
        "split": {k: [_plain(c) for c in v] for k, v in layout.split.items()},
        "split_ranges": ranges,
        "split_transitions": {k: b - a for k, (a, b) in ranges.items()},
        "normalisation": {
            "observation": moments["observation"].result(),
            "action": {**moments["action"].result(), "low": low.tolist(), "high": high.tolist()},
            "reward": moments["reward"].result(),
        },
        "content_hash": content_hash,
    }


def _transitions_per_coil(
    batch, action: str, previous: bool = False
) -> tuple[dict[Any, int], tuple[int, Any] | None]:
    """Number of transitions each coil of ``batch`` gives, and its shortest piece's
    (transitions, coil), None if none."""
    rows = transition_rows(batch.piece, action, previous)
    coils = batch.coil[rows]
    if not len(coils):
        return {}, None
    codes, uniques = pd.factorize(coils)
    counts = {_plain(u): int(k) for u, k in zip(uniques, np.bincount(codes), strict=True)}
    pieces, first, per_piece = np.unique(batch.piece[rows], return_index=True, return_counts=True)
    j = int(np.argmin(per_piece))
    return counts, (int(per_piece[j]), _plain(coils[first[j]]))
