"""Time checks on whole coils: interleaved coils, time order, sample period, gaps."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from flatness.data.historian import TIME
from flatness.data.validate.arrays import _exact_copies, _removed_between
from flatness.schema import ConfigError


class TimeChecks:
    """The checks of the time column (``interleaved_coil``, ``duplicate_time``,
    ``non_monotonic_time``, ``sample_period``, ``gap``) and the sample period they infer;
    uses the state set by :class:`~flatness.data.validate.cleaner.Cleaner`."""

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
