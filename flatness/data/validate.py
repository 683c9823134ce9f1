"""Validation of a per-step log, streamed, with one policy per kind of finding.

Kinds of finding, what they mean and the policies each accepts (``error`` is the default
for all; ``data.validation.policy.<kind>`` chooses another):

* ``non_numeric``: a signal holds text that is not a number. error, drop_rows
* ``nan``: a signal or the coil id is missing, NaN or Inf. error, drop_rows
* ``out_of_bounds``: an actuator outside its schema bounds, or a flatness beyond
  +-``flatness_limit`` I (a sensor fault). error, drop_rows, clip
* ``duplicate_time``: the timestamp equals the previous one of the coil (often an exact copy
  of the previous row, an export artefact). error, drop_rows; a dropped duplicate does not
  split the coil: the samples before and after it are consecutive.
* ``non_monotonic_time``: the timestamp is before an earlier one of the coil.
  error, drop_rows, split_coil
* ``gap``: more than ``max_gap_periods`` sample periods after the previous sample of the
  coil. error, split_coil
* ``sample_period``: the median step of a coil's rows in one file differs from the
  dataset's sample period by more than ``sample_period_tolerance`` (a file logged at another
  rate); the MDP assumes one period. error, drop_rows (those rows; the coil splits there)
* ``stuck_sensor``: a flatness signal constant for ``stuck_window`` samples or more.
  error, drop_rows
* ``short_coil``: the coil (or a piece of it after a split or dropped rows) has fewer
  than ``min_coil_length`` samples. error, drop_rows
* ``interleaved_coil``: the coil id appeared before, separated by other coils. error
  (sort the file)

Rows are counted from 0 in each file, the header not included (in a CSV file, row ``r``
is on line ``r + 2``). ``drop_rows`` removes the flagged rows (no transition crosses a
removed row, except a duplicated timestamp), ``clip`` moves the value to the bound,
``split_coil`` starts a new coil piece at the row. Every row dropped, value clipped or coil
split is counted in the :class:`Report`; nothing is altered silently. A fix (``drop_rows``
or ``clip`` of ``non_numeric``, ``nan`` or ``out_of_bounds``) that would touch more than
``max_fix_fraction`` of a signal's values in a file stops the run instead: that many is a
unit, column or format error, not a few bad samples. The Table 1 flatness ranges describe
the paper's data, not a physical limit, so flatness outside them is only counted
(``flatness_outside_table1``).

The :class:`Cleaner` consumes chunks in file order and emits whole coils, carrying the
last, possibly incomplete coil of a chunk over to the next, so memory stays bounded by the
chunk size whatever the length of the file.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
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
    "sample_period": ("error", "drop_rows"),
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
    "sample_period": "coil(s) (or a coil's rows in one file) logged at another sample period",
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
    sample_period_tolerance: float = 0.05  # a coil whose median step is off by more is found
    max_fix_fraction: float = 0.05  # a fix touching more of a signal's values in a file stops
    max_examples: int = 5  # offending rows shown per finding kind
    policy: dict[str, str] = field(default_factory=_default_policy)

    def check_values(self, key: str) -> None:
        self.require_positive(key, "max_gap_periods", "flatness_limit", "max_examples")
        if not 0 < self.sample_period_tolerance < 1:
            raise self.error(key, "sample_period_tolerance", "must be in (0, 1) (a share)")
        if not 0 <= self.max_fix_fraction <= 1:
            raise self.error(key, "max_fix_fraction", "must be in [0, 1] (1: no limit)")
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
            **({"hint": self.hint} if self.hint else {}),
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
    sample_period_from: str = ""
    file_sample_periods_s: dict[str, float] = field(default_factory=dict)
    flatness_outside_table1: dict[str, int] = field(
        default_factory=lambda: {n: 0 for n in schema.FLATNESS_NAMES}
    )
    # fixes above data.validation.max_fix_fraction: each stops the run
    too_many_fixes: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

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
            "flatness_outside_table1": self.flatness_outside_table1,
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
    """The report (:meth:`Report.to_dict` form) as lines for the terminal; ``cached``: the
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
    outside = {k: v for k, v in report["flatness_outside_table1"].items() if v}
    if outside:
        out.append(
            f"  flatness outside the Table 1 ranges (kept, counted): {outside} (the paper's data, "
            "not limits; its flatness_4 <= 0.5 I is that of a mill aiming at tight edges)"
        )
    for w in report.get("warnings", []):
        out.append(f"  warning: {w}")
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
    return {k: _cat(a[k], b[k]) for k in b}


def _cat(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Concatenate; columns whose kind differs between files (a time column as text in a
    CSV file, as datetimes in a Parquet file) become object arrays of what was shown."""
    if x.dtype.kind != y.dtype.kind and "M" in (x.dtype.kind, y.dtype.kind):
        x, y = _as_object(x), _as_object(y)
    return np.concatenate((x, y))


def _as_object(a: np.ndarray) -> np.ndarray:
    if a.dtype.kind == "M":
        whole_ms = (a.astype("datetime64[ns]").astype(np.int64) % 1_000_000 == 0).all()
        return np.datetime_as_string(a, unit="ms" if whole_ms else "auto").astype(object)
    return a.astype(object)


def _iso(value: np.datetime64) -> str:
    """ISO 8601 with at least seconds and milliseconds (more digits where they are)."""
    if np.isnat(value):
        return "NaT"
    ns = int(value.astype("datetime64[ns]").astype(np.int64))
    return str(np.datetime_as_string(value, unit="ms" if ns % 1_000_000 == 0 else "auto"))


def _shown(value: Any) -> Any:
    """A value as the report shows it: a number, None, or text (a timestamp as written)."""
    if isinstance(value, np.datetime64):
        return _iso(value)
    if isinstance(value, pd.Timestamp):
        return value.isoformat()
    if isinstance(value, np.float32 | np.float16):  # its shortest repr, not float64 noise
        return float(str(value)) if np.isfinite(value) else str(float(value))
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else str(float(value))
    if isinstance(value, np.generic):
        value = value.item()
    return value if value is None or isinstance(value, int | float) else str(value)


def format_time(seconds: float, is_datetime: bool) -> str:
    """A time in seconds as the report shows it: ISO 8601 (UTC) for a datetime column."""
    if not np.isfinite(seconds):
        return str(seconds)
    if is_datetime:
        return _iso(np.datetime64(int(round(seconds * 1e3)), "ms"))
    return f"{seconds:.6g} s"


def _take(cols: dict[str, np.ndarray], index: np.ndarray | slice) -> dict[str, np.ndarray]:
    if isinstance(index, np.ndarray) and index.dtype == bool and index.all():
        return cols  # nothing removed: no copy
    return {k: v[index] for k, v in cols.items()}


SAMPLE = 10_000  # first values of each actuator kept to suggest a unit factor


class Cleaner:
    """Streams :class:`RawChunk` s through the checks; yields :class:`CleanBatch` es.

    Args:
        params: thresholds and policies.
        bounds: signal bounds ``{name: (low, high)}``.
        files: the files (or the names the report gives them), for its row references.
        file_columns: schema name -> the file's column name, for the report.
        need_values: False to emit only coils, pieces and steps (a counting pass).
        units: ``data.units`` (the factors the values were read with), for the hints.
    """

    def __init__(
        self,
        params: ValidationParams,
        bounds: Mapping[str, tuple[float, float]],
        files: Sequence[Path | str],
        file_columns: Mapping[str, str],
        need_values: bool = True,
        units: Mapping[str, float] | None = None,
    ) -> None:
        self.need_values = need_values
        self.p = params
        self.bounds = bounds
        self.units = dict(units or {})
        self.file_names = [str(f) for f in files]
        self.colname = dict(file_columns)
        self.report = Report(
            files=self.file_names,
            findings={k: Finding(k, params.policy_of(k)) for k in POLICIES},
            sample_period_s=params.sample_period_s,
            sample_period_from="data.validation.sample_period_s"
            if params.sample_period_s is not None
            else "",
        )
        self.period = params.sample_period_s
        self._carry: dict[str, np.ndarray] | None = None
        self._prev_dropped = False
        self._done_coils: set = set()
        self._pieces = 0
        self._last_coil: Any = None
        nf = len(self.file_names)
        self._file_rows = np.zeros(nf, dtype=np.int64)
        self._file_tmin = np.full(nf, np.inf)
        self._file_tmax = np.full(nf, -np.inf)
        self._file_datetime = np.zeros(nf, dtype=bool)
        self._file_decimal: dict[int, str | None] = {}
        self._fixes: dict[tuple[str, str, int], int] = {}  # (kind, signal, file) -> values
        self._range: dict[str, list[float]] = {}  # signal -> [min, max] of the finite values
        self._sample: dict[str, list[np.ndarray]] = {}  # actuator -> first finite values
        self._coil_periods: list[tuple[int, float, int]] = []  # (file, median step, rows)
        self._exact_copies = 0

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
            if values is not None:
                shown = values
            elif column == TIME and "_time_raw" in cols:
                shown = cols["_time_raw"]  # the timestamp as the file wrote it
            else:
                shown = cols.get(column)
            for i in idx:
                file = self.file_names[int(cols["_file"][i])]
                f.examples.append(
                    {
                        "file": file,
                        "row": int(cols["_row"][i]),
                        # the line in a text file: the header is line 1
                        "line": int(cols["_row"][i]) + 2 if not file.endswith(".parquet") else None,
                        "column": self.colname.get(column, column),
                        "value": _shown(shown[i]) if shown is not None else None,
                    }
                )

    def _count_fix(self, kind: str, name: str, file: int, mask: np.ndarray) -> None:
        n = int(mask.sum())
        if n:
            key = (kind, name, file)
            self._fixes[key] = self._fixes.get(key, 0) + n

    # ----------------------------------------------------------------- row level
    def _row_level(self, raw: RawChunk) -> dict[str, np.ndarray]:
        cols: dict[str, np.ndarray] = {"_coil": raw.coil, "_file": raw.file, "_row": raw.row}
        cols.update(raw.numeric)
        if raw.time_raw is not None:
            cols["_time_raw"] = raw.time_raw
        n = len(raw)
        fi = int(raw.file[0]) if n else 0  # a chunk lies in one file
        self._file_rows[fi] += n
        self._file_datetime[fi] = raw.time_is_datetime
        self._file_decimal[fi] = raw.decimal
        t = raw.numeric.get(TIME)
        if t is not None and n and np.isfinite(t).any():
            self._file_tmin[fi] = min(self._file_tmin[fi], float(np.nanmin(t)))
            self._file_tmax[fi] = max(self._file_tmax[fi], float(np.nanmax(t)))
        drop = np.zeros(n, dtype=bool)
        # non-numeric text
        for name, bad in raw.bad_text.items():
            if bad.any():
                text = raw.text.get(name)
                self._flag("non_numeric", bad, cols, name, values=text, drops=True)
                self._count_fix("non_numeric", name, fi, bad)
                f = self.report.findings["non_numeric"]
                # a decimal-comma hint only where the file was read with a decimal point
                if not f.hint and text is not None and raw.decimal == ".":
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
        self._count_fix("nan", "coil_id", fi, coil_missing & ~drop)
        drop |= coil_missing
        for name, v in raw.numeric.items():
            bad = ~np.isfinite(v) & ~drop
            if bad.any():
                self._flag("nan", bad, cols, name, drops=True)
                self._count_fix("nan", name, fi, bad)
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
            else:
                continue
            self._observe(name, v[~drop])
            bad = ((v < lo) | (v > hi)) & ~drop
            if bad.any():
                f = self.report.findings["out_of_bounds"]
                self._flag("out_of_bounds", bad, cols, name, drops=True)
                self._count_fix("out_of_bounds", name, fi, bad)
                if not f.hint and base in schema.ACTION_NAMES:
                    f.hint = unit_hint(base, v[bad], self.bounds[base], self.units.get(base, 1))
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

    def _observe(self, name: str, v: np.ndarray) -> None:
        """The range of a signal's finite values, and its first values (for a unit hint)."""
        v = v[np.isfinite(v)]
        if not len(v):
            return
        r = self._range.setdefault(name, [np.inf, -np.inf])
        r[0], r[1] = min(r[0], float(v.min())), max(r[1], float(v.max()))
        sample = self._sample.setdefault(name, [])
        have = sum(len(a) for a in sample)
        if have < SAMPLE:
            sample.append(v[: SAMPLE - have].astype(np.float64))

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
        self._summarise()

    def run(self, chunks: Iterable[RawChunk]) -> Iterator[CleanBatch]:
        for raw in chunks:
            yield from self.feed(raw)
        yield from self.finish()

    def _coil_level(self, cols: dict[str, np.ndarray]) -> Iterator[CleanBatch]:
        """The checks that need whole coils, in order; yields the kept rows as one batch.

        ``keep`` (the rows kept so far) and ``brk`` (the rows that start a new piece) are
        updated in place by each check.
        """
        n = len(cols["_row"])
        codes, uniques = pd.factorize(cols["_coil"])
        new_coil = np.ones(n, dtype=bool)
        new_coil[1:] = codes[1:] != codes[:-1]
        block_codes = codes[new_coil]
        self._check_interleaving(cols, block_codes, uniques, new_coil)
        block = np.cumsum(new_coil) - 1  # block index per row
        t = cols[TIME]
        keep = np.ones(n, dtype=bool)
        brk = cols["_hole"].copy() | new_coil
        soft = self._check_time_order(cols, t, block, new_coil, keep, brk)
        self._check_sample_period(cols, t, block, new_coil, keep, soft, len(block_codes))
        self._check_gaps(cols, t, new_coil, keep, soft, brk)
        self._check_stuck_sensors(cols, new_coil, keep, soft, brk)
        piece_start = self._check_short_pieces(cols, new_coil, keep, soft, brk)
        batch = self._kept_batch(cols, t, block, codes, keep, piece_start)
        if batch is not None:
            yield batch

    def _check_interleaving(
        self,
        cols: dict[str, np.ndarray],
        block_codes: np.ndarray,
        uniques: Any,
        new_coil: np.ndarray,
    ) -> None:
        """``interleaved_coil``: a coil id seen in an earlier block (of this call or before)."""
        seen_before = np.array([u in self._done_coils for u in uniques[block_codes]], dtype=bool)
        repeated = pd.Series(block_codes).duplicated().to_numpy() | seen_before
        if repeated.any():
            mask = np.zeros(len(new_coil), dtype=bool)
            mask[np.flatnonzero(new_coil)[repeated]] = True
            self._flag("interleaved_coil", mask, cols, "coil_id", values=cols["_coil"])
        self._done_coils.update(uniques.tolist())

    def _check_time_order(
        self,
        cols: dict[str, np.ndarray],
        t: np.ndarray,
        block: np.ndarray,
        new_coil: np.ndarray,
        keep: np.ndarray,
        brk: np.ndarray,
    ) -> np.ndarray:
        """``duplicate_time`` and ``non_monotonic_time``; returns the duplicates: removed
        rows that leave their neighbours consecutive (a duplicate's timestamp is the
        previous sample's, so the samples before and after it are one step apart)."""
        same = ~new_coil
        prev_t = np.concatenate(([np.nan], t[:-1]))
        dup = same & (t == prev_t)
        self._flag("duplicate_time", dup, cols, TIME, drops=True)
        self._exact_copies += _exact_copies(cols, dup)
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
        return dup

    def _check_sample_period(
        self,
        cols: dict[str, np.ndarray],
        t: np.ndarray,
        block: np.ndarray,
        new_coil: np.ndarray,
        keep: np.ndarray,
        soft: np.ndarray,
        n_coils: int,
    ) -> None:
        """``sample_period`` between consecutive kept rows of a coil; infers the dataset's
        period from the first ``n_coils`` coils if it is not known yet."""
        idx, dt, contiguous = self._steps(t, keep, soft, new_coil, cols["_hole"])
        if self.period is None:
            self._infer_period(dt[contiguous & (dt > 0)], n_coils, cols["_file"][0])
        self._check_period(cols, keep, block, new_coil, idx, dt, contiguous)

    def _check_gaps(
        self,
        cols: dict[str, np.ndarray],
        t: np.ndarray,
        new_coil: np.ndarray,
        keep: np.ndarray,
        soft: np.ndarray,
        brk: np.ndarray,
    ) -> None:
        """``gap``: more than ``max_gap_periods`` periods after the previous kept sample."""
        idx, dt, contiguous = self._steps(t, keep, soft, new_coil, cols["_hole"])
        gap = np.zeros(len(keep), dtype=bool)
        gap[idx[1:]] = contiguous & (dt > self.p.max_gap_periods * self.period)
        self._flag("gap", gap, cols, TIME)
        brk |= gap
        if self.p.policy_of("gap") == "split_coil":
            self.report.findings["gap"].coils_split += int(gap.sum())

    def _check_stuck_sensors(
        self,
        cols: dict[str, np.ndarray],
        new_coil: np.ndarray,
        keep: np.ndarray,
        soft: np.ndarray,
        brk: np.ndarray,
    ) -> None:
        """``stuck_sensor``: runs of one value within a piece of consecutive kept rows."""
        p = self.p
        n = len(keep)
        piece_start = self._piece_starts(keep, brk, new_coil, soft)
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

    def _check_short_pieces(
        self,
        cols: dict[str, np.ndarray],
        new_coil: np.ndarray,
        keep: np.ndarray,
        soft: np.ndarray,
        brk: np.ndarray,
    ) -> np.ndarray:
        """``short_coil``: pieces of fewer than ``min_coil_length`` kept rows. Returns where
        the pieces start (dropping whole pieces leaves the other starts as is)."""
        n = len(keep)
        piece_start = self._piece_starts(keep, brk, new_coil, soft)
        idx = np.flatnonzero(keep)
        piece_local = np.cumsum(piece_start[idx]) - 1
        if len(idx):
            lengths = np.bincount(piece_local)
            short = lengths < self.p.min_coil_length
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
        return piece_start

    def _kept_batch(
        self,
        cols: dict[str, np.ndarray],
        t: np.ndarray,
        block: np.ndarray,
        codes: np.ndarray,
        keep: np.ndarray,
        piece_start: np.ndarray,
    ) -> CleanBatch | None:
        """The kept rows as a batch, numbered into pieces, counted in the report; None if
        no row is kept."""
        n = len(keep)
        idx = np.flatnonzero(keep)
        if not len(idx):
            return None
        starts = piece_start[idx]
        piece = self._pieces + np.cumsum(starts) - 1
        self._pieces += int(starts.sum())
        self.report.coil_pieces = self._pieces
        self.report.coils += int(len(np.unique(codes[idx])))
        self.report.rows_kept += len(idx)
        self._count_outside_table1(cols, idx)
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
        return CleanBatch(
            coil=cols["_coil"] if everything else cols["_coil"][idx],
            piece=piece,
            step=step,
            time=t if everything else t[idx],
            values=values,
        )

    def _infer_period(self, steps: np.ndarray, n_coils: int, file: int) -> None:
        """The dataset's sample period: the median step of the first coils (``steps``)."""
        if not len(steps):
            raise ConfigError(
                "data.validation.sample_period_s: cannot infer the sample period (no two "
                "consecutive samples in the first coils); set it"
            )
        self.period = float(np.median(steps))
        self.report.sample_period_s = self.period
        self.report.sample_period_from = (
            f"the median step of the first {n_coils} coil(s), in {self.file_names[int(file)]}"
        )

    def _count_outside_table1(self, cols: dict[str, np.ndarray], idx: np.ndarray) -> None:
        """Count the kept rows (``idx``, after every fix) whose flatness is outside Table 1."""
        for name in schema.FLATNESS_NAMES:
            if name in cols:
                tlo, thi = self.bounds[name]
                v = cols[name][idx]
                self.report.flatness_outside_table1[name] += int(((v < tlo) | (v > thi)).sum())

    @staticmethod
    def _steps(
        t: np.ndarray, keep: np.ndarray, soft: np.ndarray, new_coil: np.ndarray, hole: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kept rows, the time step to each from the previous kept row, and whether the
        two are consecutive samples of one coil (no row removed in between but duplicates)."""
        idx = np.flatnonzero(keep)
        dt = np.diff(t[idx])
        contiguous = ~new_coil[idx[1:]] & ~_removed_between(~keep & ~soft, idx) & ~hole[idx[1:]]
        return idx, dt, contiguous

    def _check_period(
        self,
        cols: dict[str, np.ndarray],
        keep: np.ndarray,
        block: np.ndarray,
        new_coil: np.ndarray,
        idx: np.ndarray,
        dt: np.ndarray,
        contiguous: np.ndarray,
    ) -> None:
        """``sample_period``: the median step of each coil in each file (a coil that runs on
        into the next file is two segments) against the dataset's period."""
        ok = contiguous & (dt > 0)
        if not ok.any():
            return
        # a segment: the rows of one coil in one file
        segment = block.astype(np.int64) * len(self.file_names) + cols["_file"].astype(np.int64)
        per_segment = pd.Series(dt[ok]).groupby(segment[idx[1:][ok]]).median()
        segments = per_segment.index.to_numpy()
        periods = per_segment.to_numpy()
        kept = pd.Series(np.arange(len(keep))[keep]).groupby(segment[keep])
        rows = kept.size().reindex(segments).to_numpy()
        first_row = kept.min().reindex(segments).to_numpy()
        for c, period, k in zip(first_row, periods, rows, strict=True):
            self._coil_periods.append((int(cols["_file"][c]), float(period), int(k)))
        off = np.abs(periods / self.period - 1) > self.p.sample_period_tolerance
        if not off.any():
            return
        mask = np.zeros(len(keep), dtype=bool)
        mask[first_row[off]] = True
        shown = np.empty(len(keep), dtype=object)
        shown[first_row[off]] = [
            f"sample period {q:.6g} s, expected {self.period:.6g} s" for q in periods[off]
        ]
        self._flag("sample_period", mask, cols, TIME, values=shown, count=int(off.sum()))
        if self.p.policy_of("sample_period") == "drop_rows":
            rows_off = keep & np.isin(segment, segments[off])
            self.report.findings["sample_period"].rows_dropped += int(rows_off.sum())
            keep &= ~rows_off

    @staticmethod
    def _piece_starts(
        keep: np.ndarray, brk: np.ndarray, new_coil: np.ndarray, soft: np.ndarray | None = None
    ) -> np.ndarray:
        """Per row: does a new piece start here (given the rows kept so far)? A removed row
        in between starts one, unless it is ``soft`` (a duplicate)."""
        n = len(keep)
        starts = np.zeros(n, dtype=bool)
        idx = np.flatnonzero(keep)
        if not len(idx):
            return starts
        s = brk[idx].copy()
        s[0] = True
        hard = ~keep if soft is None else ~keep & ~soft
        gap_in_rows = _removed_between(hard, idx)
        coil_change = np.zeros(len(idx) - 1, dtype=bool)
        if len(idx) > 1:
            # the coil changes between consecutive kept rows if any new_coil lies between
            cum = np.cumsum(new_coil)
            coil_change = cum[idx[1:]] != cum[idx[:-1]]
        s[1:] |= gap_in_rows | coil_change
        starts[idx] = s
        return starts

    # ------------------------------------------------------------------- summary
    def _summarise(self) -> None:
        """After the last chunk: per-file periods, hints that need every coil, the fix
        limits and the file-order warning."""
        r = self.report
        names = self.file_names
        by_file: dict[int, list[float]] = {}
        for fi, period, _ in self._coil_periods:
            by_file.setdefault(fi, []).append(period)
        r.file_sample_periods_s = {names[fi]: float(np.median(v)) for fi, v in by_file.items()}
        f = r.findings["sample_period"]
        if f.count and self.period:
            periods = np.array([q for _, q, _ in self._coil_periods])
            weights = np.array([k for _, _, k in self._coil_periods], dtype=np.float64)
            order = np.argsort(periods)
            cum = np.cumsum(weights[order])
            typical = float(periods[order][np.searchsorted(cum, cum[-1] / 2)])
            f.hint = (
                f"The dataset's sample period is {self.period:.6g} s ({r.sample_period_from});"
                " the MDP assumes one period: resample those files, drop them (policy "
                "drop_rows) or set data.validation.sample_period_s."
            )
            if abs(typical / self.period - 1) > self.p.sample_period_tolerance:
                f.hint += (
                    f" Most rows are logged at {typical:.6g} s: if that is the mill's period, "
                    f"set data.validation.sample_period_s={typical:.6g}."
                )
        d = r.findings["duplicate_time"]
        if d.count and self._exact_copies:
            d.hint = (
                f"{self._exact_copies} of them are exact copies of the previous row (an "
                "export artefact); drop_rows removes them without splitting the coil."
            )
        r.too_many_fixes = self._too_many_fixes()
        for k in range(1, len(names)):
            a, b = self._file_tmin[k], self._file_tmax[k - 1]
            if np.isfinite(a) and np.isfinite(b) and a < b:
                r.warnings.append(
                    f"{names[k]} starts at {format_time(a, self._file_datetime[k])}, before "
                    f"{names[k - 1]} (read before it) ends at "
                    f"{format_time(b, self._file_datetime[k - 1])}: a directory's files are "
                    "read in name order; if that is not their time order, rename them"
                )

    def _too_many_fixes(self) -> list[dict[str, Any]]:
        """The fixes that would touch more than ``max_fix_fraction`` of a signal's values in
        a file: the sign of a unit, column or format error, which stops the run."""
        limit = self.p.max_fix_fraction
        worst: dict[tuple[str, str], tuple[float, int, int]] = {}  # -> share, count, file
        files: dict[tuple[str, str], int] = {}  # -> files above the limit
        for (kind, name, fi), count in self._fixes.items():
            if self.p.policy_of(kind) == "error" or not self._file_rows[fi]:
                continue
            share = count / self._file_rows[fi]
            if share > limit:
                files[(kind, name)] = files.get((kind, name), 0) + 1
                if share > worst.get((kind, name), (0.0,))[0]:
                    worst[(kind, name)] = (share, count, fi)
        out = []
        for (kind, name), (share, count, fi) in worst.items():
            policy = self.p.policy_of(kind)
            column = self.colname.get(name, name)
            verb = "clip" if policy == "clip" else "drop the rows of"
            head = (
                f"policy {kind}={policy} would {verb} {count} of the {self._file_rows[fi]} "
                f"values ({share:.1%}) of column {column!r} ({name}) in {self.file_names[fi]}"
            )
            if files[(kind, name)] > 1:
                head += f" (and more than {limit:.0%} in {files[(kind, name)] - 1} other file(s))"
            out.append(
                {
                    "kind": kind,
                    "signal": name,
                    "column": column,
                    "file": self.file_names[fi],
                    "count": count,
                    "share": share,
                    "message": f"{head}: {self._why(kind, name, fi)} If the values are right, "
                    f"raise data.validation.max_fix_fraction (now {limit:g}) to go on.",
                }
            )
        return out

    def _why(self, kind: str, name: str, fi: int) -> str:
        """What a large share of fixes of ``kind`` on signal ``name`` most likely means."""
        if kind == "non_numeric":
            dec = self._file_decimal.get(fi)
            mark = f" (read with data.csv_decimal={dec!r})" if dec else ""
            return (
                f"so much text is not a few bad cells: check data.columns.{name} and the "
                f"file's decimal mark{mark}."
            )
        if kind == "nan":
            return f"the column is mostly empty: check data.columns.{name}."
        base = name[: -len(schema.ACTUAL_SUFFIX)] if name.endswith(schema.ACTUAL_SUFFIX) else name
        lo, hi = (
            self.bounds[base]
            if base in schema.ACTION_NAMES
            else (-self.p.flatness_limit, self.p.flatness_limit)
        )
        vmin, vmax = self._range.get(name, [np.nan, np.nan])
        unit = schema.SIGNALS[base].unit if base in schema.SIGNALS else ""
        current = float(self.units.get(base, 1.0))
        seen = (
            f"its values span [{vmin:.4g}, {vmax:.4g}] {unit} (after data.units.{base}="
            f"{current:g}), the bounds are [{lo:g}, {hi:g}] {unit}"
        )
        factor = None
        if base in schema.ACTION_NAMES and self._sample.get(name):
            factor = unit_factor(np.concatenate(self._sample[name]), (lo, hi))
        if factor is None:
            return f"{seen}: this looks like a unit error: check data.units.{base}."
        size = f"{1 / factor:g}x too large" if factor < 1 else f"{factor:g}x too small"
        return (
            f"{seen}: this looks like a unit error (the values are {size}): set "
            f"data.units.{base}={current * factor:g}."
        )


def _removed_between(removed: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """For consecutive entries of ``idx``: is any ``removed`` row strictly between them?"""
    if len(idx) < 2:
        return np.zeros(0, dtype=bool)
    cum = np.cumsum(removed)
    return cum[idx[1:]] != cum[idx[:-1]]


def _exact_copies(cols: dict[str, np.ndarray], dup: np.ndarray) -> int:
    """How many of the ``dup`` rows repeat every value of the row before them."""
    i = np.flatnonzero(dup)
    if not len(i):
        return 0
    same = np.ones(len(i), dtype=bool)
    for k, v in cols.items():
        if not k.startswith("_"):
            same &= v[i] == v[i - 1]
    return int(same.sum())


def unit_factor(values: np.ndarray, bounds: tuple[float, float]) -> float | None:
    """The power of ten that puts most ``values`` inside ``bounds``, None if none does (the
    closest to 1 among equals; 1 itself is not a candidate)."""
    lo, hi = bounds
    v = values[np.isfinite(values)]
    if not len(v):
        return None
    best, best_share = None, 0.5
    for k in sorted(range(-9, 10), key=lambda k: (abs(k), k)):
        if k == 0:
            continue
        share = float(np.mean((v * 10.0**k >= lo) & (v * 10.0**k <= hi)))
        if share > best_share:
            best, best_share = 10.0**k, share
    return best


def unit_hint(
    name: str, values: np.ndarray, bounds: tuple[float, float], current: float = 1.0
) -> str:
    """Suggest a unit factor when the offending values look like another unit."""
    factor = unit_factor(np.asarray(values, dtype=np.float64), bounds)
    if factor is None:
        return ""
    return f"{name} looks like it is in another unit: try data.units.{name}={current * factor:g}."
