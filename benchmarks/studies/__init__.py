"""Studies: the measured results the manual reports (``docs/results.md``,
``docs/evaluation.md``, ``docs/mills.md``), each page naming the command that made a figure.

* ``bench_mills`` — does the verdict hold on mills of the family it has never seen;
* ``bench_ranking`` — do the evaluation models rank controllers the way the plant does;
* ``bench_identification`` — does the offset-free model recover a known plant's gains from
  closed-loop data;
* ``bench_pnn_fit`` — is the PNN's early stop a fit or a bug: its validation NLL beside what
  the data allows.

The tables of runs over seeds behind ``docs/results.md`` are ``flatness-report --seeds``.
"""
