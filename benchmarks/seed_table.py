"""One results-table row per configuration from runs over seeds: the true plant against the model.

    python benchmarks/seed_table.py LABEL=RUN_DIR[,RUN_DIR...] [LABEL=...] [--paired A:B]

Reads each run's ``summary.json`` (steady protocol) and prints, per configuration: the seeds,
the change of mean |flatness - target| against the factory PI per state on the true plant
(mean over seeds [95 % t-interval over seeds]), its range over seeds, the share of the
PI -> oracle gap closed, the policy's mean |flatness - target|, the change against the
re-tuned PI, the learned model's verdict (mean over seeds) with whether its sign agrees with
the plant's in every state, and how many seeds the out-of-data warning flagged. A last line
gives the yardsticks of the first run (the same coils for all). ``--paired A:B``: also the
change of configuration A's mean |flatness - target| against B's on the plant per state [%],
seed by seed (the i-th run of A against the i-th of B), mean [95 % t-interval over the pairs].
A configuration whose runs scored their teacher beside them (``algo.teacher``,
``experiment=recommended_sql``) also gets its change against the teacher of the same seed, on
the same coils, per state: mean over seeds [95 % t-interval], and the worst seed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats


def _summary(run: str) -> dict:
    return json.loads((Path(run) / "summary.json").read_text())


def _fmt(values, digits: int = 0) -> str:
    return " ".join(f"{v:+.{digits}f}" for v in values)


def row(label: str, runs: list[str]) -> str:
    plant, model, gap, level, retuned, flags = [], [], [], [], [], 0
    for run in runs:
        final = _summary(run)["final"]
        p = final["plant"]["steady"]
        plant.append(p["mean_abs_change_pct"])
        model.append(final["pnn"]["steady"]["mean_abs_change_pct"])
        gap.append(p["gap_closed"])
        level.append(p["policy_mean_abs"])
        base = np.asarray(p["baselines"]["pi_retuned"]["mean_abs"])
        retuned.append(100 * (np.asarray(p["policy_mean_abs"]) - base) / base)
        flags += bool(final["pnn"]["steady"].get("ood_warning"))
    plant, model = np.asarray(plant), np.asarray(model)
    n = len(runs)
    mean = plant.mean(0)
    if n > 1:
        half = stats.t.ppf(0.975, n - 1) * plant.std(0, ddof=1) / np.sqrt(n)
    else:
        half = np.zeros_like(mean)
    ci = " ".join(f"{m:+.0f} [{m - h:+.0f}, {m + h:+.0f}]" for m, h in zip(mean, half, strict=True))
    span = ", ".join(f"{a:+.0f}…{b:+.0f}" for a, b in zip(plant.min(0), plant.max(0), strict=True))
    agree = np.sign(model.mean(0)) == np.sign(mean)
    verdict = (
        "sign agrees in every state"
        if agree.all()
        else "sign disagrees in state " + ", ".join(str(i + 1) for i in np.flatnonzero(~agree))
    )
    return (
        f"| {label} | {n} | {ci} | {span} | {_fmt(np.mean(gap, 0), 2)} | "
        + " ".join(f"{v:.3f}" for v in np.mean(level, 0))
        + f" | {_fmt(np.mean(retuned, 0))} | {_fmt(model.mean(0))} ({verdict}) "
        + f"| {flags}/{n} |"
    )


def yardsticks(run: str) -> str:
    p = _summary(run)["final"]["plant"]["steady"]
    parts = [f"factory PI {' / '.join(f'{v:.3f}' for v in p['pi_mean_abs'])}"]
    for key, name in (("pi_retuned", "re-tuned PI"), ("oracle", "oracle"), ("hold", "holding")):
        entry = p["baselines"].get(key)
        if entry:
            parts.append(f"{name} {' / '.join(f'{v:.3f}' for v in entry['mean_abs'])}")
    return "yardsticks (I): " + "; ".join(parts)


def paired(a: list[str], b: list[str]) -> str:
    """A's mean |flatness - target| against B's, run by run [%]: mean [95 % t-interval]."""
    if len(a) != len(b) or len(a) < 2:
        sys.exit("--paired needs two configurations with the same number (>= 2) of runs")
    levels = [
        [np.asarray(_summary(r)["final"]["plant"]["steady"]["policy_mean_abs"]) for r in runs]
        for runs in (a, b)
    ]
    change = 100 * (np.asarray(levels[0]) - np.asarray(levels[1])) / np.asarray(levels[1])
    mean = change.mean(0)
    half = stats.t.ppf(0.975, len(a) - 1) * change.std(0, ddof=1) / np.sqrt(len(a))
    pairs = zip(mean, half, strict=True)
    return " ".join(f"{m:+.1f} [{m - h:+.1f}, {m + h:+.1f}]" for m, h in pairs)


def against_teacher(runs: list[str]) -> str | None:
    """The policy against its teacher per state [%], seed by seed (the run's own paired
    comparison on the plant): mean [95 % t-interval over seeds] and the worst seed; None when
    a run has no teacher."""
    versus = [_summary(r)["final"]["plant"]["steady"].get("versus", {}) for r in runs]
    if not all("teacher" in v for v in versus):
        return None
    change = np.asarray([v["teacher"]["mean_abs_change_pct"] for v in versus])
    mean, n = change.mean(0), len(runs)
    half = stats.t.ppf(0.975, n - 1) * change.std(0, ddof=1) / np.sqrt(n) if n > 1 else 0 * mean
    cells = " ".join(
        f"{m:+.1f} [{m - h:+.1f}, {m + h:+.1f}]" for m, h in zip(mean, half, strict=True)
    )
    return f"{cells}; worst seed {_fmt(change.max(0), 1)}"


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    args, pairs = sys.argv[1:], []
    if "--paired" in args:
        i = args.index("--paired")
        pairs = [args[i + 1].split(":")]
        args = args[:i] + args[i + 2 :]
    configs = {}
    first = None
    print(
        "| configuration | seeds | vs PI, true plant [%] | range over seeds | gap closed | "
        "mean \\|flatness\\| [I] | vs re-tuned PI [%] | learned model [%] | out-of-data flag |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for arg in args:
        label, _, dirs = arg.partition("=")
        runs = dirs.split(",")
        configs[label] = runs
        first = first or runs[0]
        print(row(label, runs))
    print(yardsticks(first))
    for label, runs in configs.items():
        teacher = against_teacher(runs)
        if teacher:
            print(f"{label} against its teacher (the learned MPC of the same seed) [%]: {teacher}")
    for a, b in pairs:
        print(f"{a} against {b}, seed by seed [%]: {paired(configs[a], configs[b])}")


if __name__ == "__main__":
    main()
