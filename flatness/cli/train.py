"""``flatness-train``: the main job (Hydra entry point).

    flatness-train                                    # SQL on the embedded default
    flatness-train algo=cql seed=3                    # a baseline, another seed
    flatness-train experiment=smoke                   # end to end in well under a minute
    flatness-train -m experiment=paper_fig3b hydra/launcher=local   # a sweep, in parallel
    flatness-train resume=true hydra.run.dir=outputs/2026-12-13/10-00-00   # continue a run

What the job does is :func:`flatness.training.train`; what it leaves in the run directory
is :mod:`flatness.runs`. In a sweep a failing job records its error in its
``status.json`` and the others go on; the sweep directory's ``sweep_status.json`` says
which jobs failed (:class:`SweepStatus`).

A run explains itself: at its end it writes ``report/report.md`` and its figures into the
run directory (:func:`flatness.report.report`, what ``flatness-report DIR`` makes;
``report=false`` skips it; a sweep's report is ``flatness-report`` on the sweep directory),
and its last line names the report. What it prints also goes to Hydra's job log
(``train.log`` in the run directory, through Python ``logging``); the progress bars stay on
the terminal.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys
import traceback
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig

from flatness.cli.common import EXIT_NUMERICAL, error_kind, hydra_command
from flatness.cli.config import run_settings
from flatness.data.historian import DataError
from flatness.objectives import NonFiniteError
from flatness.runs import RunDir, write_sweep_status
from flatness.schema import ConfigError
from flatness.training import summary_lines, train


class SweepStatus(Callback):
    """Hydra callback: at the end of a sweep, ``sweep_status.json`` lists every job's state."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep = Path(config.hydra.sweep.dir)
        result = write_sweep_status(sweep)
        print(f"sweep {sweep}: {result['complete']} of {len(result['jobs'])} jobs complete")
        for j in result["jobs"]:
            if j["status"] != "complete":
                print(f"  FAILED {j['dir']} {' '.join(j['overrides'] or [])}: {j['error']}")


def _failure(err: BaseException) -> tuple[str, int | None]:
    """The status message of a failed job and its exit code (None: re-raise)."""
    if isinstance(err, ConfigError | DataError):
        prefix, code = error_kind(err)
        return f"{prefix or 'data error: '}{err}", code
    if isinstance(err, NonFiniteError):
        path, step = getattr(err, "checkpoint", (None, 0))
        if step:
            where = (
                f"the last good checkpoint, {path} (update {step}), is kept: resume=true "
                "continues from it"
            )
        else:
            where = "no checkpoint was written before it"
        return f"numerical failure: {err}; {where}", EXIT_NUMERICAL
    return f"{type(err).__name__}: {err}", None


def resume_without_run(run: RunDir) -> None:
    """resume=true where no run was ever started: take Hydra's fresh directory away again
    and say what to do."""
    # no run was ever started here (its config.yaml comes first, before any checkpoint):
    # Hydra has just made this directory; take it away again rather than leave a stray
    run.remove_if_fresh()
    print(
        f"flatness-train: config error: resume=true but {run.path} holds no run to "
        "continue (no config.yaml, no checkpoints); point hydra.run.dir at the run "
        "directory, or start it afresh without resume=true",
        file=sys.stderr,
    )


def fail(
    run: RunDir, overrides: list[str], err: BaseException, tb: str, multirun: bool
) -> int | None:
    """Record a failed job in its ``status.json`` (the traceback too where it is not a user
    error) and say so, except for a lone run's own bug, which the caller re-raises; returns
    its exit code (None: not a user error)."""
    message, code = _failure(err)
    extra = {} if code is not None else {"traceback": tb}
    run.write_status("failed", overrides, error=message, **extra)
    if code is not None or multirun:
        print(
            f"flatness-train: {message}"
            if code is not None
            else f"flatness-train: job {run.path} failed: {message}",
            file=sys.stderr,
        )
    return code


class _Tee(io.TextIOBase):
    """The terminal's stdout, each complete line also logged to ``log`` (the job's log)."""

    def __init__(self, out, log: logging.Logger):
        self.out, self.log, self.pending = out, log, ""

    def write(self, text: str) -> int:
        self.out.write(text)
        lines = (self.pending + text).split("\n")
        self.pending = lines.pop()
        for line in lines:
            self.log.info(line)
        return len(text)

    def flush(self) -> None:
        self.out.flush()

    def close_pending(self) -> None:
        if self.pending:
            self.log.info(self.pending)
            self.pending = ""


def _job_log() -> logging.Logger:
    """A logger writing to Hydra's job log file only (``<run dir>/train.log``): the lines
    are on the terminal already."""
    log = logging.getLogger("flatness.train")
    log.setLevel(logging.INFO)
    log.propagate = False
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler) and handler not in log.handlers:
            log.addHandler(handler)
    return log


def _write_report(run: RunDir) -> None:
    """The run's report and figures; a failure leaves the run complete and says how to
    make the report again."""
    from flatness.report import drawn, report

    try:
        out = report(run.path)
    except Exception as err:  # the run is complete; its report is not the run
        print(
            f"flatness-train: warning: the report could not be written ({type(err).__name__}: "
            f"{err}); make it with flatness-report {run.path}",
            file=sys.stderr,
        )
        return
    figures = drawn(out)
    print(f"report: {out / 'report.md'} ({len(figures)} figures: {', '.join(figures)})")


@hydra_command
def main(cfg: DictConfig) -> None:
    tee = _Tee(sys.stdout, _job_log())
    with contextlib.redirect_stdout(tee):
        try:
            _main(cfg)
        finally:
            tee.close_pending()


def _main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    run = RunDir(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    overrides = list(hc.overrides.task)
    if cfg.resume and not run.has_config():
        resume_without_run(run)
        if not multirun:
            sys.exit(2)
        return
    run.write_status("running", overrides)
    try:
        summary = train(run_settings(cfg), run.path)
    except Exception as err:
        code = fail(run, overrides, err, traceback.format_exc(), multirun)
        if code is None and not multirun:
            raise
        if not multirun:
            sys.exit(code)
        return
    run.write_status("complete", overrides)
    for line in summary_lines(summary):
        print(line)
    if cfg.get("report", True) and not multirun:
        _write_report(run)


if __name__ == "__main__":
    main()
