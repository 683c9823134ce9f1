"""Historian ingestion speed and memory, and replay sampling speed.

    python -m benchmarks.speed.bench_ingest [--rows 1000000 10000000] [--dir /tmp/flatness-bench]

For each size it writes a historian-format Parquet log (coils of 1000 samples, valid
values), then ingests it in a fresh process (validation pass + writing pass, default
policies and chunk size) and prints rows/s and that process's peak RSS. Targets: >= 10^6
rows/s, peak RSS flat in the file size and <= 1.5 GB at 10^7 rows. Then it samples batches
of 256 from the 10^6-transition train split: target >= 3,000 batches/s.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from flatness.stand import paper

COIL = 1000


def make_log(path: Path, rows: int, seed: int = 0) -> None:
    """Write ``rows`` valid historian rows in row groups of 10^6 (bounded memory)."""
    rng = np.random.default_rng(seed)
    low, high = (t.numpy() for t in paper().action_bounds())
    writer = None
    for start in range(0, rows, 1_000_000):
        n = min(1_000_000, rows - start)
        i = np.arange(start, start + n)
        cols = {
            "coil_id": (i // COIL + 1).astype(np.int64),
            "step": (i % COIL).astype(np.int64),
            "time_s": (i // COIL) * (COIL * 0.2 + 60) + (i % COIL) * 0.2,
        }
        for name in paper().flatness_names:
            cols[name] = rng.normal(0.0, 1.5, n).astype(np.float32)
        for j, name in enumerate(paper().action_names):
            cols[name] = rng.uniform(low[j], high[j], n).astype(np.float32)
        table = pa.table(cols)
        if writer is None:
            writer = pq.ParquetWriter(path, table.schema)
        writer.write_table(table, row_group_size=1_000_000)
    writer.close()


def child(path: Path, out: Path) -> None:
    from flatness.data.historian import HistorianSpec
    from flatness.data.ingest import ingest
    from flatness.data.validate import ValidationParams

    split = {"train": 0.8, "val": 0.1, "test": 0.1}
    t0 = time.perf_counter()
    meta, report = ingest([path], HistorianSpec(), ValidationParams(), out, split_fractions=split)
    sec = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    (out / "meta.json").write_text(json.dumps(meta))
    print(json.dumps({"rows": report.rows_read, "seconds": sec, "peak_rss_mb": rss}))


def sample_speed(dataset: Path, size: int = 1_000_000, seconds: float = 3.0) -> dict[str, float]:
    from flatness.data.dataset import load_dataset
    from flatness.data.replay import make_replay_buffer

    td, meta = load_dataset(dataset)
    a, b = meta["split_ranges"]["train"]
    meta["split_ranges"]["train"] = [a, min(b, a + size)]  # the first `size` train transitions
    result = {"train_transitions": meta["split_ranges"]["train"][1] - a}
    for in_memory in (False, True):
        rb = make_replay_buffer((td, meta), "train", batch_size=256, seed=0, in_memory=in_memory)
        result["in_memory" if in_memory else "memmap_view"] = batches_per_second(rb, seconds)
    return result


def batches_per_second(rb, seconds: float) -> float:
    """``rb.sample()`` calls per second over ``seconds``, after 50 to warm up."""
    for _ in range(50):
        rb.sample()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        rb.sample()
        n += 1
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--dir", type=Path, default=Path("/tmp/flatness-bench"))
    ap.add_argument("--child", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    args.dir.mkdir(parents=True, exist_ok=True)
    print(f"historian ingestion (Parquet, coils of {COIL} samples), fresh process per size")
    for rows in args.rows:
        log = args.dir / f"log_{rows}.parquet"
        if not log.exists():
            make_log(log, rows)
        out = args.dir / f"dataset_{rows}"
        subprocess.run(["rm", "-rf", str(out)], check=True)
        out.mkdir()
        res = subprocess.run(
            [sys.executable, __file__, "--child", str(log), str(out)],
            capture_output=True,
            text=True,
            check=True,
        )
        r = json.loads(res.stdout.strip().splitlines()[-1])
        print(
            f"  {rows:>11,d} rows: {r['seconds']:6.2f} s, "
            f"{r['rows'] / r['seconds'] / 1e6:5.2f} M rows/s, "
            f"peak RSS {r['peak_rss_mb']:7.1f} MB (log {log.stat().st_size / 1e6:.0f} MB)"
        )
    s = sample_speed(args.dir / f"dataset_{max(args.rows)}")
    print(
        f"replay sampling, batch 256 from {s['train_transitions']:,d} train transitions: "
        f"{s['memmap_view']:,.0f} batches/s (memory-mapped view), "
        f"{s['in_memory']:,.0f} batches/s (in memory)"
    )


if __name__ == "__main__":
    main()
