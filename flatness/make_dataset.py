"""``flatness-data``: build a dataset (Hydra entry point).

    flatness-data                                   # embedded default: the simulated mill
    flatness-data data.num_coils=20 data.seed=3     # smaller, another seed
    flatness-data data=historian data.path=FILE     # a mill's CSV / Parquet export

The embedded default rolls the PI-controlled plant and writes its per-step log as Parquet;
a historian export is read where it lies. Either way the log goes through the same
validation and MDP builder (:func:`flatness.data.ingest.ingest`), and the dataset lands in
``<paths.cache_dir>/dataset/<hash>``, ``<hash>`` being a hash of the configs (and, for
files, their size and modification time). A second run with the same inputs finds it and
only prints the summary (and the validation report of when it was built). Writes are
atomic: an interrupted run leaves no entry. :func:`dataset_for_run` is the same for a job
of another tool (``flatness-train``): it also leaves ``validation_report.json`` and
``dataset.json`` (the entry's path and content hash) in the job's run directory.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tqdm import tqdm

from flatness import schema
from flatness.config import hydra_command, register_configs
from flatness.data.dataset import check_split_fractions, is_complete, verify_dataset
from flatness.data.historian import DataError, HistorianSpec, list_files
from flatness.data.ingest import ingest
from flatness.data.mdp import check_mdp
from flatness.data.store import (
    atomic_directory,
    cache_entry,
    config_hash,
    exclusive,
    set_aside,
    write_json_atomic,
)
from flatness.data.validate import ValidationParams, report_lines
from flatness.plant.mill import MillParams
from flatness.plant.pi import PIParams
from flatness.plant.simulate import simulate_log
from flatness.schema import ConfigError

CACHE_VERSION = 2  # bump when the simulator or the builder changes what a config produces
SUMMARY_SAMPLE = 2_000_000  # rows for the percentiles of the summary (min / max are exact)
SPEC_KEYS = ("columns", "units", "format", "csv_sep", "csv_decimal", "csv_encoding", "chunk_rows")


def synthetic_spec() -> HistorianSpec:
    """How ``flatness-data`` reads back the simulator's own Parquet log."""
    spec = HistorianSpec()
    spec.columns.update({"step": "step", **{n: n for n in schema.ACTUAL_NAMES}})
    return spec


def signal_summary(td: TensorDictBase, meta: dict[str, Any]) -> dict[str, Any]:
    """Per-signal ranges and the behaviour policy's mean |flatness| per state.

    Over the transitions' observations (flatness) and actions: min, max and the mean
    |flatness| exactly, the 0.5 / 99.5 percentiles on an evenly strided sample of at most
    ``SUMMARY_SAMPLE`` rows.
    """
    n = td.batch_size[0]
    stride = max(1, n // SUMMARY_SAMPLE)
    obs, act = td["observation"], td["action"]
    names = list(schema.FLATNESS_NAMES) + [
        f"{a}{' (increment)' if meta['mdp']['action_kind'] == 'increment' else ''}"
        for a in schema.ACTION_NAMES
    ]
    lo = np.full(8, np.inf)
    hi = np.full(8, -np.inf)
    abs_sum = np.zeros(4)
    for start in range(0, n, 1 << 20):
        x = np.concatenate(
            (obs[start : start + (1 << 20), :4].numpy(), act[start : start + (1 << 20)].numpy()), 1
        ).astype(np.float64)
        lo, hi = np.minimum(lo, x.min(0)), np.maximum(hi, x.max(0))
        abs_sum += np.abs(x[:, :4]).sum(0)
    sample = np.concatenate((obs[::stride, :4].numpy(), act[::stride].numpy()), 1)
    q = np.quantile(sample.astype(np.float64), [0.005, 0.995], axis=0)
    return {
        "ranges": {
            name: {"min": lo[j], "p0.5": q[0, j], "p99.5": q[1, j], "max": hi[j]}
            for j, name in enumerate(names)
        },
        "mean_abs_flatness": dict(zip(schema.FLATNESS_NAMES, (abs_sum / n).tolist(), strict=True)),
        "percentile_sample_stride": stride,
    }


def print_summary(meta: dict[str, Any], path: Path, cached: bool) -> None:
    s = meta["summary"]
    split = meta["split_transitions"]
    print(f"dataset {'(cached) ' if cached else ''}{path}")
    print(
        f"  {meta['n_coils']} coils, {meta['n_transitions']} transitions "
        f"(train {split['train']}, val {split['val']}, test {split['test']}), "
        f"mdp {meta['mdp']['name']}, action {meta['mdp']['action_kind']}"
    )
    print(f"  {'signal':18s} {'min':>9s} {'p0.5':>9s} {'p99.5':>9s} {'max':>9s}   bounds")
    bounds = {
        e["name"]: (e["low"], e["high"])
        for e in meta["schema"]["flatness"] + meta["schema"]["actions"]
    }
    for name, r in s["ranges"].items():
        b = bounds.get(name)
        shown = f"[{b[0]:g}, {b[1]:g}]" if b else ""
        print(
            f"  {name:18s} {r['min']:9.3f} {r['p0.5']:9.3f} {r['p99.5']:9.3f} {r['max']:9.3f}"
            f"   {shown}"
        )
    per_state = ", ".join(f"{v:.3f}" for v in s["mean_abs_flatness"].values())
    overall = np.mean(list(s["mean_abs_flatness"].values()))
    print(f"  mean |flatness| per state [I]: {per_state} (mean {overall:.3f})")


def _check_synthetic(data: dict[str, Any]) -> tuple[MillParams, PIParams]:
    for key, least in (("num_coils", 1), ("coil_length", 2)):
        if data[key] < least:
            raise ConfigError(f"data.{key} must be >= {least}, got {data[key]}")
    if data["batch_coils"] is not None and data["batch_coils"] < 1:
        raise ConfigError(f"data.batch_coils must be >= 1 or null, got {data['batch_coils']}")
    if data["coil_gap_s"] < 0:
        raise ConfigError(f"data.coil_gap_s must be >= 0, got {data['coil_gap_s']}")
    mill = MillParams.from_dict(data["mill"], "data.mill")
    return mill, PIParams.from_dict(data["controller"], "data.controller")


def build(cfg: DictConfig, report_dir: Path | None = None) -> tuple[Path, dict[str, Any], bool]:
    """Validate the config, then build (or find) the dataset; returns (path, meta, cached).

    Raises :class:`ConfigError` for a bad config (before any work) and
    :class:`~flatness.data.historian.DataError` for bad data (before anything is written;
    the validation report is then saved under ``report_dir``).
    """
    bounds = schema.resolve_bounds(OmegaConf.to_container(cfg.bounds, resolve=True))
    if cfg.data.get("source") == "historian" and OmegaConf.is_missing(cfg.data, "path"):
        raise ConfigError(
            "data.path is required with data=historian: flatness-data data=historian "
            "data.path=<CSV or Parquet file, or a directory of them>"
        )
    data = OmegaConf.to_container(cfg.data, resolve=True)
    mdp, action = cfg.mdp.name, cfg.mdp.action
    check_mdp(mdp, action)
    check_split_fractions(data["split"])
    validation = ValidationParams.from_dict(data["validation"], "data.validation")
    identity: dict[str, Any] = {"version": CACHE_VERSION, "mdp": [mdp, action], "bounds": bounds}
    mill = controller = None
    if data["source"] == "synthetic":
        mill, controller = _check_synthetic(data)
        spec, files = synthetic_spec(), None
    elif data["source"] == "historian":
        spec = HistorianSpec.from_dict({k: data[k] for k in SPEC_KEYS}, "data")
        files = list_files(data["path"], spec.format)
        identity["files"] = [
            [str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns] for f in files
        ]
    else:
        raise ConfigError(f"data.source must be synthetic or historian, got {data['source']!r}")
    identity["data"] = data
    key = config_hash(identity)
    final = cache_entry(cfg.paths.cache_dir, "dataset", key)
    if is_complete(final) and intact(final):
        return final, json.loads((final / "meta.json").read_text()), True

    with exclusive(final):  # parallel jobs of a sweep: one builds, the others wait
        if is_complete(final):
            if intact(final, warn=False):
                return final, json.loads((final / "meta.json").read_text()), True
            set_aside(final)  # damaged since it was written: rebuilt below
        return _build_entry(final, key, data, files, spec, validation, mdp, action, bounds,
                            mill, controller, report_dir)  # fmt: skip


def intact(entry: Path, warn: bool = True) -> bool:
    """Whether a dataset cache entry still matches its recorded hash; a damaged one is
    reported on stderr (and rebuilt by the caller), never read."""
    problem = verify_dataset(entry)
    if problem and warn:
        print(f"flatness: warning: dataset cache entry {entry} is damaged ({problem}); "
              "rebuilding it", file=sys.stderr)  # fmt: skip
    return problem is None


def _build_entry(final, key, data, files, spec, validation, mdp, action, bounds, mill,
                 controller, report_dir) -> tuple[Path, dict[str, Any], bool]:  # fmt: skip
    source: dict[str, Any] = {"kind": data["source"], "config": data, "config_key": key}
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
                    mill=mill,
                    controller=controller,
                    bounds=bounds,
                    batch_coils=data["batch_coils"],
                    coil_gap_s=data["coil_gap_s"],
                    on_step=bar.update,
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
            spec,
            validation,
            tmp,
            mdp=mdp,
            action=action,
            split_fractions=data["split"],
            seed=data["seed"],
            bounds=bounds,
            source=source,
            report_path=report_path,
            names=names,
        )
        td = TensorDict.load_memmap(tmp / "td")
        meta["summary"] = signal_summary(td, meta)
        meta["validation"] = report.to_dict()
        write_json_atomic(tmp / "report.json", report.to_dict())
        write_json_atomic(tmp / "meta.json", meta)  # last: marks the entry complete
    return final, meta, False


def dataset_for_run(
    cfg: DictConfig, run_dir: Path, verbose: bool = True
) -> tuple[Path, dict[str, Any], bool]:
    """:func:`build` for a job whose outputs go to ``run_dir``; returns (path, meta, cached).

    Prints the validation summary (marked as cached when the entry was built before, so a
    reused dataset says what validation found as a fresh one does), keeps a copy of the
    report as ``run_dir/validation_report.json`` (also when validation stops the run) and
    records the dataset in ``run_dir/dataset.json``: its path, content hash and config key.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path, meta, cached = build(cfg, report_dir=run_dir)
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
    if verbose:
        for line in report_lines(meta["validation"], cached=cached):
            print(line)
    return path, meta, cached


@contextmanager
def user_errors(prog: str) -> Iterator[None]:
    """A CLI's handling of errors the user can cause: the message without a traceback and
    exit code 2 for a bad config, 3 for bad data."""
    try:
        yield
    except ConfigError as err:
        print(f"{prog}: config error: {err}", file=sys.stderr)
        sys.exit(2)
    except DataError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        sys.exit(3)


@hydra_command
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    with user_errors("flatness-data"):
        path, meta, cached = dataset_for_run(cfg, run_dir)
    print_summary(meta, path, cached)


register_configs()

if __name__ == "__main__":
    main()
