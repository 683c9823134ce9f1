"""The :class:`Cleaner`: the streaming driver that runs the check families on each chunk.

Its checks live in one mixin per family: :mod:`.row_checks`, :mod:`.time_checks`,
:mod:`.coil_checks`; :mod:`.bookkeeping` counts what they find.

The :class:`Cleaner` consumes chunks in file order and emits whole coils, carrying the
last, possibly incomplete coil of a chunk over to the next, so memory stays bounded by the
chunk size whatever the length of the file.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from flatness.data.historian import TIME, RawChunk
from flatness.data.validate.arrays import _concat, _take
from flatness.data.validate.batch import CleanBatch
from flatness.data.validate.bookkeeping import Bookkeeping
from flatness.data.validate.coil_checks import CoilChecks
from flatness.data.validate.policies import POLICIES, ValidationParams
from flatness.data.validate.report import Finding, ValidationReport
from flatness.data.validate.row_checks import RowChecks
from flatness.data.validate.time_checks import TimeChecks
from flatness.schema import ConfigError
from flatness.stand import Stand


def _stuck_signals(params: ValidationParams, stand: Stand) -> tuple[str, ...]:
    """``data.validation.stuck_signals``, checked against the stand (null: its zones)."""
    if params.stuck_signals is None:
        return stand.flatness_names
    for name in params.stuck_signals:
        if name not in stand.signals:
            raise ConfigError(
                f"data.validation.stuck_signals names {name!r}, not a signal of stand "
                f"{stand.name!r} ({', '.join(stand.signals)})"
            )
    return tuple(params.stuck_signals)


class Cleaner(RowChecks, TimeChecks, CoilChecks, Bookkeeping):
    """Streams :class:`RawChunk` s through the checks; yields :class:`CleanBatch` es.

    Args:
        params: thresholds and policies.
        stand: the stand whose signals the files hold (their bounds, which are flatness).
        files: the files (or the names the report gives them), for its row references.
        file_columns: schema name -> the file's column name, for the report.
        need_values: False to emit only coils, pieces and steps (a counting pass).
        units: ``data.units`` (the factors the values were read with), for the hints.
    """

    def __init__(
        self,
        params: ValidationParams,
        stand: Stand,
        files: Sequence[Path | str],
        file_columns: Mapping[str, str],
        need_values: bool = True,
        units: Mapping[str, float] | None = None,
    ) -> None:
        self.need_values = need_values
        self.p = params
        self.stand = stand
        self.bounds = stand.bounds
        # the signals checked against their bounds: what the stand moves or measures
        self.bounded = frozenset(stand.action_names + stand.disturbance_names)
        self.stuck_signals = _stuck_signals(params, stand)
        self.units = dict(units or {})
        self.file_names = [str(f) for f in files]
        self.colname = dict(file_columns)
        self.report = ValidationReport(
            files=self.file_names,
            findings={k: Finding(k, params.policy_of(k)) for k in POLICIES},
            sample_period_s=params.sample_period_s,
            sample_period_from="data.validation.sample_period_s"
            if params.sample_period_s is not None
            else "",
            flatness_outside_range={n: 0 for n in stand.flatness_names},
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
