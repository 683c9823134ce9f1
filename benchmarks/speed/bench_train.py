"""Wall time and peak memory of the main job, ``flatness-train`` on the embedded default
(targets: <= 10 min on 2 cores, peak RSS <= 2 GB).

    python -m benchmarks.speed.bench_train [extra overrides ...]

Runs ``flatness-train`` as a child process with a fresh cache in a temporary directory (so
the dataset is simulated and the PNN fitted, as on a first run) and prints the wall time,
the child's peak resident memory (``getrusage``) and the summary's timings.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    extra = sys.argv[1:]
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        cmd = [
            sys.executable,
            "-m",
            "flatness.cli.train",
            f"paths.cache_dir={tmp}/cache",
            f"hydra.run.dir={run}",
            *extra,
        ]
        t0 = time.perf_counter()
        out = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        if out.returncode != 0:
            print(out.stderr[-3000:])
            sys.exit(out.returncode)
        summary = json.loads((run / "summary.json").read_text())
    print(" ".join(["flatness-train", *extra]))
    print(out.stdout.strip())
    print(
        f"wall time {wall:.0f} s (training {summary['seconds']['training']:.0f} s), "
        f"peak RSS {peak_mb:.0f} MB"
    )


if __name__ == "__main__":
    main()
