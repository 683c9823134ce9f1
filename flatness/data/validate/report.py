"""What validation found and did: :class:`Finding` per kind, the :class:`ValidationReport`,
its hints and :func:`report_lines` for the terminal."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flatness.data.historian import is_optional
from flatness.data.validate.policies import DESCRIPTION, POLICIES


@dataclass
class Finding:
    """One kind of finding: how many, what was done, and the first offending rows."""

    kind: str
    policy: str
    count: int = 0
    rows_dropped: int = 0
    values_clipped: int = 0
    coils_split: int = 0
    examples: list[dict[str, Any]] = field(default_factory=list)
    hint: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "policy": self.policy,
            "rows_dropped": self.rows_dropped,
            "values_clipped": self.values_clipped,
            "coils_split": self.coils_split,
            "first": self.examples,
            **({"hint": self.hint} if self.hint else {}),
        }


@dataclass
class ValidationReport:
    """What validation found and did; printed, and saved as JSON beside the dataset."""

    files: list[str]
    findings: dict[str, Finding]
    rows_read: int = 0
    rows_kept: int = 0
    coils: int = 0
    coil_pieces: int = 0
    sample_period_s: float | None = None
    sample_period_from: str = ""
    file_sample_periods_s: dict[str, float] = field(default_factory=dict)
    # per flatness zone: the kept rows outside the stand's plausible range (counted)
    flatness_outside_range: dict[str, int] = field(default_factory=dict)
    # fixes above data.validation.max_fix_fraction: each stops the run
    too_many_fixes: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    # the first file's columns: read (signal -> column), not read, and signals not used by
    # the MDP (:func:`flatness.data.ingest.resolve_columns`)
    columns: dict[str, Any] = field(default_factory=dict)
    # a measuring roll's zones per zone: the rows read whose strip left it uncovered (no
    # flatness there, masked) and of them those that held a value all the same (not read)
    off_strip: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def fatal(self) -> list[Finding]:
        return [f for f in self.findings.values() if f.count and f.policy == "error"]

    @property
    def failed(self) -> bool:
        """Whether the run must stop: a finding with policy ``error``, or too many fixes."""
        return bool(self.fatal or self.too_many_fixes)

    def to_dict(self) -> dict[str, Any]:
        stopped = {
            "note": "the run stopped and wrote no dataset: rows_kept, rows_dropped, coils and "
            "coil_pieces count the rows that passed the checks (a row with a finding under "
            "policy error is set aside from the later checks), not rows written"
        }
        return {
            "status": "error" if self.failed else "ok",
            **(stopped if self.failed else {}),
            "files": self.files,
            "rows_read": self.rows_read,
            "rows_kept": self.rows_kept,
            "rows_dropped": self.rows_read - self.rows_kept,
            "coils": self.coils,
            "coil_pieces": self.coil_pieces,
            "sample_period_s": self.sample_period_s,
            "sample_period_from": self.sample_period_from,
            "file_sample_periods_s": self.file_sample_periods_s,
            "findings": {k: f.to_dict() for k, f in self.findings.items()},
            "too_many_fixes": self.too_many_fixes,
            "warnings": self.warnings,
            "flatness_outside_range": self.flatness_outside_range,
            "columns": self.columns,
            **({"off_strip": self.off_strip} if self.off_strip else {}),
        }

    def error_message(self, report_path: str | None = None) -> str:
        parts = []
        for f in self.fatal:
            ex = f.examples[0] if f.examples else None
            line = f" (line {ex['line']})" if ex and ex.get("line") else ""
            where = (
                f", first at {ex['file']} row {ex['row']}{line} column {ex['column']} "
                f"(value {ex['value']})"
                if ex
                else ""
            )
            others = [p for p in POLICIES[f.kind] if p != "error"]
            fix = (
                f"set data.validation.policy.{f.kind} to {' or '.join(others)} to go on"
                if others
                else HINTS.get(f.kind, "fix the file")
            )
            hint = f" {f.hint}" if f.hint else ""
            parts.append(f"{f.count} {DESCRIPTION[f.kind]}{where}; {fix}.{hint}")
        parts.extend(t["message"] for t in self.too_many_fixes)
        # e.g. the file order: often the cause of the findings above (interleaved coils)
        parts.extend(f"warning: {w}" for w in self.warnings)
        tail = f" Full report: {report_path}" if report_path else ""
        return "the data failed validation:\n  " + "\n  ".join(parts) + tail


HINTS = {
    "interleaved_coil": "sort the export by coil id and time (a directory's files are read "
    "in name order), then run again"
}


def report_lines(report: Mapping[str, Any], cached: bool = False) -> list[str]:
    """The report (:meth:`ValidationReport.to_dict` form) as lines for the terminal; ``cached``: the
    report of a dataset built earlier and reused (said so in the first line)."""
    out = [
        f"validation{' (cached, from when the dataset was built)' if cached else ''}: "
        f"{report['rows_read']} rows read from {len(report['files'])} file(s), "
        f"{report['rows_kept']} kept, {report['coils']} coils in {report['coil_pieces']} "
        f"pieces, sample period {report['sample_period_s']:.6g} s"
    ]
    periods = report.get("file_sample_periods_s") or {}
    if len({round(v, 9) for v in periods.values()}) > 1:
        shown = ", ".join(f"{Path(k).name} {v:.6g} s" for k, v in periods.items())
        out.append(f"  sample period per file: {shown}")
    for kind, f in report["findings"].items():
        if not f["count"]:
            continue
        done = [
            f"{f[k]} {label}"
            for k, label in (
                ("rows_dropped", "rows dropped"),
                ("values_clipped", "values clipped"),
                ("coils_split", "coils split"),
            )
            if f[k]
        ]
        what = ", ".join(done) if done else "nothing changed"
        out.append(f"  {kind:19s} {f['count']:8d}  policy {f['policy']:10s} {what}")
        for ex in f["first"][:3]:
            out.append(f"      {ex['file']} row {ex['row']} column {ex['column']}: {ex['value']}")
    for t in report.get("too_many_fixes", []):
        out.append(f"  STOP: {t['message']}")
    outside = {k: v for k, v in report["flatness_outside_range"].items() if v}
    if outside:
        out.append(
            f"  flatness outside the stand's plausible ranges (kept, counted): {outside} "
            "(stand.zones.<zone>.low / high: on stand=paper the paper's Table 1, its data, not "
            "limits; its flatness_4 <= 0.5 I is that of a mill aiming at tight edges)"
        )
    out.extend(off_strip_lines(report.get("off_strip") or {}, report["rows_read"]))
    out.extend(column_lines(report.get("columns") or {}))
    for w in report.get("warnings", []):
        out.append(f"  warning: {w}")
    return out


def off_strip_lines(off_strip: Mapping[str, Mapping[str, int]], rows: int) -> list[str]:
    """The measuring roll's zones the strip left uncovered: how often, and the values given
    there that were not read."""
    off = {z: c for z, c in off_strip.items() if c["samples"]}
    if not off:
        return []
    share = ", ".join(f"{z} {c['samples'] / max(rows, 1):.0%}" for z, c in off.items())
    out = [f"  zones off the strip (no flatness there, masked; share of the rows): {share}"]
    given = {z: c["values_not_read"] for z, c in off.items() if c["values_not_read"]}
    if given:
        out.append(
            f"  values logged at zones off the strip, not read as flatness: {given} (the "
            "shapemeter's output beyond the strip's edge; the strip width says which)"
        )
    return out


def column_lines(columns: Mapping[str, Any]) -> list[str]:
    """What of the file's columns the run reads, leaves unread and reads but does not use."""
    if not columns:
        return []
    optional = [n for n in columns["read"] if is_optional(n)]
    out = [
        f"  columns: {len(columns['read'])} signals read"
        + (f", the optional {', '.join(optional)} among them" if optional else "")
    ]
    if columns["not_read"]:
        out.append(
            f"  the file's columns not read: {', '.join(columns['not_read'])} (no signal of "
            "the stand is mapped to them; map one with data.columns.<signal>=<column>)"
        )
    if columns["not_used"]:
        out.append(
            f"  in the file but not observed by mdp={columns['not_used_by']}: "
            f"{', '.join(columns['not_used'])} (mdp=markov and mdp=history observe them)"
        )
    return out
