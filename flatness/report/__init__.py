"""``flatness-report DIR``: figures, tables and a Markdown report of one run or a sweep.

    flatness-report outputs/2026-12-13/10-00-00          # one run
    flatness-report outputs/multirun/2026-12-13/10-00-00 # a sweep (its job directories)

Runs are grouped by their overrides without the seed (``algo=cql``, ``algo.loss.alpha=20``,
...), so a group is one configuration over its seeds. The figures speak the mill's language:
signals by their tag in the mill's log (``data.columns`` of a historian export, the schema
names for the simulator), a unit on every axis, time in seconds. "The PI" is the factory PI
that made the simulated data, or, for a mill's own data, the tool's generic PI, labelled so
everywhere. "The PNN" below is the runs' learned model: the figures and tables name the one
the runs used (the PNN, the offset-free model, or "the learned model" for a mix). Written to
``DIR/report/``:

* ``learning_curves.png|pdf`` — the return in the PNN model against gradient updates, mean ±
  std over seeds per group, with the PI's return on the same evaluation episodes as
  a baseline and, on the right axis, the same scale as mean |flatness| per sample;
* ``traces.png|pdf`` — one episode of the best group's first seed against the PI from the
  same start, of the headline protocol (steady rolling from the handover, or the paper's
  from a coil start), on the true plant when there is one, else in the PNN (naming the
  logged coil it starts from): signed flatness per reference point beside the four actuator
  setpoints (rolling force, WR bending, IR bending, tilting) with their bounds;
* ``mean_std.png|pdf`` — mean and STD of |flatness| per reference point, PI against each
  group, and their % change against PI with 95 % intervals (paired bootstrap over episodes);
* ``reality_gap.png|pdf`` — every policy's return in the PNN against the true plant, with the
  Spearman rank correlation from 3 policies on; only when there is a true plant;
* ``disagreement.png|pdf`` — the PNN's disagreement along each group's rollouts against
  the disagreement at logged actions;
* ``runs.csv``, ``groups.csv``, ``improvement.csv`` and ``report.md``.

Statistics follow the rliable recommendations (Agarwal et al. 2021), computed with SciPy:
the interquartile mean (IQM) over seeds with a percentile bootstrap 95 % interval
(resampling seeds within each group: one task, so stratified = per group), and the
probability of improvement ``P(X > Y)`` between groups over pairs of seeds (and against the
PI: the share of seeds whose policy beats the PI on the same episodes). ``report.md`` adds
the yardsticks on the true plant and, for a mill's own data, the policies against its logged
behaviour and the behaviour clone of its controller.

The package, one kind of thing per module:

* :mod:`.frame` — the runs as a DataFrame (``load_runs``, ``group_labels``, ``run_signals``,
  ``ordered_groups``);
* :mod:`.style` — the figures' style and colours, and the words for the model, the PI and
  where a score comes from;
* :mod:`.aggregate` — IQM and its interval, the t-interval over seeds, probability of
  improvement, the group and improvement tables, the reality gap, the out-of-data warnings;
* :mod:`.tables` — the Markdown tables;
* :mod:`.figures` — one module per family of figures (learning curves, traces, mean / STD,
  reality gap, disagreement) and ``FIGURES``;
* :mod:`.markdown` — ``Report``, ``build``, ``report`` and the sections of ``report.md``;
* :mod:`.seeds` — ``seed_table``: one results-table row per configuration from its runs over
  seeds (``flatness-report --seeds``).

What it may import: :mod:`flatness.schema`, :mod:`flatness.runs` and the evaluation results
(:mod:`flatness.evaluation`); never the training code or :mod:`flatness.cli`.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # before any pyplot import of the package's modules

from flatness.report.aggregate import (
    best_group,
    group_table,
    improvement_table,
    iqm,
    iqm_interval,
    ood_warnings,
    probability_of_improvement,
    reality_gap,
)
from flatness.report.figures import (
    FIGURES,
    drawn,
    fig_disagreement,
    fig_learning_curves,
    fig_mean_std,
    fig_reality_gap,
    fig_traces,
)
from flatness.report.frame import group_labels, load_runs, natural_key, ordered_groups, run_signals
from flatness.report.markdown import SCORE_COLUMNS, YARDSTICKS, Report, build, report
from flatness.report.style import (
    LIMIT_COLOR,
    MODEL_WORDS,
    PALETTE,
    PI_COLOR,
    STYLE,
    WHERE,
    group_colors,
    model_word,
    panel_title,
    pi_label,
    pi_name,
    where_text,
)
from flatness.report.tables import change_table, markdown_table

__all__ = [
    "FIGURES",
    "drawn",
    "LIMIT_COLOR",
    "MODEL_WORDS",
    "PALETTE",
    "PI_COLOR",
    "Report",
    "SCORE_COLUMNS",
    "STYLE",
    "WHERE",
    "YARDSTICKS",
    "best_group",
    "build",
    "change_table",
    "fig_disagreement",
    "fig_learning_curves",
    "fig_mean_std",
    "fig_reality_gap",
    "fig_traces",
    "group_colors",
    "group_labels",
    "group_table",
    "improvement_table",
    "iqm",
    "iqm_interval",
    "load_runs",
    "markdown_table",
    "model_word",
    "natural_key",
    "ood_warnings",
    "ordered_groups",
    "panel_title",
    "pi_label",
    "pi_name",
    "probability_of_improvement",
    "reality_gap",
    "report",
    "run_signals",
    "where_text",
]
