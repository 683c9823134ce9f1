"""Validation of a per-step log, streamed, with one policy per kind of finding.

Kinds of finding, what they mean and the policies each accepts (``error`` is the default
for all; ``data.validation.policy.<kind>`` chooses another):

* ``non_numeric``: a signal holds text that is not a number. error, drop_rows
* ``nan``: a signal or the coil id is missing, NaN or Inf. error, drop_rows
* ``out_of_bounds``: an actuator outside its schema bounds, or a flatness beyond
  +-``flatness_limit`` I (a sensor fault). error, drop_rows, clip
* ``duplicate_time``: the timestamp equals the previous one of the coil. error, drop_rows
* ``non_monotonic_time``: the timestamp is before an earlier one of the coil.
  error, drop_rows, split_coil
* ``gap``: more than ``max_gap_periods`` sample periods after the previous sample of the
  coil. error, split_coil
* ``stuck_sensor``: a flatness signal constant for ``stuck_window`` samples or more.
  error, drop_rows
* ``short_coil``: the coil (or a piece of it after a split or dropped rows) has fewer
  than ``min_coil_length`` samples. error, drop_rows
* ``interleaved_coil``: the coil id appeared before, separated by other coils. error
  (sort the file)

Rows are counted from 0 in each file, the header not included (in a CSV file, row ``r``
is on line ``r + 2``). ``drop_rows`` removes the flagged rows (no transition crosses a
removed row), ``clip`` moves the value to the bound, ``split_coil`` starts a new coil
piece at the row. Every row dropped, value clipped or coil split is counted in the
:class:`Report`; nothing is altered silently. The Table 1 flatness ranges describe the
paper's data, not a physical limit, so flatness outside them is only counted
(``flatness_outside_table1``).

The :class:`Cleaner` consumes chunks in file order and emits whole coils, carrying the
last, possibly incomplete coil of a chunk over to the next, so memory stays bounded by the
chunk size whatever the length of the file.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from flatness import schema
from flatness.data.historian import TIME, RawChunk
from flatness.params import Params
from flatness.schema import ConfigError

POLICIES: dict[str, tuple[str, ...]] = {
    "non_numeric": ("error", "drop_rows"),
    "nan": ("error", "drop_rows"),
    "out_of_bounds": ("error", "drop_rows", "clip"),
    "duplicate_time": ("error", "drop_rows"),
    "non_monotonic_time": ("error", "drop_rows", "split_coil"),
    "gap": ("error", "split_coil"),
    "stuck_sensor": ("error", "drop_rows"),
    "short_coil": ("error", "drop_rows"),
    "interleaved_coil": ("error",),
}
DESCRIPTION = {
    "non_numeric": "text that is not a number",
    "nan": "missing, NaN or Inf value(s)",
    "out_of_bounds": "value(s) outside the schema bounds",
    "duplicate_time": "duplicated timestamp(s)",
    "non_monotonic_time": "timestamp(s) going back in time",
    "gap": "gap(s) longer than max_gap_periods sample periods",
    "stuck_sensor": "stuck sensor run(s)",
    "short_coil": "coil piece(s) shorter than min_coil_length",
    "interleaved_coil": "coil(s) whose rows are not contiguous",
}


def _default_policy() -> dict[str, str]:
    return {kind: "error" for kind in POLICIES}


@dataclass
class ValidationParams(Params):
    """``data.validation``: thresholds of the checks and a policy per finding kind."""

    max_gap_periods: float = 3.0  # a step longer than this many sample periods is a gap
    min_coil_length: int = 20  # [samples] shorter coil pieces are findings
    stuck_window: int = 50  # [samples] a flatness constant this long is a stuck sensor
    stuck_signals: list[str] = field(default_factory=lambda: list(schema.FLATNESS_NAMES))
    flatness_limit: float = 60.0  # [I] |flatness| beyond this is a sensor fault
    sample_period_s: float | None = None  # None: the median step of the first coils
    max_examples: int = 5  # offending rows shown per finding kind
    policy: dict[str, str] = field(default_factory=_default_policy)

    def check_values(self, key: str) -> None:
        self.require_positive(key, "max_gap_periods", "flatness_limit", "max_examples")
        for name in ("min_coil_length", "stuck_window"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 2:
                raise self.error(key, name, "must be an integer >= 2")
        if self.sample_period_s is not None and not self.sample_period_s > 0:
            raise self.error(key, "sample_period_s", "must be > 0 or null (inferred)")
        for name in self.stuck_signals:
            if name not in schema.SIGNALS:
                raise self.error(key, "stuck_signals", f"names unknown signal {name!r}")
        for kind, policy in self.policy.items():
            if kind not in POLICIES:
                raise ConfigError(
                    f"{key}.policy.{kind}: unknown finding kind; kinds: {list(POLICIES)}"
                )
            if policy not in POLICIES[kind]:
                raise ConfigError(
                    f"{key}.policy.{kind} must be one of {POLICIES[kind]}, got {policy!r}"
                )

    def policy_of(self, kind: str) -> str:
        return self.policy.get(kind, "error")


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
        }


@dataclass
class Report:
    """What validation found and did; printed, and saved as JSON beside the dataset."""

    files: list[str]
    findings: dict[str, Finding]
    rows_read: int = 0
    rows_kept: int = 0
    coils: int = 0
    coil_pieces: int = 0
    sample_period_s: float | None = None
    flatness_outside_table1: dict[str, int] = field(
        default_factory=lambda: {n: 0 for n in schema.FLATNESS_NAMES}
    )

    @property
    def fatal(self) -> list[Finding]:
        return [f for f in self.findings.values() if f.count and f.policy == "error"]

    def to_dict(self) -> dict[str, Any]:
        return {
            "status": "error" if self.fatal else "ok",
            "files": self.files,
            "rows_read": self.rows_read,
            "rows_kept": self.rows_kept,
            "rows_dropped": self.rows_read - self.rows_kept,
            "coils": self.coils,
            "coil_pieces": self.coil_pieces,
            "sample_period_s": self.sample_period_s,
            "findings": {k: f.to_dict() for k, f in self.findings.items()},
            "flatness_outside_table1": self.flatness_outside_table1,
        }

    def lines(self) -> list[str]:
        return report_lines(self.to_dict())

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
        tail = f" Full report: {report_path}" if report_path else ""
        return "the data failed validation:\n  " + "\n  ".join(parts) + tail


HINTS = {"interleaved_coil": "sort the export by coil id and time, then run again"}


def report_lines(report: Mapping[str, Any]) -> list[str]:
    """The report (:meth:`Report.to_dict` form) as lines for the terminal."""
    out = [
        f"validation: {report['rows_read']} rows read from {len(report['files'])} file(s), "
        f"{report['rows_kept']} kept, {report['coils']} coils in {report['coil_pieces']} "
        f"pieces, sample period {report['sample_period_s']:.6g} s"
    ]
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
    outside = {k: v for k, v in report["flatness_outside_table1"].items() if v}
    if outside:
        out.append(f"  flatness outside the Table 1 ranges (kept, counted): {outside}")
    return out


@dataclass
class CleanBatch:
    """Whole coils after validation: the kept rows, in file order, with coil pieces."""

    coil: np.ndarray  # original coil ids
    piece: np.ndarray  # global index of the coil piece (episode) of each row
    step: np.ndarray  # sample index within the coil
    time: np.ndarray  # [s]
    values: dict[str, np.ndarray]  # schema name -> float64 values, schema units

    def __len__(self) -> int:
        return len(self.piece)


def _concat(a: dict[str, np.ndarray] | None, b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    if a is None:
        return b
    return {k: np.concatenate((a[k], b[k])) for k in b}


def _take(cols: dict[str, np.ndarray], index: np.ndarray | slice) -> dict[str, np.ndarray]:
    if isinstance(index, np.ndarray) and index.dtype == bool and index.all():
        return cols  # nothing removed: no copy
    return {k: v[index] for k, v in cols.items()}


class Cleaner:
    """Streams :class:`RawChunk` s through the checks; yields :class:`CleanBatch` es.

    Args:
        params: thresholds and policies.
        bounds: signal bounds ``{name: (low, high)}``.
        files: the file names, for the report's row references.
        file_columns: schema name -> the file's column name, for the report.
        need_values: False to emit only coils, pieces and steps (a counting pass).
    """

    def __init__(
        self,
        params: ValidationParams,
        bounds: Mapping[str, tuple[float, float]],
        files: list[Path],
        file_columns: Mapping[str, str],
        need_values: bool = True,
    ) -> None:
        self.need_values = need_values
        self.p = params
        self.bounds = bounds
        self.file_names = [str(f) for f in files]
        self.colname = dict(file_columns)
        self.report = Report(
            files=self.file_names,
            findings={k: Finding(k, params.policy_of(k)) for k in POLICIES},
            sample_period_s=params.sample_period_s,
        )
        self.period = params.sample_period_s
        self._carry: dict[str, np.ndarray] | None = None
        self._prev_dropped = False
        self._done_coils: set = set()
        self._pieces = 0
        self._last_coil: Any = None

    # ------------------------------------------------------------------ findings
    def _flag(
        self,
        kind: str,
        mask: np.ndarray,
        cols: dict[str, np.ndarray],
        column: str,
        values: np.ndarray | None = None,
        count: int | None = None,
        drops: bool = False,
    ) -> None:
        """Count a finding at the rows of ``mask``; keep the first few as examples."""
        n = int(mask.sum()) if count is None else count
        if not n:
            return
        f = self.report.findings[kind]
        f.count += n
        if drops and f.policy == "drop_rows":
            f.rows_dropped += int(mask.sum())
        room = self.p.max_examples - len(f.examples)
        if room > 0:
            idx = np.flatnonzero(mask)[:room]
            shown = values if values is not None else cols.get(column)
            for i in idx:
                value = shown[i] if shown is not None else None
                if isinstance(value, float | np.floating):
                    value = float(value) if np.isfinite(value) else str(float(value))
                elif isinstance(value, np.generic):
                    value = value.item()
                file = self.file_names[int(cols["_file"][i])]
                f.examples.append(
                    {
                        "file": file,
                        "row": int(cols["_row"][i]),
                        # the line in a text file: the header is line 1
                        "line": int(cols["_row"][i]) + 2 if not file.endswith(".parquet") else None,
                        "column": self.colname.get(column, column),
                        "value": value
                        if value is None or isinstance(value, int | float)
                        else str(value),
                    }
                )

    # ----------------------------------------------------------------- row level
    def _row_level(self, raw: RawChunk) -> dict[str, np.ndarray]:
        cols: dict[str, np.ndarray] = {"_coil": raw.coil, "_file": raw.file, "_row": raw.row}
        cols.update(raw.numeric)
        n = len(raw)
        drop = np.zeros(n, dtype=bool)
        # non-numeric text
        for name, bad in raw.bad_text.items():
            if bad.any():
                text = raw.text.get(name)
                self._flag("non_numeric", bad, cols, name, values=text, drops=True)
                f = self.report.findings["non_numeric"]
                if not f.hint and text is not None:
                    sample = pd.Series(text[bad][:20]).astype(str)
                    if sample.str.fullmatch(r"\s*-?\d+,\d*\s*").any():
                        f.hint = (
                            "Values like '1,5' look like a decimal comma: set data.csv_decimal "
                            """to ',' (on the command line: "data.csv_decimal=','")."""
                        )
                drop |= bad  # error or drop_rows; after an error, go on as if dropped
        # missing / NaN / Inf
        coil_missing = pd.isna(raw.coil)
        self._flag("nan", coil_missing & ~drop, cols, "coil_id", values=raw.coil, drops=True)
        drop |= coil_missing
        for name, v in raw.numeric.items():
            bad = ~np.isfinite(v) & ~drop
            if bad.any():
                self._flag("nan", bad, cols, name, drops=True)
                drop |= bad
        # bounds
        clip = self.p.policy_of("out_of_bounds") == "clip"
        for name, v in raw.numeric.items():
            base = (
                name[: -len(schema.ACTUAL_SUFFIX)] if name.endswith(schema.ACTUAL_SUFFIX) else name
            )
            if base in schema.ACTION_NAMES:
                lo, hi = self.bounds[base]
                tol = 1e-6 * (hi - lo)  # float32 rounding of a value at its bound
                lo, hi = lo - tol, hi + tol
            elif base in schema.FLATNESS_NAMES:
                lo, hi = -self.p.flatness_limit, self.p.flatness_limit
                tlo, thi = self.bounds[base]
                self.report.flatness_outside_table1[base] += int(
                    ((v < tlo) | (v > thi))[~drop].sum()
                )
            else:
                continue
            bad = ((v < lo) | (v > hi)) & ~drop
            if bad.any():
                f = self.report.findings["out_of_bounds"]
                self._flag("out_of_bounds", bad, cols, name, drops=True)
                if not f.hint and base in schema.ACTION_NAMES:
                    f.hint = unit_hint(base, v[bad], self.bounds[base])
                if clip:
                    cols[name] = np.clip(v, lo, hi)
                    f.values_clipped += int(bad.sum())
                elif f.policy == "drop_rows":
                    drop |= bad
                # error: keep the rows, so that the checks below still see them
        # holes: a kept row right after a dropped one starts a new piece
        prev_dropped = np.concatenate(([self._prev_dropped], drop[:-1]))
        self._prev_dropped = bool(drop[-1]) if n else self._prev_dropped
        cols["_hole"] = prev_dropped
        return _take(cols, ~drop)

    # ---------------------------------------------------------------- coil level
    def feed(self, raw: RawChunk) -> Iterator[CleanBatch]:
        self.report.rows_read += len(raw)
        cols = _concat(self._carry, self._row_level(raw))
        if not len(cols["_row"]):
            self._carry = cols
            return
        codes, _ = pd.factorize(cols["_coil"])
        differs = codes != codes[-1]
        last_start = len(codes) - int(np.argmax(differs[::-1])) if differs.any() else 0
        self._carry = _take(cols, slice(last_start, None))
        if last_start:
            yield from self._coil_level(_take(cols, slice(0, last_start)))

    def finish(self) -> Iterator[CleanBatch]:
        if self._carry is not None and len(self._carry["_row"]):
            yield from self._coil_level(self._carry)
        self._carry = None

    def run(self, chunks: Iterable[RawChunk]) -> Iterator[CleanBatch]:
        for raw in chunks:
            yield from self.feed(raw)
        yield from self.finish()

    def _coil_level(self, cols: dict[str, np.ndarray]) -> Iterator[CleanBatch]:
        p = self.p
        n = len(cols["_row"])
        codes, uniques = pd.factorize(cols["_coil"])
        new_coil = np.ones(n, dtype=bool)
        new_coil[1:] = codes[1:] != codes[:-1]
        # interleaving: a coil id seen in an earlier block
        block_codes = codes[new_coil]
        seen_before = np.array([u in self._done_coils for u in uniques[block_codes]], dtype=bool)
        repeated = pd.Series(block_codes).duplicated().to_numpy() | seen_before
        if repeated.any():
            mask = np.zeros(n, dtype=bool)
            mask[np.flatnonzero(new_coil)[repeated]] = True
            self._flag("interleaved_coil", mask, cols, "coil_id", values=cols["_coil"])
        self._done_coils.update(uniques.tolist())
        block = np.cumsum(new_coil) - 1  # block index per row
        t = cols[TIME]
        keep = np.ones(n, dtype=bool)
        brk = cols["_hole"].copy() | new_coil
        # duplicates and time going back
        same = ~new_coil
        prev_t = np.concatenate(([np.nan], t[:-1]))
        dup = same & (t == prev_t)
        self._flag("duplicate_time", dup, cols, TIME, drops=True)
        keep &= ~dup  # error or drop_rows: go on without them
        running_max = pd.Series(np.where(keep, t, -np.inf)).groupby(block).cummax().to_numpy()
        prev_max = np.concatenate(([-np.inf], running_max[:-1]))
        back = same & keep & (t < prev_max)
        self._flag("non_monotonic_time", back, cols, TIME, drops=True)
        if self.p.policy_of("non_monotonic_time") == "split_coil":
            back_split = same & keep & (t < prev_t)
            brk |= back_split
            self.report.findings["non_monotonic_time"].coils_split += int(back_split.sum())
        else:
            keep &= ~back
        # sample period and gaps (between consecutive kept rows of a coil)
        idx = np.flatnonzero(keep)
        dt = np.diff(t[idx])
        contiguous = ~new_coil[idx[1:]] & (np.diff(idx) == 1) & ~cols["_hole"][idx[1:]]
        if self.period is None:
            steps = dt[contiguous & (dt > 0)]
            if not len(steps):
                raise ConfigError(
                    "data.validation.sample_period_s: cannot infer the sample period (no two "
                    "consecutive samples in the first coils); set it"
                )
            self.period = float(np.median(steps))
            self.report.sample_period_s = self.period
        gap = np.zeros(n, dtype=bool)
        gap[idx[1:]] = contiguous & (dt > p.max_gap_periods * self.period)
        self._flag("gap", gap, cols, TIME)
        brk |= gap
        if self.p.policy_of("gap") == "split_coil":
            self.report.findings["gap"].coils_split += int(gap.sum())
        # stuck sensors: runs of one value within a piece of consecutive kept rows
        piece_start = self._piece_starts(keep, brk, new_coil)
        for name in p.stuck_signals:
            if name not in cols:
                continue
            v = cols[name]
            idx = np.flatnonzero(keep)
            if not len(idx):
                break
            vk = v[idx]
            change = np.ones(len(idx), dtype=bool)
            change[1:] = (vk[1:] != vk[:-1]) | piece_start[idx[1:]]
            run = np.cumsum(change) - 1
            lengths = np.bincount(run)
            stuck_runs = lengths >= p.stuck_window
            if stuck_runs.any():
                rows = idx[stuck_runs[run]]
                mask = np.zeros(n, dtype=bool)
                mask[rows] = True
                first = np.zeros(n, dtype=bool)
                first[idx[change & stuck_runs[run]]] = True
                self._flag("stuck_sensor", first, cols, name, count=int(stuck_runs.sum()))
                if self.p.policy_of("stuck_sensor") == "drop_rows":
                    self.report.findings["stuck_sensor"].rows_dropped += int(mask.sum())
                keep &= ~mask
        # pieces and their lengths (dropping whole pieces below leaves the other starts as is)
        piece_start = self._piece_starts(keep, brk, new_coil)
        idx = np.flatnonzero(keep)
        piece_local = np.cumsum(piece_start[idx]) - 1
        if len(idx):
            lengths = np.bincount(piece_local)
            short = lengths < p.min_coil_length
            if short.any():
                first = np.zeros(n, dtype=bool)
                starts = idx[piece_start[idx]]
                first[starts[short]] = True
                self._flag(
                    "short_coil",
                    first,
                    cols,
                    "coil_id",
                    values=cols["_coil"],
                    count=int(short.sum()),
                )
                rows = idx[short[piece_local]]
                if self.p.policy_of("short_coil") == "drop_rows":
                    self.report.findings["short_coil"].rows_dropped += len(rows)
                keep[rows] = False
        # output
        idx = np.flatnonzero(keep)
        if not len(idx):
            return
        starts = piece_start[idx]
        piece = self._pieces + np.cumsum(starts) - 1
        self._pieces += int(starts.sum())
        self.report.coil_pieces = self._pieces
        self.report.coils += int(len(np.unique(codes[idx])))
        self.report.rows_kept += len(idx)
        if "step" in cols:
            step = cols["step"][idx].astype(np.int64)
        else:
            first_t = pd.Series(t).groupby(block).transform("first").to_numpy()
            step = np.rint((t - first_t) / self.period).astype(np.int64)[idx]
        everything = len(idx) == n
        values = {
            k: (v if everything else v[idx])
            for k, v in cols.items()
            if self.need_values and not k.startswith("_") and k not in (TIME, "step")
        }
        yield CleanBatch(
            coil=cols["_coil"] if everything else cols["_coil"][idx],
            piece=piece,
            step=step,
            time=t if everything else t[idx],
            values=values,
        )

    @staticmethod
    def _piece_starts(keep: np.ndarray, brk: np.ndarray, new_coil: np.ndarray) -> np.ndarray:
        """Per row: does a new piece start here (given the rows kept so far)?"""
        n = len(keep)
        starts = np.zeros(n, dtype=bool)
        idx = np.flatnonzero(keep)
        if not len(idx):
            return starts
        s = brk[idx].copy()
        s[0] = True
        gap_in_rows = np.diff(idx) > 1  # a removed row in between
        coil_change = np.zeros(len(idx) - 1, dtype=bool)
        if len(idx) > 1:
            # the coil changes between consecutive kept rows if any new_coil lies between
            cum = np.cumsum(new_coil)
            coil_change = cum[idx[1:]] != cum[idx[:-1]]
        s[1:] |= gap_in_rows | coil_change
        starts[idx] = s
        return starts


def unit_hint(name: str, values: np.ndarray, bounds: tuple[float, float]) -> str:
    """Suggest a unit factor when the offending values look like another unit."""
    lo, hi = bounds
    med = float(np.median(np.abs(values))) if len(values) else 0.0
    if med <= 0 or not np.isfinite(med):
        return ""
    factor = 10 ** round(np.log10((lo + hi) / 2 / med)) if (lo + hi) > 0 else 0
    if factor and factor != 1 and lo <= med * factor <= hi:
        return f"{name} looks like it is in another unit: try data.units.{name}={factor:g}."
    return ""
