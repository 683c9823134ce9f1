"""Evaluation: how a controller is scored, on the true plant and in a learned model.

One module per kind of thing, in the order they build on each other:

==============  ============================================================================
``verdict``     the verdict from the log: recommend, with detuning, or do not deploy
``protocols``   ``eval.*`` (:class:`EvalParams`), the protocols' names
``rollout``     closed-loop rollouts, their statistics, the factory PI of a comparison
``statistics``  % change per state, paired bootstrap intervals, gap closed
``yardsticks``  the controllers of :mod:`flatness.controllers` as the yardsticks' factories
``ood``         the out-of-data warning and the model's disagreement on the log
``results``     the flat views of ``summary.json``, which PI, the traced episode's labels
``testbed``     :class:`Testbed`: a run's model, evaluation split and envs
``paper``       the paper's protocol (from coil starts): :func:`compare_with_pi`
``steady``      the steady protocol (the headline): :func:`steady_comparison`, FQE's opinion
``evaluator``   :class:`Evaluator`: a run's learning curve and final comparison
``ranking``     the zoo of controllers and whether a model ranks them like the plant
==============  ============================================================================

May import: the ground floor (``schema``, ``params``, ``cache``, ``runs``), ``plant``,
``data``, ``models``, ``envs``, ``controllers`` and ``objectives`` (FQE); never ``training``,
``report``, ``export`` or ``cli`` (checked by ``tests/test_architecture.py``).

Example:
    >>> from flatness.envs import MillEnv
    >>> from flatness.evaluation import closed_loop, flatness_stats
    >>> from flatness.controllers.pi import PIController
    >>> rollout = closed_loop(MillEnv(batch_size=2, seed=0), PIController(batch_size=2), 10)
    >>> len(flatness_stats(rollout)["mean_abs"])
    4
"""

from flatness.evaluation.evaluator import Evaluator
from flatness.evaluation.ood import disagreement_reference, logged_disagreement
from flatness.evaluation.paper import compare_with_pi
from flatness.evaluation.protocols import PROTOCOLS, EvalParams
from flatness.evaluation.results import (
    FACTORY_PI,
    GENERIC_PI,
    add_flat_views,
    generic_pi,
    trace_signals,
    trace_start,
)
from flatness.evaluation.rollout import (
    closed_loop,
    env_target,
    factory_pi,
    flatness_stats,
    history_transform,
    next_flatness,
    pi_return,
)
from flatness.evaluation.statistics import gap_closed, paired_bootstrap, percent_change
from flatness.evaluation.steady import steady_comparison, steady_window
from flatness.evaluation.testbed import Testbed
from flatness.evaluation.yardsticks import plant_baselines

__all__ = [
    "FACTORY_PI",
    "GENERIC_PI",
    "PROTOCOLS",
    "EvalParams",
    "Evaluator",
    "Testbed",
    "add_flat_views",
    "closed_loop",
    "compare_with_pi",
    "disagreement_reference",
    "env_target",
    "factory_pi",
    "flatness_stats",
    "gap_closed",
    "generic_pi",
    "history_transform",
    "logged_disagreement",
    "next_flatness",
    "paired_bootstrap",
    "percent_change",
    "pi_return",
    "plant_baselines",
    "steady_comparison",
    "steady_window",
    "trace_signals",
    "trace_start",
]
