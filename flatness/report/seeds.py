"""``flatness-report --seeds``: one results-table row per configuration from its runs over
seeds, the true plant against the learned model (the tables of ``docs/results.md``).

Reads each run's ``summary.json`` (the steady protocol on the true plant, so runs on the
simulated mill) and gives, per configuration: the seeds, the change of mean
|flatness - target| against the factory PI per state on the true plant (mean over seeds
[95 % t-interval over seeds]), its range over seeds, the share of the PI -> oracle gap
closed, the policy's mean |flatness - target|, the change against the re-tuned PI, the
learned model's verdict (mean over seeds) with whether its sign agrees with the plant's in
every state, and how many seeds the out-of-data warning flagged. A last line gives the
yardsticks of the first run (the same coils for all). A pair ``(A, B)``: the change of
configuration A's mean |flatness - target| against B's on the plant per state [%], seed by
seed (the i-th run of A against the i-th of B), mean [95 % t-interval over the pairs]. A
configuration whose runs scored their teacher beside them (``algo.teacher``,
``experiment=recommended_sql``) also gets its change against the teacher of the same seed,
on the same coils, per state: mean over seeds [95 % t-interval], and the worst seed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flatness.evaluation.statistics import percent_change
from flatness.report.aggregate import t_interval
from flatness.runs import SUMMARY, RunDir

HEADER = (
    "| configuration | seeds | vs PI, true plant [%] | range over seeds | gap closed | "
    "mean \\|flatness\\| [I] | vs re-tuned PI [%] | learned model [%] | out-of-data flag |"
)


def seed_table(
    configs: Mapping[str, Sequence[str | Path]], pairs: Sequence[tuple[str, str]] = ()
) -> list[str]:
    """The lines of the table: the header, one row per configuration (``{label: its run
    directories}``, in order), the first run's yardsticks, each configuration's change
    against its teacher where its runs have one, and each pair ``(A, B)`` of labels.

    Raises ``FileNotFoundError`` for a run without ``summary.json`` and ``ValueError`` for
    a summary without the steady comparison on the plant or for a pair that cannot be made.
    """
    if not configs:
        raise ValueError("no configuration: give LABEL=RUN[,RUN...]")
    runs = {label: [_steady(run) for run in dirs] for label, dirs in configs.items()}
    for a, b in pairs:
        for label in (a, b):
            if label not in runs:
                raise ValueError(f"--paired {a}:{b}: no configuration {label!r} ({list(runs)})")
        if len(runs[a]) != len(runs[b]) or len(runs[a]) < 2:
            raise ValueError(
                f"--paired {a}:{b} needs two configurations with the same number (>= 2) of "
                f"runs; {a} has {len(runs[a])}, {b} has {len(runs[b])}"
            )
    lines = [HEADER, "|---|---|---|---|---|---|---|---|---|"]
    lines += [row(label, finals) for label, finals in runs.items()]
    lines.append(yardsticks(next(iter(runs.values()))[0]))
    for label, finals in runs.items():
        teacher = against_teacher(finals)
        if teacher:
            lines.append(
                f"{label} against its teacher (the learned MPC of the same seed) [%]: {teacher}"
            )
    for a, b in pairs:
        lines.append(f"{a} against {b}, seed by seed [%]: {paired(runs[a], runs[b])}")
    return lines


def _steady(run: str | Path) -> dict[str, Any]:
    """The ``final`` block of a run's summary, checked to hold the steady comparison on the
    true plant and in the learned model."""
    path = Path(run) / SUMMARY
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not there (is {run} a finished run?)")
    final = RunDir(run).summary().get("final") or {}
    for where in ("plant", "pnn"):
        if "steady" not in (final.get(where) or {}):
            raise ValueError(
                f"{path}: no final.{where}.steady (a run of the steady protocol on the "
                "simulated mill, eval.protocol=steady, has it)"
            )
    return final


def _fmt(values, digits: int = 0) -> str:
    return " ".join(f"{v:+.{digits}f}" for v in values)


def _cells(mean, half, digits: int) -> str:
    """``mean [low, high]`` per state."""
    return " ".join(
        f"{m:+.{digits}f} [{m - h:+.{digits}f}, {m + h:+.{digits}f}]"
        for m, h in zip(mean, half, strict=True)
    )


def row(label: str, finals: list[dict[str, Any]]) -> str:
    """The configuration's row of the table, from its runs' ``final`` blocks."""
    plant, model, gap, level, retuned, flags = [], [], [], [], [], 0
    for final in finals:
        p = final["plant"]["steady"]
        plant.append(p["mean_abs_change_pct"])
        model.append(final["pnn"]["steady"]["mean_abs_change_pct"])
        gap.append(p["gap_closed"])
        level.append(p["policy_mean_abs"])
        base = p["baselines"]["pi_retuned"]["mean_abs"]
        retuned.append(percent_change(p["policy_mean_abs"], base))
        flags += bool(final["pnn"]["steady"].get("ood_warning"))
    plant, model = np.asarray(plant), np.asarray(model)
    n = len(finals)
    mean, half = t_interval(plant)
    span = ", ".join(f"{a:+.0f}…{b:+.0f}" for a, b in zip(plant.min(0), plant.max(0), strict=True))
    agree = np.sign(model.mean(0)) == np.sign(mean)
    verdict = (
        "sign agrees in every state"
        if agree.all()
        else "sign disagrees in state " + ", ".join(str(i + 1) for i in np.flatnonzero(~agree))
    )
    return (
        f"| {label} | {n} | {_cells(mean, half, 0)} | {span} | {_fmt(np.mean(gap, 0), 2)} | "
        + " ".join(f"{v:.3f}" for v in np.mean(level, 0))
        + f" | {_fmt(np.mean(retuned, 0))} | {_fmt(model.mean(0))} ({verdict}) "
        + f"| {flags}/{n} |"
    )


def yardsticks(final: dict[str, Any]) -> str:
    """The yardsticks' mean |flatness - target| per state on the plant, of one run."""
    p = final["plant"]["steady"]
    parts = [f"factory PI {' / '.join(f'{v:.3f}' for v in p['pi_mean_abs'])}"]
    for key, name in (("pi_retuned", "re-tuned PI"), ("oracle", "oracle"), ("hold", "holding")):
        entry = p["baselines"].get(key)
        if entry:
            parts.append(f"{name} {' / '.join(f'{v:.3f}' for v in entry['mean_abs'])}")
    return "yardsticks (I): " + "; ".join(parts)


def paired(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> str:
    """A's mean |flatness - target| against B's, run by run [%]: mean [95 % t-interval]."""
    level = [[final["plant"]["steady"]["policy_mean_abs"] for final in finals] for finals in (a, b)]
    change = np.asarray([percent_change(x, y) for x, y in zip(*level, strict=True)])
    return _cells(*t_interval(change), 1)


def against_teacher(finals: list[dict[str, Any]]) -> str | None:
    """The policy against its teacher per state [%], seed by seed (the run's own paired
    comparison on the plant): mean [95 % t-interval over seeds] and the worst seed; None when
    a run has no teacher."""
    versus = [final["plant"]["steady"].get("versus", {}) for final in finals]
    if not all("teacher" in v for v in versus):
        return None
    change = np.asarray([v["teacher"]["mean_abs_change_pct"] for v in versus])
    return f"{_cells(*t_interval(change), 1)}; worst seed {_fmt(change.max(0), 1)}"
