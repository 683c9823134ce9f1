"""Does the verdict hold on mills it has never seen? The recommended pipeline on a family.

    python -m benchmarks.studies.bench_mills [--mills 12] [--first-seed 1000] [--jobs 1]
        [--path simulator|historian|both] [--controller factory|commissioned]
        [--out outputs/bench_mills] [--experiment recommended] [-- OVERRIDE ...]

For each of ``--mills`` mills of the family (``data.family.seed`` = ``--first-seed``,
``--first-seed + 1``, ...; ``--controller``: the family's part, ``data.family.controller``;
``docs/mills.md``), one process runs ``flatness-train experiment=<--experiment>
data.family.seed=<seed>``: the mill's log, its offset-free model, the learned MPC and its
verdict, and the true plant's steady-rolling scores beside the yardsticks. That is the
*simulator's path*, where the tool is handed the factory PI's parameters.

``--path historian`` (or ``both``) takes the user's path as well: the mill's log is written
as a historian export (``<run>/historian/export/log.parquet``) and a second process runs
``flatness-train experiment=<--experiment> data=historian data.path=<export>``, nothing
else known (the overrides after ``--`` that make the simulated log, ``data.*`` other than
``data.validation.*`` and ``data.split.*``, are not passed on); its verdict compares with a
behaviour clone of the mill's controller. The controller it saved (``policy.pt``) is then
scored on that mill's plant with the simulator path's protocol (the same coils and random
numbers, the same factory PI and yardsticks), into ``<run>/historian/plant.json``.

``--jobs`` processes run side by side (one thread each); a run whose directory already holds
a ``summary.json`` is read, not rerun (``--rerun`` to run it again). Anything after ``--`` is
passed to every run (``-- train.steps=...``); the runs share ``<--out>/cache``.

Per mill and path it prints: the drawn dead time and dither, the plant's change of mean
|flatness - target| against the factory PI per state [%], the share of the PI -> oracle gap
closed per state, the learned model's change against its baseline per state (the PI, or the
clone on the user's path), and the tool's verdict from the log
(:mod:`flatness.evaluation.verdict`: ``recommend``, ``recommend with detuning``, or ``do not
deploy`` with the reason); for the user's path also whether its dataset is the simulator
path's (the content hash). At the end, per path: the share of mills where the controller is
at least 10 % better than the PI in every state, the share where it closes at least half of
the gap in every state (a state without a figure, a measuring roll's zone that no strip of
the plant's coils covered, is none of the mill's), the false-go count (the tool recommends
the controller, detuned or not, and the plant finds it worse than the PI in any state), the
false no-go count (the
tool says do not deploy on a mill where the plant finds the controller at least 10 % better
than the PI in every state), the coverage (over mills and states, the share where the
model's 95 % interval of the change it judged holds the plant's change against the PI) and
the margin (how far above the upper end of the model's 95 % interval the plant's change lay,
in the 95th percentile of the states: on the tuning mills, what ``eval.verdict.margin_pct``
is set from) and how much of the controller's gain the integral controller tuned from the
log already gets on the plant. The last line per path, for scripts:
``mills=<K> path=<p> win_every_state=<n> gap_half=<n> false_go=<n> false_no_go=<n>
coverage=<x> margin=<points>``.

Seeds below 1000 are for tuning the pipeline, 1000 and up for scoring it
(``flatness.plant.family.SCORED_FROM``): report figures of seeds >= 1000 only.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from flatness.evaluation.verdict import VerdictParams, verdict
from flatness.plant.family import CONTROLLERS

WIN = -10.0  # [%] a win: at least 10 % better than the PI in every state
GAP = 0.5  # a good controller closes at least half of the PI -> oracle gap in every state
COVER = 0.95  # the share of states the verdict's margin is to cover (margin)
PATHS = ("simulator", "historian")
# what makes the simulated log: not passed on to the user's path, which knows only the file
SIMULATOR_ONLY = ("data.",)
PASSED_ON = ("data.validation.", "data.split.", "data.seed=")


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


def mill_row(
    summary: dict[str, Any], drawn: dict[str, Any] | None = None, plant: dict | None = None
) -> dict[str, Any]:
    """One mill's figures from its run's ``summary.json`` (and its family draws); ``plant``:
    the plant's steady-rolling answer where the run had none (the user's path)."""
    plant = plant if plant is not None else summary["final"]["plant"]["steady"]
    change = [float(c) for c in plant["mean_abs_change_pct"]]
    gap = [float(g) for g in plant["gap_closed"]]
    v = summary.get("verdict") or {}
    steady = summary["final"]["pnn"]["steady"]
    # what the verdict judged; a summary from before the verdict: the change against the PI
    model = v.get("model_change_pct") or steady["mean_abs_change_pct"]
    interval = v.get("model_ci95") if v else (steady.get("ci95") or {}).get("mean_abs_change_pct")
    rec = recommendation(summary)
    # a state with no figure: a measuring roll's zone no strip of the plant's coils covered
    judged = [i for i, c in enumerate(change) if not math.isnan(c)]
    win = all(change[i] <= WIN for i in judged)
    return {
        "change": change,
        "gap": gap,
        "model": [float(c) for c in model],
        "interval": interval,
        "recommendation": rec,
        "text": v.get("text", rec),
        # the share of the controller's gain over the PI the integral controller tuned from
        # the log already gets on the plant, per state (None before the yardstick existed)
        "simple": (v.get("simple_share") or {}).get("plant"),
        "win": win,
        "gap_half": all(gap[i] >= GAP for i in judged),
        "false_go": rec.startswith("recommend") and any(change[i] > 0 for i in judged),
        "false_no_go": rec == "do not deploy" and win,
        "drawn": drawn or {},
    }


def coverage(rows: list[dict[str, Any]]) -> tuple[int, int]:
    """Over the rows' states with an interval: how many intervals hold the plant's change."""
    held = total = 0
    for r in rows:
        for (lo, hi), c in zip(r["interval"] or [], r["change"], strict=False):
            if math.isnan(c):  # no figure on the plant (a zone no strip covered)
                continue
            total += 1
            held += lo <= c <= hi
    return held, total


def margin(rows: list[dict[str, Any]], share: float = COVER) -> float | None:
    """How far the plant's change may lie above the upper end of the model's 95 % interval,
    over the rows' states with an interval: the smallest ``m >= 0`` such that at least
    ``share`` of them have ``plant <= upper + m`` (the verdict's ``eval.verdict.margin_pct``
    is set from the tuning mills' figure); None without intervals."""
    excess = sorted(
        c - hi
        for r in rows
        for (_, hi), c in zip(r["interval"] or [], r["change"], strict=False)
        if not math.isnan(c)  # no figure on the plant
    )
    if not excess:
        return None
    k = max(0, math.ceil(share * len(excess)) - 1)  # the share-th of them, from below
    return max(0.0, excess[k])


def tally(rows: list[dict[str, Any]], path: str = "simulator") -> dict[str, Any]:
    """The counts the last line reports."""
    held, total = coverage(rows)
    m = margin(rows)
    return {
        "mills": len(rows),
        "path": path,
        "win_every_state": sum(r["win"] for r in rows),
        "gap_half": sum(r["gap_half"] for r in rows),
        "false_go": sum(r["false_go"] for r in rows),
        "false_no_go": sum(r["false_no_go"] for r in rows),
        "coverage": f"{held / total:.2f}" if total else "-",
        "margin": "-" if m is None else f"{m:.1f}",
    }


def _fmt(values, spec: str) -> str:
    return " ".join(format(v, spec) for v in values)


def _run(cmd: list[str], run_dir: Path, what: str) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    with open(run_dir / "bench.log", "w") as log:
        done = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, check=False)
    if done.returncode != 0:
        raise RuntimeError(
            f"{what}: the run failed (rc {done.returncode}); see {run_dir}/bench.log"
        )
    print(f"  {what}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)


def mill_overrides(seed: int, controller: str) -> list[str]:
    """The overrides that make mill ``seed`` of the family's part ``controller``."""
    part = [f"data.family.controller={controller}"] if controller != "factory" else []
    return [f"data.family.seed={seed}", *part]


def run_mill(seed: int, out: Path, experiment: str, extra: list[str], rerun: bool,
             controller: str = "factory") -> Path:  # fmt: skip
    """Train (or find) the simulator path's run of mill ``seed``; its run directory."""
    run_dir = out / (f"mill_{seed}" if controller == "factory" else f"mill_{seed}_{controller}")
    if (run_dir / "summary.json").is_file() and not rerun:
        return run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable, "-m", "flatness.cli.train", f"experiment={experiment}",
        *mill_overrides(seed, controller), f"hydra.run.dir={run_dir}", *extra,
    ]  # fmt: skip
    _run(cmd, run_dir, f"mill {seed}")
    return run_dir


def user_overrides(extra: list[str]) -> list[str]:
    """The overrides of ``extra`` a user of ``data=historian`` has: not those that make the
    simulated log."""
    return [o for o in extra if not o.startswith(SIMULATOR_ONLY) or o.startswith(PASSED_ON)]


def run_historian(sim_dir: Path, experiment: str, extra: list[str], rerun: bool) -> Path:
    """The user's path on the log of the simulator path's run ``sim_dir``: the log written as
    a historian export and run with ``data=historian``; its run directory."""
    run_dir = sim_dir / "historian"
    if (run_dir / "summary.json").is_file() and not rerun:
        return run_dir
    export = run_dir / "export"
    export.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(_entry(sim_dir) / "log.parquet", export / "log.parquet")
    cmd = [
        sys.executable, "-m", "flatness.cli.train", f"experiment={experiment}", "data=historian",
        f"data.path={export / 'log.parquet'}", f"hydra.run.dir={run_dir}",
        *user_overrides(extra),
    ]  # fmt: skip
    _run(cmd, run_dir, f"{sim_dir.name} (historian)")
    (run_dir / "plant.json").unlink(missing_ok=True)  # a new controller: scored again
    return run_dir


def plant_answer(run_dir: Path, overrides: list[str]) -> dict[str, Any]:
    """The plant's steady-rolling answer for the controller a run saved (``policy.pt``), on
    the mill that ``overrides`` compose, with the protocol of that mill's simulator-path run
    (:func:`flatness.evaluation.steady.on_plant`: its coils, random numbers, factory PI and
    yardsticks); kept in ``run_dir/plant.json``."""
    kept = run_dir / "plant.json"
    if kept.is_file():
        return json.loads(kept.read_text())
    from flatness.cli.compose import build_and_load, compose_config, evaluation_model_of
    from flatness.cli.config import run_settings
    from flatness.evaluation import steady
    from flatness.evaluation.testbed import Testbed
    from flatness.runs import POLICY
    from flatness.training.policy import load_policy

    cfg = compose_config(*overrides)
    settings = run_settings(cfg)
    request = settings.dataset
    dataset = build_and_load(cfg)  # the simulator path's dataset: found in the cache
    model, _, _ = evaluation_model_of(cfg, dataset, verbose=False)
    bench = Testbed(
        model, dataset[1], dataset[2], settings.eval, request.controller, request.mill,
        request.data.get("coil_length", 0),
    )  # fmt: skip
    result, _ = steady.on_plant(bench, load_policy(run_dir / POLICY))
    kept.write_text(json.dumps(result, indent=1))
    return json.loads(kept.read_text())


def _entry(run_dir: Path) -> Path:
    return Path(json.loads((run_dir / "dataset.json").read_text())["path"])


def _drawn(run_dir: Path) -> dict[str, Any]:
    """The family draws recorded in the run's dataset."""
    return json.loads((_entry(run_dir) / "meta.json").read_text())["source"].get("family") or {}


def _same_dataset(a: Path, b: Path) -> bool:
    """Whether two runs trained on datasets of the same content hash."""
    hashes = [json.loads((d / "dataset.json").read_text())["content_hash"] for d in (a, b)]
    return hashes[0] == hashes[1]


def print_rows(path: str, seeds: list[int], rows: list[dict[str, Any]]) -> None:
    print(f"path={path}")
    print("mill  delay dither  plant vs PI per state [%]   gap closed            "
          "model vs baseline [%]        recommendation")  # fmt: skip
    for seed, row in zip(seeds, rows, strict=True):
        d = row["drawn"]
        flag = " FALSE GO" if row["false_go"] else (" FALSE NO-GO" if row["false_no_go"] else "")
        same = {True: "", False: " (its dataset differs from the simulator path's)"}
        print(
            f"{seed:5d} {d.get('delay_steps', '-'):>5} {100 * d.get('dither_frac', 0):5.2f}%  "
            f"{_fmt(row['change'], '+6.1f')}   {_fmt(row['gap'], '+5.2f')}   "
            f"{_fmt(row['model'], '+6.1f')}   {row['text']}{flag}"
            f"{same.get(row.get('same_dataset'), '')}"
        )


def summary_lines(path: str, rows: list[dict[str, Any]]) -> list[str]:
    """The closing lines of one path: the shares, the simple yardstick, the counts."""
    counts = tally(rows, path)
    k = counts["mills"]
    held, total = coverage(rows)
    lines = [
        f"path={path}: controller >= 10 % better than the PI in every state: "
        f"{counts['win_every_state']}/{k}; closes >= half the gap in every state: "
        f"{counts['gap_half']}/{k}; recommended: "
        f"{sum(r['recommendation'].startswith('recommend') for r in rows)}/{k}; false go "
        f"(recommended, worse than the PI in a state on the plant): {counts['false_go']}; "
        f"false no-go (do not deploy, >= 10 % better in every state): {counts['false_no_go']}; "
        f"the model's 95 % interval holds the plant's change in {held} of {total} states"
    ]
    simple = [r["simple"] for r in rows if r["simple"] is not None]
    if simple:
        # a state where the controller loses to the PI has no gain to share: left out
        per_state = [[s[i] for s in simple if s[i] is not None] for i in range(len(simple[0]))]
        med = [statistics.median(v) if v else None for v in per_state]
        lines.append(
            "integral control tuned from the log gets (median over mills, per state) "
            + " ".join("-" if m is None else f"{100 * m:.0f}%" for m in med)
            + " of the controller's gain over the PI on the plant"
        )
    lines.append(" ".join(f"{name}={value}" for name, value in counts.items()))
    return lines


def main(argv: list[str] | None = None) -> dict[str, dict[str, Any]]:
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mills", type=int, default=12)
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--path", choices=(*PATHS, "both"), default="simulator")
    parser.add_argument("--controller", choices=CONTROLLERS, default="factory")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_mills"))
    parser.add_argument("--experiment", default="recommended")
    parser.add_argument("--rerun", action="store_true")
    args = parser.parse_args(own)
    if args.mills < 1 or args.jobs < 1:
        parser.error("--mills and --jobs must be >= 1")
    if args.first_seed < 1000:
        print("note: seeds below 1000 are the tuning mills; scored figures use seeds >= 1000")
    if not any(o.startswith("paths.cache_dir=") for o in extra):
        extra = [f"paths.cache_dir={(args.out / 'cache').resolve()}", *extra]
    paths = PATHS if args.path == "both" else (args.path,)
    seeds = list(range(args.first_seed, args.first_seed + args.mills))
    print(f"{args.mills} mills of the family (seeds {seeds[0]}-{seeds[-1]}, "
          f"controller={args.controller}), experiment={args.experiment}, "
          f"path={'+'.join(paths)}, {args.jobs} process(es) of 1 thread")  # fmt: skip

    def one(seed: int) -> dict[str, Path]:
        dirs = {"simulator": run_mill(seed, args.out, args.experiment, extra, args.rerun,
                                      args.controller)}  # fmt: skip
        if "historian" in paths:
            dirs["historian"] = run_historian(dirs["simulator"], args.experiment, extra, args.rerun)
        return dirs

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        dirs = list(pool.map(one, seeds))
    results = {}
    for path in paths:
        rows = []
        for seed, d in zip(seeds, dirs, strict=True):
            summary = json.loads((d[path] / "summary.json").read_text())
            plant = None
            if path == "historian":
                mill = [f"experiment={args.experiment}", *mill_overrides(seed, args.controller)]
                plant = plant_answer(d[path], [*mill, *extra])
            row = mill_row(summary, _drawn(d["simulator"]), plant)
            if path == "historian":
                row["same_dataset"] = _same_dataset(d["simulator"], d[path])
            rows.append(row)
        print_rows(path, seeds, rows)
        results[path] = rows
    counts = {}
    for path in paths:
        for line in summary_lines(path, results[path]):
            print(line)
        counts[path] = tally(results[path], path)
    return counts


if __name__ == "__main__":
    main()
