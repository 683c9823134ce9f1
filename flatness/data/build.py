"""Build (or find) a dataset: the stage driver behind ``flatness-data`` and the main job.

The embedded default rolls the PI-controlled plant and writes its per-step log as Parquet;
a historian export is read where it lies. Either way the log goes through the same
validation and MDP builder (:func:`flatness.data.ingest.ingest`), and the dataset lands in
``<cache_dir>/dataset/<hash>``, ``<hash>`` being a hash of the configs (and, for files,
their size and modification time). A second run with the same inputs finds it. Writes are
atomic: an interrupted run leaves no entry.

:func:`dataset_request` checks the configs (plain mappings) once, before any work;
:func:`build_dataset` builds or finds the entry; :func:`dataset_for_run` also leaves
``validation_report.json`` and ``dataset.json`` (the entry's path and content hash) in a
job's run directory.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDict, TensorDictBase
from tqdm import tqdm

from flatness.cache import (
    atomic_directory,
    cache_entry,
    config_hash,
    exclusive,
    set_aside,
    write_json_atomic,
)
from flatness.controllers.pi import PIParams
from flatness.data.dataset import check_split_fractions, is_complete, verify_dataset
from flatness.data.historian import HistorianSpec, list_files
from flatness.data.ingest import ingest
from flatness.data.mdp import DEFAULT_HISTORY, check_history, check_mdp
from flatness.data.validate import ValidationParams
from flatness.plant.family import FamilyParams, draw_mill, family_key
from flatness.plant.mill import MillParams
from flatness.plant.simulate import simulate_log
from flatness.plant.twin import check_twin
from flatness.schema import ConfigError
from flatness.stand import Stand, paper

CACHE_VERSION = 5  # bump when the simulator or the builder changes what a config produces
SUMMARY_SAMPLE = 2_000_000  # rows for the percentiles of the summary (min / max are exact)
SPEC_KEYS = (
    "columns",
    "units",
    "layout",
    "zone_column",
    "value_column",
    "format",
    "csv_sep",
    "csv_decimal",
    "csv_encoding",
    "chunk_rows",
)


def _history_line(mdp: dict[str, Any], stand: Stand) -> str:
    """What a policy of the history MDP observes and, for increments, their scale."""
    line = (
        f"  the policy observes the last {mdp['history']} frames of {len(mdp['frame'])} "
        f"signals ({', '.join(mdp['frame'])}), {len(mdp['policy_observation'])} entries"
    )
    if "increment" in mdp:
        spread = ", ".join(
            f"{n} {v:.4g}"
            for n, v in zip(stand.action_names, mdp["increment"]["spread"], strict=True)
        )
        line += (
            f"; increments scaled by their p{mdp['increment']['percentile']:g} spread "
            f"|change per sample|: {spread}"
        )
    return line


def signal_summary(td: TensorDictBase, meta: dict[str, Any]) -> dict[str, Any]:
    """Per-signal ranges and the behaviour policy's mean |flatness| per state.

    Over the transitions' observations (flatness) and actions: min, max and the mean
    |flatness| exactly, the 0.5 / 99.5 percentiles on an evenly strided sample of at most
    ``SUMMARY_SAMPLE`` rows; a zone over the rows whose strip covers it (a measuring roll's).
    """
    n = td.batch_size[0]
    stride = max(1, n // SUMMARY_SAMPLE)
    obs, act = td["observation"], td["action"]
    stand = Stand.from_meta(meta)
    z = stand.n_flatness
    names = list(stand.flatness_names) + [
        f"{a}{' (increment)' if meta['mdp']['action_kind'] == 'increment' else ''}"
        for a in stand.action_names
    ]
    lo = np.full(len(names), np.inf)
    hi = np.full(len(names), -np.inf)
    abs_sum, count = np.zeros(z), np.zeros(z)
    covered = td.get("coverage", None)

    def rows(part: slice) -> np.ndarray:
        x = np.concatenate((obs[part, :z].numpy(), act[part].numpy()), 1).astype(np.float64)
        if covered is not None:  # a zone off the strip holds the target: not flatness
            x[:, :z] = np.where(covered[part].numpy(), x[:, :z], np.nan)
        return x

    for start in range(0, n, 1 << 20):
        x = rows(slice(start, start + (1 << 20)))
        lo, hi = np.fmin(lo, np.nanmin(x, 0)), np.fmax(hi, np.nanmax(x, 0))
        abs_sum += np.nansum(np.abs(x[:, :z]), 0)
        count += np.isfinite(x[:, :z]).sum(0)
    q = np.nanquantile(rows(slice(None, None, stride)), [0.005, 0.995], axis=0)
    return {
        "ranges": {
            name: {"min": lo[j], "p0.5": q[0, j], "p99.5": q[1, j], "max": hi[j]}
            for j, name in enumerate(names)
        },
        "mean_abs_flatness": dict(
            zip(stand.flatness_names, (abs_sum / np.maximum(count, 1)).tolist(), strict=True)
        ),
        "percentile_sample_stride": stride,
    }


def dataset_lines(meta: dict[str, Any], path: Path, cached: bool) -> list[str]:
    """What ``flatness-data`` prints: the entry, the split and each signal's range."""
    s = meta["summary"]
    split = meta["split_transitions"]
    lines = [
        f"dataset {'(cached) ' if cached else ''}{path}",
        f"  {meta['n_coils']} coils, {meta['n_transitions']} transitions "
        f"(train {split['train']}, val {split['val']}, test {split['test']}), "
        f"mdp {meta['mdp']['name']}, action {meta['mdp']['action_kind']}",
        f"  {'signal':18s} {'min':>9s} {'p0.5':>9s} {'p99.5':>9s} {'max':>9s}   bounds",
    ]
    mdp = meta["mdp"]
    stand = Stand.from_meta(meta)
    lines[1] += f", stand {stand.name}"
    if mdp["name"] == "history":
        lines.insert(2, _history_line(mdp, stand))
    bounds = stand.bounds
    for name, r in s["ranges"].items():
        b = bounds.get(name)
        shown = f"[{b[0]:g}, {b[1]:g}]" if b else ""
        lines.append(
            f"  {name:18s} {r['min']:9.3f} {r['p0.5']:9.3f} {r['p99.5']:9.3f} {r['max']:9.3f}"
            f"   {shown}"
        )
    per_state = ", ".join(f"{v:.3f}" for v in s["mean_abs_flatness"].values())
    overall = np.mean(list(s["mean_abs_flatness"].values()))
    lines.append(f"  mean |flatness| per state [I]: {per_state} (mean {overall:.3f})")
    return lines


@dataclass(frozen=True)
class DatasetRequest:
    """A dataset to build or find, checked (:func:`dataset_request`) before any work."""

    data: dict[str, Any]  # the plain ``data.*`` config (hashed into the cache key)
    mdp: str
    action: str
    target: tuple[float, ...]  # mdp.target: the flatness target at the zones [I]
    stand: Stand  # the stand's description, the root bounds applied
    validation: ValidationParams
    history: int  # mdp.history: frames a policy of mdp=history observes (else unused)
    spec: HistorianSpec
    mill: MillParams | None = None  # the simulated mill's physics (synthetic only)
    controller: PIParams | None = None  # its factory PI (synthetic only)
    family: dict[str, Any] | None = None  # data.family's draws of this mill (None: nominal)

    @property
    def synthetic(self) -> bool:
        return self.data["source"] == "synthetic"

    def files(self) -> list[Path] | None:
        """The historian files as they are now (None: simulate the embedded mill)."""
        return None if self.synthetic else list_files(self.data["path"], self.spec.format)

    def identity(self, files: list[Path] | None) -> dict[str, Any]:
        """What the cache key covers: the configs and, for files, their size and time."""
        ident: dict[str, Any] = {
            "version": CACHE_VERSION,
            "mdp": [self.mdp, self.action, list(self.target)]
            + ([self.history] if self.mdp == "history" else []),
            "stand": self.stand.to_dict(),
        }
        if files is not None:
            ident["files"] = [
                [str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns] for f in files
            ]
        data = {k: v for k, v in self.data.items() if k != "family"}
        family = family_key(self.data.get("family"))
        if family is not None:  # the nominal mill and the factory part keep their keys
            data["family"] = family
        ident["data"] = data
        return ident


def _check_synthetic(data: dict[str, Any]) -> tuple[MillParams, PIParams, dict | None]:
    for key, least in (("num_coils", 1), ("coil_length", 2)):
        if data[key] < least:
            raise ConfigError(f"data.{key} must be >= {least}, got {data[key]}")
    if data["batch_coils"] is not None and data["batch_coils"] < 1:
        raise ConfigError(f"data.batch_coils must be >= 1 or null, got {data['batch_coils']}")
    if data["coil_gap_s"] < 0:
        raise ConfigError(f"data.coil_gap_s must be >= 0, got {data['coil_gap_s']}")
    mill = MillParams.from_dict(data["mill"], "data.mill")
    controller = PIParams.from_dict(data["controller"], "data.controller")
    family = FamilyParams.from_dict(data.get("family"), "data.family")
    return draw_mill(mill, controller, family)  # the mill of data.family.seed, or as given


def read_stand(
    stand: Stand | Mapping[str, Any] | None, bounds: Mapping[str, Any] | None = None
) -> Stand:
    """The ``stand.*`` config (a mapping, or a :class:`Stand`; default the paper's) with the
    root ``bounds.*`` applied, checked."""
    if stand is None:
        stand = paper()
    elif not isinstance(stand, Stand):
        stand = Stand.from_dict(stand, "stand")
    return stand.with_bounds(dict(bounds or {}))


def dataset_request(
    data: Mapping[str, Any],
    mdp: Mapping[str, Any],
    bounds: Mapping[str, Any] | None = None,
    stand: Stand | Mapping[str, Any] | None = None,
) -> DatasetRequest:
    """Check the ``data.*``, ``mdp.*``, ``bounds.*`` and ``stand.*`` configs (plain
    mappings; the stand may be a :class:`Stand`, default the paper's).

    Raises :class:`ConfigError` naming the key. (A historian's files are listed when the
    dataset is built: a missing file is a :class:`DataError` then.)
    """
    resolved = read_stand(stand, bounds)
    # "???": a mandatory value Hydra was not given (``data.path`` of data=historian)
    data = dict(data)
    if data.get("source") == "historian" and data.get("path") in (None, "", "???"):
        raise ConfigError(
            "data.path is required with data=historian: flatness-data data=historian "
            "data.path=<CSV or Parquet file, or a directory of them>"
        )
    name, action = mdp["name"], mdp["action"]
    target = check_mdp(name, action, mdp.get("target"), resolved)
    history = check_history(mdp.get("history", DEFAULT_HISTORY))
    check_split_fractions(data["split"])
    validation = ValidationParams.from_dict(data["validation"], "data.validation")
    common = {
        "data": data,
        "mdp": name,
        "action": action,
        "target": target,
        "stand": resolved,
        "validation": validation,
        "history": history,
    }
    if data["source"] == "synthetic":
        check_twin(resolved)  # the simulator is the stand's twin
        mill, controller, family = _check_synthetic(data)
        # its log is read back as data=historian reads it: one log, one dataset
        return DatasetRequest(
            **common,
            spec=HistorianSpec().for_stand(resolved),
            mill=mill,
            controller=controller,
            family=family,
        )
    if data["source"] == "historian":
        spec = HistorianSpec.from_dict({k: data[k] for k in SPEC_KEYS}, "data")
        spec = spec.for_stand(resolved, "data")
        return DatasetRequest(**common, spec=spec)
    raise ConfigError(f"data.source must be synthetic or historian, got {data['source']!r}")


def build_dataset(
    request: DatasetRequest, cache_dir: str | Path, report_dir: Path | None = None
) -> tuple[Path, dict[str, Any], bool]:
    """Build (or find) the dataset of ``request``; returns ``(path, meta, cached)``.

    Raises :class:`~flatness.data.historian.DataError` for bad data (before anything is
    written; the validation report is then saved under ``report_dir``).
    """
    files = request.files()
    key = config_hash(request.identity(files))
    final = cache_entry(cache_dir, "dataset", key)
    if is_complete(final) and intact(final):
        return final, json.loads((final / "meta.json").read_text()), True

    with exclusive(final):  # parallel jobs of a sweep: one builds, the others wait
        if is_complete(final):
            if intact(final, warn=False):
                return final, json.loads((final / "meta.json").read_text()), True
            set_aside(final)  # damaged since it was written: rebuilt below
        return _build_entry(final, key, request, files, report_dir)


def intact(entry: Path, warn: bool = True) -> bool:
    """Whether a dataset cache entry still matches its recorded hash; a damaged one is
    reported on stderr (and rebuilt by the caller), never read."""
    problem = verify_dataset(entry)
    if problem and warn:
        print(
            f"flatness: warning: dataset cache entry {entry} is damaged ({problem}); rebuilding it",
            file=sys.stderr,
        )
    return problem is None


def _build_entry(
    final: Path,
    key: str,
    request: DatasetRequest,
    files: list[Path] | None,
    report_dir: Path | None,
) -> tuple[Path, dict[str, Any], bool]:
    data = request.data
    source: dict[str, Any] = {"kind": data["source"], "config": data, "config_key": key}
    if request.family is not None:  # the drawn mill: what it is, beside the seed
        source["family"] = request.family
    with atomic_directory(final) as tmp:
        if files is None:
            total = data["num_coils"] * data["coil_length"]
            t0 = time.perf_counter()
            with tqdm(
                total=total, desc="simulating", unit="sample", unit_scale=True, file=sys.stderr
            ) as bar:
                log = simulate_log(
                    num_coils=data["num_coils"],
                    coil_length=data["coil_length"],
                    seed=data["seed"],
                    mill=request.mill,
                    controller=request.controller,
                    stand=request.stand,
                    batch_coils=data["batch_coils"],
                    coil_gap_s=data["coil_gap_s"],
                    on_step=bar.update,
                    target=request.target,
                )
            source["simulate_seconds"] = round(time.perf_counter() - t0, 3)
            files = [tmp / "log.parquet"]
            log.to_parquet(files[0], index=False)
            del log
            names = [str(final / "log.parquet")]  # where the log is once the entry is final
        else:
            names = [str(f) for f in files]
        report_path = Path(report_dir) / "validation_report.json" if report_dir else None
        meta, report = ingest(
            files,
            request.spec,
            request.validation,
            tmp,
            mdp=request.mdp,
            action=request.action,
            target=request.target,
            split_fractions=data["split"],
            seed=data["seed"],
            stand=request.stand,
            source=source,
            report_path=report_path,
            names=names,
            history=request.history,
        )
        td = TensorDict.load_memmap(tmp / "td")
        meta["summary"] = signal_summary(td, meta)
        meta["validation"] = report.to_dict()
        write_json_atomic(tmp / "report.json", report.to_dict())
        write_json_atomic(tmp / "meta.json", meta)  # last: marks the entry complete
    return final, meta, False


def dataset_for_run(
    request: DatasetRequest, cache_dir: str | Path, run_dir: str | Path
) -> tuple[Path, dict[str, Any], bool]:
    """:func:`build_dataset` for a job whose outputs go to ``run_dir``; returns
    ``(path, meta, cached)``.

    Keeps a copy of the validation report as ``run_dir/validation_report.json`` (also when
    validation stops the run) and records the dataset in ``run_dir/dataset.json``: its
    path, content hash and config key. (Print ``report_lines(meta["validation"], cached)``
    to show what validation found, also for a reused entry.)
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path, meta, cached = build_dataset(request, cache_dir, report_dir=run_dir)
    write_json_atomic(run_dir / "validation_report.json", meta["validation"])
    write_json_atomic(
        run_dir / "dataset.json",
        {
            "path": str(Path(path).resolve()),
            "content_hash": meta["content_hash"],
            "config_key": meta["source"].get("config_key"),
            "cached": cached,
            "n_transitions": meta["n_transitions"],
            "n_coils": meta["n_coils"],
        },
    )
    return path, meta, cached
