"""Coil- and piece-level checks: stuck sensors, short pieces, where pieces start, and the
kept rows as a :class:`~flatness.data.validate.batch.CleanBatch`."""

from __future__ import annotations

import numpy as np
import pandas as pd

from flatness.data.historian import TIME
from flatness.data.validate.arrays import _removed_between
from flatness.data.validate.batch import CleanBatch


class CoilChecks:
    """The checks of coil pieces (``stuck_sensor``, ``short_coil``) and the numbering of the
    kept rows into pieces; uses the state set by
    :class:`~flatness.data.validate.cleaner.Cleaner`."""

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
        for name in self.stuck_signals:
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
