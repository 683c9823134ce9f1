"""Validation of a per-step log, streamed, with one policy per kind of finding.

The finding kinds and their policies are described in :mod:`.policies`. Modules:

* :mod:`.policies`: the finding kinds (POLICIES, DESCRIPTION) and :class:`ValidationParams`.
* :mod:`.report`: :class:`Finding`, :class:`ValidationReport`, HINTS and :func:`report_lines`.
* :mod:`.batch`: :class:`CleanBatch`, the whole coils the cleaner emits.
* :mod:`.cleaner`: :class:`Cleaner`, the streaming driver combining the check mixins.
* :mod:`.row_checks`: RowChecks, non-numeric text, NaN/Inf and out-of-bounds values.
* :mod:`.time_checks`: TimeChecks, interleaving, time order, sample period and gaps.
* :mod:`.coil_checks`: CoilChecks, stuck sensors, short pieces, piece starts, kept rows.
* :mod:`.bookkeeping`: Bookkeeping, findings and fixes counted, summary, fix budget.
* :mod:`.units`: :func:`unit_factor` and :func:`unit_hint`.
* :mod:`.formatting`: values and times as the report shows them (:func:`format_time`).
* :mod:`.arrays`: small helpers on column dicts and row masks.

Imports: only :mod:`flatness.schema`, :mod:`flatness.stand`, :mod:`flatness.params`,
:mod:`flatness.data.historian`
and the package's own modules (nothing above the data floor).
"""

from __future__ import annotations

from flatness.data.validate.batch import CleanBatch
from flatness.data.validate.cleaner import Cleaner
from flatness.data.validate.formatting import format_time
from flatness.data.validate.policies import DESCRIPTION, POLICIES, ValidationParams
from flatness.data.validate.report import HINTS, Finding, ValidationReport, report_lines
from flatness.data.validate.row_checks import SAMPLE
from flatness.data.validate.units import unit_factor, unit_hint

__all__ = [
    "DESCRIPTION",
    "HINTS",
    "POLICIES",
    "SAMPLE",
    "CleanBatch",
    "Cleaner",
    "Finding",
    "ValidationReport",
    "ValidationParams",
    "format_time",
    "report_lines",
    "unit_factor",
    "unit_hint",
]
