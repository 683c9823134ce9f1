"""Row-level checks, one chunk at a time: non-numeric text, NaN/Inf, out of bounds (with
clipping), and the holes that dropped rows leave."""

from __future__ import annotations

import numpy as np
import pandas as pd

from flatness.data.historian import TIME, DataError, RawChunk
from flatness.data.validate.arrays import _take
from flatness.data.validate.units import stress_hint, unit_hint
from flatness.schema import signal_of_column
from flatness.stand import STRIP_WIDTH

SAMPLE = 10_000  # first values of each actuator kept to suggest a unit factor
# [I] the largest mean across the width, in the median row of a chunk, of zones that report
# tension stress: their deviations from the strip's mean average near zero across it (a few
# reference points of a strongly crowned profile, some I); absolute tensions, 50-250 N/mm2
# in cold rolling, read as 24-120 I
MEAN_TENSION_LIMIT = 10.0


class RowChecks:
    """The checks of single rows (``non_numeric``, ``nan``, ``out_of_bounds``); uses
    the state set by :class:`~flatness.data.validate.cleaner.Cleaner`."""

    def _row_level(self, raw: RawChunk) -> dict[str, np.ndarray]:
        off = self._mask_off_strip(raw)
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
            bad = bad & ~off[name] if name in off else bad  # beyond the strip's edge: not read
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
            bad = ~np.isfinite(v) & ~drop & (~off[name] if name in off else True)
            if bad.any():
                self._flag("nan", bad, cols, name, drops=True)
                self._count_fix("nan", name, fi, bad)
                drop |= bad
        # bounds
        clip = self.p.policy_of("out_of_bounds") == "clip"
        for name, v in raw.numeric.items():
            base = signal_of_column(name)
            if base in self.bounded:
                lo, hi = self.bounds[base]
                tol = 1e-6 * (hi - lo)  # float32 rounding of a value at its bound
                lo, hi = lo - tol, hi + tol
            elif base in self.stand.flatness_names:
                lo, hi = -self.p.flatness_limit, self.p.flatness_limit
            else:
                continue
            self._observe(name, v[~drop])
            bad = ((v < lo) | (v > hi)) & ~drop
            if bad.any():
                f = self.report.findings["out_of_bounds"]
                self._flag("out_of_bounds", bad, cols, name, drops=True)
                self._count_fix("out_of_bounds", name, fi, bad)
                modulus = getattr(self.stand.signals.get(base), "modulus_GPa", None)
                if not f.hint and modulus is not None:  # a zone in tension stress
                    f.hint = stress_hint(base, self.stand.signals[base].unit, modulus)
                elif not f.hint and base in self.bounded:
                    f.hint = unit_hint(base, v[bad], self.bounds[base], self.units.get(base, 1))
                if clip:
                    cols[name] = np.clip(v, lo, hi)
                    f.values_clipped += int(bad.sum())
                elif f.policy == "drop_rows":
                    drop |= bad
                # error: keep the rows, so that the checks below still see them
        self._check_mean_tension(raw, fi)
        # holes: a kept row right after a dropped one starts a new piece
        prev_dropped = np.concatenate(([self._prev_dropped], drop[:-1]))
        self._prev_dropped = bool(drop[-1]) if n else self._prev_dropped
        cols["_hole"] = prev_dropped
        return _take(cols, ~drop)

    def _mask_off_strip(self, raw: RawChunk) -> dict[str, np.ndarray]:
        """A measuring roll's zones that a row's strip (its :data:`STRIP_WIDTH`) leaves
        uncovered have no flatness: NaN there, a value the shapemeter gave all the same not
        read (counted in the report); returns the uncovered rows per zone."""
        width = raw.numeric.get(STRIP_WIDTH)
        if not self.stand.partial or width is None:
            return {}
        covered = self.stand.coverage(width)
        self._observe(STRIP_WIDTH, width)
        off = {}
        for k, zone in enumerate(self.stand.zones):
            v = raw.numeric.get(zone.name)
            if v is None:
                continue
            off[zone.name] = o = ~covered[:, k]
            counts = self.report.off_strip.setdefault(
                zone.name, {"samples": 0, "values_not_read": 0, "covered": 0}
            )
            counts["samples"] += int(o.sum())
            counts["values_not_read"] += int((o & np.isfinite(v)).sum())
            counts["covered"] += int((~o & np.isfinite(width)).sum())
            raw.numeric[zone.name] = np.where(o, np.nan, v).astype(v.dtype)
        return off

    def _check_mean_tension(self, raw: RawChunk, fi: int) -> None:
        """Zones that report tension stress give its deviation from the strip's mean: a
        chunk whose median row holds a mean across them beyond :data:`MEAN_TENSION_LIMIT`
        (in I) holds absolute tensions, or an offset: refused naming the file and the fix."""
        zones = [z for z in self.stand.zones if z.modulus_GPa is not None]
        values = [raw.numeric[z.name] for z in zones if z.name in raw.numeric]
        if len(values) < 2 or not len(raw):
            return
        with np.errstate(all="ignore"):
            mean = np.nanmedian(np.nanmean(np.stack(values, -1), -1))
        if np.isfinite(mean) and abs(mean) > MEAN_TENSION_LIMIT:
            unit, stress = zones[0].unit, mean / zones[0].to_i
            raise DataError(
                f"{self.file_names[fi]}: the zones in tension stress "
                f"({', '.join(z.name for z in zones)}) average {stress:+.4g} {unit} across the "
                f"width in the median row (from file row {int(raw.row[0])} on): a shapemeter's "
                "zone is to give its tension's deviation from the strip's mean tension; "
                "remove each sample's mean across the zones, or check data.units and "
                "stand.zones.<zone>.modulus_GPa"
            )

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
