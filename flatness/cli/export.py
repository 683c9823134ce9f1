"""``flatness-export``: a trained policy as one self-contained TorchScript or ONNX file
(what the file holds and guarantees: :mod:`flatness.export`).

    flatness-export outputs/<run> --format onnx            # -> outputs/<run>/policy.onnx
    flatness-export outputs/<run> --format torchscript     # -> policy.torchscript.pt
    flatness-export outputs/<run> --format onnx --max-rate 5 1 2 0.005
    flatness-export outputs/<run> --max-rate none          # no rate limit, explicitly
"""

from __future__ import annotations

import argparse
import json

from flatness.cli.common import user_errors
from flatness.export import FORMATS, export


def parser() -> argparse.ArgumentParser:
    """The command line of ``flatness-export``."""
    ap = argparse.ArgumentParser(
        prog="flatness-export",
        description="A trained policy as one self-contained TorchScript or ONNX file.",
    )
    ap.add_argument("policy", help="a run directory (outputs/...) or its policy.pt")
    ap.add_argument("--format", choices=sorted(FORMATS), default="onnx")
    ap.add_argument("--output", help="the file to write (default: beside policy.pt)")
    ap.add_argument(
        "--max-rate",
        nargs="+",
        metavar="R",
        help="per-actuator limit of the change per sample, physical units, or 'none' "
        "(default: the logged limit stored with the policy)",
    )
    ap.add_argument(
        "--preset",
        type=float,
        nargs="+",
        metavar="P",
        help="the safe setpoints when no valid previous one is known "
        "(default: the logged preset stored with the policy)",
    )
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    with user_errors("flatness-export", files=True):
        out = export(args.policy, args.format, args.output, args.max_rate, args.preset)
    side = json.loads(out.with_name(out.name + ".json").read_text())
    print(
        f"flatness-export: wrote {out} and {out.name}.json; rate limit: "
        f"{side['max_rate'] or 'none'} ({side['max_rate_source']})"
    )


if __name__ == "__main__":
    main()
