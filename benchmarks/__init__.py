"""The benchmarks, in two kinds, each a module run from the repository root:

    python -m benchmarks.speed.bench_losses --help
    python -m benchmarks.studies.bench_ranking --help

* :mod:`benchmarks.speed` — how fast and how big: the wall time, throughput or memory of a
  stage, against its target;
* :mod:`benchmarks.studies` — what holds: the measured results that ``docs/results.md``,
  ``docs/evaluation.md`` and ``docs/mills.md`` report, each beside the command that made it.

Their figures and where they are reported: ``docs/benchmarks.md``. They stand above
:mod:`flatness.cli` (they may import any floor of the package, and compose configs through
:mod:`flatness.cli.compose`) and are not part of the installed package. The tests import
them as ``benchmarks.<kind>.<script>`` (the repository root is on pytest's ``pythonpath``).
"""
