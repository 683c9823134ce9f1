"""``flatness-report DIR``: figures, tables and a Markdown report of one run or a sweep
(what they show: :mod:`flatness.report`).

    flatness-report outputs/2026-12-13/10-00-00          # one run
    flatness-report outputs/multirun/2026-12-13/10-00-00 # a sweep (its job directories)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flatness.cli.common import user_errors
from flatness.report import drawn, report


def parser() -> argparse.ArgumentParser:
    """The command line of ``flatness-report``."""
    ap = argparse.ArgumentParser(
        prog="flatness-report", description="Figures, tables and a report of a run or a sweep."
    )
    ap.add_argument("dir", type=Path, help="a run directory or a multirun (sweep) directory")
    ap.add_argument("--out", type=Path, default=None, help="default: DIR/report")
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    with user_errors("flatness-report", files=True):
        out = report(args.dir, args.out)
    print(f"flatness-report: {out}/report.md and figures {', '.join(drawn(out))} (PNG, PDF)")


if __name__ == "__main__":
    main()
