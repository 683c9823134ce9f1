"""``flatness-report DIR``: figures, tables and a Markdown report of one run or a sweep
(what they show: :mod:`flatness.report`); ``flatness-report --seeds``: one results-table row
per configuration from its runs over seeds (:mod:`flatness.report.seeds`).

    flatness-report outputs/2026-12-13/10-00-00          # one run
    flatness-report outputs/multirun/2026-12-13/10-00-00 # a sweep (its job directories)
    flatness-report --seeds SQL=RUN,RUN,RUN TD3BC=RUN,RUN,RUN --paired SQL:TD3BC
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flatness.cli.common import user_errors
from flatness.report import drawn, report
from flatness.report.seeds import seed_table


def _configuration(arg: str) -> tuple[str, list[Path]]:
    """``LABEL=RUN[,RUN...]`` as ``(label, run directories)``."""
    label, _, runs = arg.partition("=")
    dirs = [Path(d) for d in runs.split(",") if d]
    if not label or not dirs:
        raise argparse.ArgumentTypeError(f"{arg!r}: expected LABEL=RUN[,RUN...]")
    return label, dirs


def _pair(arg: str) -> tuple[str, str]:
    """``A:B`` as ``(A, B)``."""
    a, _, b = arg.partition(":")
    if not a or not b:
        raise argparse.ArgumentTypeError(f"{arg!r}: expected A:B, two labels of --seeds")
    return a, b


def parser() -> argparse.ArgumentParser:
    """The command line of ``flatness-report``."""
    ap = argparse.ArgumentParser(
        prog="flatness-report",
        description="Figures, tables and a report of a run or a sweep; or, with --seeds, one "
        "results-table row per configuration from its runs over seeds.",
    )
    ap.add_argument(
        "dir", type=Path, nargs="?", help="a run directory or a multirun (sweep) directory"
    )
    ap.add_argument("--out", type=Path, default=None, help="default: DIR/report")
    ap.add_argument(
        "--seeds",
        nargs="+",
        type=_configuration,
        metavar="LABEL=RUN[,RUN...]",
        help="instead of DIR: one Markdown row per configuration (the steady protocol on the "
        "true plant against the learned model, over the configuration's runs), on stdout",
    )
    ap.add_argument(
        "--paired",
        action="append",
        type=_pair,
        default=[],
        metavar="A:B",
        help="with --seeds: configuration A's mean |flatness - target| against B's, run by run",
    )
    return ap


def main(argv: list[str] | None = None) -> None:
    ap = parser()
    args = ap.parse_args(argv)
    if args.seeds:
        if args.dir is not None or args.out is not None:
            ap.error("--seeds takes its runs from LABEL=RUN,...: no DIR, no --out")
        configs = dict(args.seeds)
        if len(configs) < len(args.seeds):
            ap.error("--seeds: a LABEL given twice")
        with user_errors("flatness-report", files=True):
            lines = seed_table(configs, args.paired)
        print("\n".join(lines))
        return
    if args.dir is None:
        ap.error("a run or sweep directory DIR, or --seeds LABEL=RUN[,RUN...]")
    if args.paired:
        ap.error("--paired goes with --seeds")
    with user_errors("flatness-report", files=True):
        out = report(args.dir, args.out)
    print(f"flatness-report: {out}/report.md and figures {', '.join(drawn(out))} (PNG, PDF)")


if __name__ == "__main__":
    main()
