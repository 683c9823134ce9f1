"""Does the verdict hold on mills it has never seen? The recommended pipeline on a family.

    python -m benchmarks.studies.bench_mills [--mills 12] [--first-seed 1000] [--jobs 1]
        [--out outputs/bench_mills] [--experiment recommended] [-- OVERRIDE ...]

For each of ``--mills`` mills of the family (``data.family.seed`` = ``--first-seed``,
``--first-seed + 1``, ...; ``docs/mills.md``), one process runs
``flatness-train experiment=<--experiment> data.family.seed=<seed>``: the mill's log, its
offset-free model, the learned MPC and its verdict, and the true plant's steady-rolling
scores beside the yardsticks. ``--jobs`` processes run side by side (one thread each); a mill
whose run directory already holds a ``summary.json`` is read, not rerun (``--rerun`` to run
it again). Anything after ``--`` is passed to every run (``-- train.steps=...``).

Per mill it prints: the drawn dead time and dither, the plant's change of mean
|flatness - target| against the factory PI per state [%], the share of the PI -> oracle gap
closed per state, the learned model's verdict (its change against the PI per state), and
the tool's verdict from the log (:mod:`flatness.evaluation.verdict`: ``recommend``,
``recommend with detuning``, or ``do not deploy`` with the reason and a logging plan). At the
end: the share of mills where the controller is at least 10 % better than the PI in every
state, the share where it closes at least half of the gap in every state, and the false-go
count: mills where the tool recommends the controller (detuned or not) and the plant finds
it worse than the PI in any state; and how much of the controller's gain the integral
controller tuned from the log already gets on the plant. The last line, for scripts:
``mills=<K> win_every_state=<n> gap_half=<n> false_go=<n>``.

Seeds below 1000 are for tuning the pipeline, 1000 and up for scoring it
(``flatness.plant.family.SCORED_FROM``): report figures of seeds >= 1000 only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from flatness.evaluation.verdict import VerdictParams, verdict

WIN = -10.0  # [%] a win: at least 10 % better than the PI in every state
GAP = 0.5  # a good controller closes at least half of the PI -> oracle gap in every state


def recommendation(summary: dict[str, Any]) -> str:
    """What the tool says from a run's summary, before the plant is asked: the run's verdict
    (``summary["verdict"]``, :mod:`flatness.evaluation.verdict`: ``recommend``,
    ``recommend with detuning`` or ``do not deploy``), worked out again from the stored
    figures with this version's thresholds for a summary written before the verdict was."""
    v = summary.get("verdict")
    if v is None:
        v = verdict(
            summary["pnn"].get("identifiability"),
            summary["final"]["pnn"]["steady"],
            VerdictParams(),
        )
    return v["verdict"]


def mill_row(summary: dict[str, Any], drawn: dict[str, Any] | None = None) -> dict[str, Any]:
    """One mill's figures from its run's ``summary.json`` (and its family draws)."""
    plant = summary["final"]["plant"]["steady"]
    change = [float(c) for c in plant["mean_abs_change_pct"]]
    gap = [float(g) for g in plant["gap_closed"]]
    model = [float(c) for c in summary["final"]["pnn"]["steady"]["mean_abs_change_pct"]]
    rec = recommendation(summary)
    return {
        "change": change,
        "gap": gap,
        "model": model,
        "recommendation": rec,
        "text": (summary.get("verdict") or {}).get("text", rec),
        # the share of the controller's gain over the PI the integral controller tuned from
        # the log already gets on the plant, per state (None before the yardstick existed)
        "simple": ((summary.get("verdict") or {}).get("simple_share") or {}).get("plant"),
        "win": all(c <= WIN for c in change),
        "gap_half": all(g >= GAP for g in gap),
        "false_go": rec.startswith("recommend") and any(c > 0 for c in change),
        "drawn": drawn or {},
    }


def tally(rows: list[dict[str, Any]]) -> dict[str, int]:
    """The counts the last line reports."""
    return {
        "mills": len(rows),
        "win_every_state": sum(r["win"] for r in rows),
        "gap_half": sum(r["gap_half"] for r in rows),
        "false_go": sum(r["false_go"] for r in rows),
    }


def _fmt(values, spec: str) -> str:
    return " ".join(format(v, spec) for v in values)


def run_mill(seed: int, out: Path, experiment: str, extra: list[str], rerun: bool) -> Path:
    """Train (or find) the run of mill ``seed``; its run directory."""
    run_dir = out / f"mill_{seed}"
    if (run_dir / "summary.json").is_file() and not rerun:
        return run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable, "-m", "flatness.cli.train", f"experiment={experiment}",
        f"data.family.seed={seed}", f"hydra.run.dir={run_dir}", *extra,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    with open(run_dir / "bench.log", "w") as log:
        done = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, check=False)
    if done.returncode != 0:
        raise RuntimeError(
            f"mill {seed}: the run failed (rc {done.returncode}); see {run_dir}/bench.log"
        )
    print(f"  mill {seed}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return run_dir


def _drawn(run_dir: Path) -> dict[str, Any]:
    """The family draws recorded in the run's dataset."""
    entry = json.loads((run_dir / "dataset.json").read_text())["path"]
    return json.loads((Path(entry) / "meta.json").read_text())["source"].get("family") or {}


def main(argv: list[str] | None = None) -> dict[str, int]:
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mills", type=int, default=12)
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_mills"))
    parser.add_argument("--experiment", default="recommended")
    parser.add_argument("--rerun", action="store_true")
    args = parser.parse_args(own)
    if args.mills < 1 or args.jobs < 1:
        parser.error("--mills and --jobs must be >= 1")
    if args.first_seed < 1000:
        print("note: seeds below 1000 are the tuning mills; scored figures use seeds >= 1000")
    seeds = list(range(args.first_seed, args.first_seed + args.mills))
    print(f"{args.mills} mills of the family (seeds {seeds[0]}-{seeds[-1]}), "
          f"experiment={args.experiment}, {args.jobs} process(es) of 1 thread")  # fmt: skip
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        dirs = list(
            pool.map(lambda s: run_mill(s, args.out, args.experiment, extra, args.rerun), seeds)
        )
    rows = []
    print("mill  delay dither  plant vs PI per state [%]   gap closed            "
          "model vs PI [%]             recommendation")  # fmt: skip
    for seed, run_dir in zip(seeds, dirs, strict=True):
        summary = json.loads((run_dir / "summary.json").read_text())
        row = mill_row(summary, _drawn(run_dir))
        rows.append(row)
        d = row["drawn"]
        flag = " FALSE GO" if row["false_go"] else ""
        print(
            f"{seed:5d} {d.get('delay_steps', '-'):>5} {100 * d.get('dither_frac', 0):5.2f}%  "
            f"{_fmt(row['change'], '+6.1f')}   {_fmt(row['gap'], '+5.2f')}   "
            f"{_fmt(row['model'], '+6.1f')}   {row['text']}{flag}"
        )
    counts = tally(rows)
    k = counts["mills"]
    print(
        f"controller >= 10 % better than the PI in every state: {counts['win_every_state']}/{k}; "
        f"closes >= half the gap in every state: {counts['gap_half']}/{k}; "
        f"recommended: {sum(r['recommendation'].startswith('recommend') for r in rows)}/{k}; "
        f"false go (recommended, worse than the PI in a state on the plant): {counts['false_go']}"
    )
    simple = [r["simple"] for r in rows if r["simple"] is not None]
    if simple:
        # a state where the controller loses to the PI has no gain to share: left out
        per_state = [[s[i] for s in simple if s[i] is not None] for i in range(len(simple[0]))]
        med = [statistics.median(v) if v else None for v in per_state]
        print(
            "integral control tuned from the log gets (median over mills, per state) "
            + " ".join("-" if m is None else f"{100 * m:.0f}%" for m in med)
            + " of the controller's gain over the PI on the plant"
        )
    print(" ".join(f"{name}={value}" for name, value in counts.items()))
    return counts


if __name__ == "__main__":
    main()
