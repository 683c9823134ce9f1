"""Findings and fix-budget bookkeeping: counting findings and fixes into the report, the
summary after the last chunk, and the fixes above ``max_fix_fraction`` that stop the run."""

from __future__ import annotations

from typing import Any

import numpy as np

from flatness.data.historian import TIME
from flatness.data.validate.formatting import _shown, format_time
from flatness.data.validate.units import stress_hint, unit_factor
from flatness.schema import ConfigError, signal_of_column
from flatness.stand import STRIP_WIDTH


class Bookkeeping:
    """Counts findings and fixes into the report and writes its summary; uses
    the state set by :class:`~flatness.data.validate.cleaner.Cleaner`."""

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

    def _count_outside_table1(self, cols: dict[str, np.ndarray], idx: np.ndarray) -> None:
        """Count the kept rows (``idx``, after every fix) whose flatness is outside the
        stand's plausible range."""
        for name in self.stand.flatness_names:
            if name in cols:
                tlo, thi = self.bounds[name]
                v = cols[name][idx]
                self.report.flatness_outside_range[name] += int(((v < tlo) | (v > thi)).sum())

    def _check_covered(self) -> None:
        """A measuring roll's zones that the strip of no row read covers: none at all (the
        width's column or unit is wrong) stops the read; one beyond every strip (a roll
        wider than the mill's widest strip, or a wrong place) is said, and stays masked."""
        counts = {z.name: self.report.off_strip.get(z.name) for z in self.stand.zones}
        if not self.stand.partial or any(c is None for c in counts.values()):
            return
        widths = self._range.get(STRIP_WIDTH)
        seen = f"{widths[0]:.6g}-{widths[1]:.6g} mm" if widths else "none finite"
        if not any(c["covered"] for c in counts.values()):
            raise ConfigError(
                f"no row's strip covers any zone of stand {self.stand.name!r} (the log's "
                f"{STRIP_WIDTH}: {seen}; its narrowest zone reaches "
                f"{min(z.reach_mm for z in self.stand.zones):g} mm from the centre line): check "
                f"the strip width's column (data.columns.{STRIP_WIDTH}) and unit "
                f"(data.units.{STRIP_WIDTH}: 1000 for metres), or stand.zones.<zone>.position_mm"
            )
        for zone in self.stand.zones:
            if not counts[zone.name]["covered"]:
                self.report.warnings.append(
                    f"stand.zones.{zone.name}.position_mm: the zone ({zone.position_mm:g} mm, "
                    f"{zone.span_mm:g} mm wide) lies beyond the strip of every row read "
                    f"({STRIP_WIDTH} {seen}): it has no flatness in this log and stays masked "
                    "(no figure, not judged); if its place is wrong, correct position_mm / "
                    "span_mm"
                )

    def _summarise(self) -> None:
        """After the last chunk: per-file periods, hints that need every coil, the fix
        limits and the file-order warning."""
        r = self.report
        self._check_covered()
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
        base = signal_of_column(name)
        lo, hi = (
            self.bounds[base]
            if base in self.bounded
            else (-self.p.flatness_limit, self.p.flatness_limit)
        )
        vmin, vmax = self._range.get(name, [np.nan, np.nan])
        signals = self.stand.signals
        unit = signals[base].unit if base in signals else ""
        current = float(self.units.get(base, 1.0))
        seen = (
            f"its values span [{vmin:.4g}, {vmax:.4g}] {unit} (after data.units.{base}="
            f"{current:g}), the bounds are [{lo:g}, {hi:g}] {unit}"
        )
        modulus = getattr(signals.get(base), "modulus_GPa", None)
        if modulus is not None:  # a zone in tension stress, read as I
            return (
                f"its values span [{vmin:.4g}, {vmax:.4g}] I (after data.units.{base}="
                f"{current:g}), the bounds are [{lo:g}, {hi:g}] I: "
                + stress_hint(base, unit, modulus)
            )
        factor = None
        if base in self.bounded and self._sample.get(name):
            factor = unit_factor(np.concatenate(self._sample[name]), (lo, hi))
        if factor is None:
            return f"{seen}: this looks like a unit error: check data.units.{base}."
        size = f"{1 / factor:g}x too large" if factor < 1 else f"{factor:g}x too small"
        return (
            f"{seen}: this looks like a unit error (the values are {size}): set "
            f"data.units.{base}={current * factor:g}."
        )
