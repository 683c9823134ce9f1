"""What several test modules share beyond :mod:`flatness.cli.compose` (the composed config,
its dataset and its evaluation model): ``flatness-train``'s job on a composed config, in this
process or as the command in a fresh interpreter."""

from __future__ import annotations

import subprocess
import sys

from flatness.cli.config import run_settings
from flatness.training import train as _train


def train(cfg, run_dir, progress: bool = True):
    """``flatness-train``'s job on a composed config; returns the summary."""
    return _train(run_settings(cfg), run_dir, progress)


def cli(*args, cwd=None, env=None, timeout=300):
    """``flatness-train`` with ``args`` in a fresh interpreter; the completed process."""
    return subprocess.run(
        [sys.executable, "-m", "flatness.cli.train", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env=env,
    )
