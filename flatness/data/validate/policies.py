"""``data.validation``: the finding kinds, the policies each accepts, and the parameters.

Kinds of finding, what they mean and the policies each accepts (``error`` is the default
for all; ``data.validation.policy.<kind>`` chooses another):

* ``non_numeric``: a signal holds text that is not a number. error, drop_rows
* ``nan``: a signal or the coil id is missing, NaN or Inf. error, drop_rows
* ``out_of_bounds``: an actuator outside its bounds on the stand, or a flatness beyond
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
split is counted in the :class:`ValidationReport`; nothing is altered silently. A fix (``drop_rows``
or ``clip`` of ``non_numeric``, ``nan`` or ``out_of_bounds``) that would touch more than
``max_fix_fraction`` of a signal's values in a file stops the run instead: that many is a
unit, column or format error, not a few bad samples. The Table 1 flatness ranges describe
the paper's data, not a physical limit, so flatness outside them is only counted
(``flatness_outside_table1``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    "out_of_bounds": "value(s) outside the stand's bounds",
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
    # the signals checked for a stuck sensor; null: the stand's flatness zones
    stuck_signals: list[str] | None = None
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
        if self.stuck_signals is not None and not all(
            isinstance(n, str) for n in self.stuck_signals
        ):
            raise self.error(key, "stuck_signals", "must be a list of signal names or null")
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
