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
"""

from __future__ import annotations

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


@hydra_command
def main(cfg: DictConfig) -> None:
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


if __name__ == "__main__":
    main()
