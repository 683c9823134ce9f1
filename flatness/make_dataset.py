"""``flatness-data``: build a dataset from the embedded simulated mill (Hydra entry point).

    flatness-data                              # 100 coils x 1000 steps of PI control
    flatness-data data.num_coils=20 seed=3     # smaller, another seed

It rolls the PI-controlled plant, writes the per-step log as Parquet and the transitions
in TorchRL's offline layout (memory-mapped, with ``meta.json``) under
``<paths.cache_dir>/dataset/<hash>``, where ``<hash>`` is a hash of the configs that
produce it, and prints a summary. A second run with the same configs finds the entry and
only prints the summary. Writes are atomic: an interrupted run leaves no entry.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import pandas as pd
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from flatness import schema
from flatness.config import CONF_DIR, register_configs
from flatness.data.dataset import (
    check_split_fractions,
    is_complete,
    make_meta,
    split_coils,
    write_dataset,
)
from flatness.data.mdp import build_transitions, observation_names
from flatness.data.store import cache_entry, config_hash
from flatness.plant.mill import MillParams
from flatness.plant.pi import PIParams
from flatness.plant.simulate import simulate_log
from flatness.schema import ConfigError

CACHE_VERSION = 1  # bump when the simulator or the builder changes what a config produces


def signal_summary(log: pd.DataFrame) -> dict[str, Any]:
    """Per-signal ranges and PI's mean |flatness| per state, for printing and meta.json."""
    q = [0.005, 0.995]
    ranges = {}
    for name in schema.FLATNESS_NAMES + schema.ACTION_NAMES:
        x = log[name].to_numpy(np.float64)
        lo, hi = np.quantile(x, q)
        ranges[name] = {"min": x.min(), "p0.5": lo, "p99.5": hi, "max": x.max()}
    mean_abs = {n: float(np.abs(log[n].to_numpy(np.float64)).mean()) for n in schema.FLATNESS_NAMES}
    return {
        "ranges": {k: {s: float(v) for s, v in r.items()} for k, r in ranges.items()},
        "mean_abs_flatness": mean_abs,
    }


def print_summary(meta: dict[str, Any], path: Path, cached: bool) -> None:
    s = meta["summary"]
    split = meta["split_transitions"]
    print(f"dataset {'(cached) ' if cached else ''}{path}")
    print(
        f"  {meta['n_coils']} coils, {meta['n_transitions']} transitions "
        f"(train {split['train']}, val {split['val']}, test {split['test']}), "
        f"mdp {meta['mdp']['name']}"
    )
    print(f"  {'signal':18s} {'min':>9s} {'p0.5':>9s} {'p99.5':>9s} {'max':>9s}   Table 1 / bounds")
    bounds = {
        e["name"]: (e["low"], e["high"])
        for e in meta["schema"]["flatness"] + meta["schema"]["actions"]
    }
    for name, r in s["ranges"].items():
        lo, hi = bounds[name]
        print(
            f"  {name:18s} {r['min']:9.3f} {r['p0.5']:9.3f} {r['p99.5']:9.3f} {r['max']:9.3f}"
            f"   [{lo:g}, {hi:g}]"
        )
    per_state = ", ".join(f"{v:.3f}" for v in s["mean_abs_flatness"].values())
    overall = np.mean(list(s["mean_abs_flatness"].values()))
    print(f"  PI mean |flatness| per state [I]: {per_state} (mean {overall:.3f})")


def build(cfg: DictConfig) -> tuple[Path, dict[str, Any], bool]:
    """Validate the config, then build (or find) the dataset; returns (path, meta, cached)."""
    bounds = schema.resolve_bounds(OmegaConf.to_container(cfg.bounds, resolve=True))
    data = OmegaConf.to_container(cfg.data, resolve=True)
    mdp = cfg.mdp.name
    observation_names(mdp)  # rejects an unknown mdp
    if data["source"] != "synthetic":
        raise ConfigError(f"data.source {data['source']!r} is not supported by this version")
    for key, least in (("num_coils", 1), ("coil_length", 2)):
        if data[key] < least:
            raise ConfigError(f"data.{key} must be >= {least}, got {data[key]}")
    if data["batch_coils"] is not None and data["batch_coils"] < 1:
        raise ConfigError(f"data.batch_coils must be >= 1 or null, got {data['batch_coils']}")
    if data["coil_gap_s"] < 0:
        raise ConfigError(f"data.coil_gap_s must be >= 0, got {data['coil_gap_s']}")
    check_split_fractions(data["split"])
    mill = MillParams.from_dict(data["mill"], "data.mill")
    controller = PIParams.from_dict(data["controller"], "data.controller")

    identity = {"version": CACHE_VERSION, "data": data, "mdp": mdp, "bounds": bounds}
    key = config_hash(identity)
    final = cache_entry(cfg.paths.cache_dir, "dataset", key)
    if is_complete(final):
        return final, json.loads((final / "meta.json").read_text()), True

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
    sim_s = time.perf_counter() - t0
    td, coil_ids = build_transitions(log, mdp)
    split = split_coils(coil_ids, data["split"], seed=data["seed"])
    source = {"kind": "synthetic", "config": data, "simulate_seconds": round(sim_s, 3)}
    meta = make_meta(td, coil_ids, split, mdp, bounds, source, config_key=key)
    meta["summary"] = signal_summary(log)
    write_dataset(final, td, meta, log)
    return final, meta, False


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> None:
    try:
        path, meta, cached = build(cfg)
    except ConfigError as err:
        print(f"flatness-data: config error: {err}", file=sys.stderr)
        sys.exit(2)
    print_summary(meta, path, cached)


register_configs()

if __name__ == "__main__":
    main()
