"""The training loop: sample a batch, update, and now and then log, evaluate and checkpoint.

It knows nothing of the algorithm (an :class:`~flatness.objectives.Updater` of any loss),
of the data (a ``sample()`` callable, e.g. a TorchRL replay buffer's) or of the evaluation
(a callable from the update count to a metrics row): the same loop trains every algorithm.
Every scalar the updater returns (``loss_*`` terms and the loss's diagnostics) is averaged
over ``log_every`` updates into a ``metrics.csv`` row and sent to the TorchRL logger.

Example:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from flatness.objectives import build_algorithm
    >>> from flatness.runs import Metrics, RunDir
    >>> algo = {"name": "bc", "networks": {"hidden_sizes": [16]},
    ...         "loss": {"_target_": "torchrl.objectives.BCLoss"}}
    >>> _, updater = build_algorithm(algo, {"mean": [0.0] * 4, "std": [1.0] * 4}, 4)
    >>> obs, act = torch.randn(32, 4), torch.rand(32, 4) * 2 - 1
    >>> batch = TensorDict({"observation": obs, "action": act}, [32])
    >>> run = RunDir(tempfile.mkdtemp())
    >>> loop = Loop(updater, lambda: batch, ScheduleParams(steps=20, eval_every=10, log_every=10),
    ...             lambda step: {"step": step, "kind": "eval"}, run, lambda: {}, progress=False)
    >>> metrics = Metrics(run / "metrics.csv")
    >>> _ = loop.run(0, metrics)
    >>> [(r["kind"], r["step"]) for r in metrics.rows]
    [('train', 10), ('eval', 10), ('train', 20), ('eval', 20)]
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from flatness.objectives import NonFiniteError, Updater
from flatness.params import Params
from flatness.runs import Metrics, RunDir, save_checkpoint

HALT_ENV = "FLATNESS_HALT_AFTER"  # tests: die like a killed job right after this update


@dataclass
class ScheduleParams(Params):
    """``train.*``: the training budget and how often to log, evaluate and checkpoint."""

    steps: int = 30_000  # gradient updates (critic steps)
    eval_every: int = 1_000  # updates between evaluations in PNNEnv (the reward curve)
    checkpoint_every: int = 5_000  # updates between checkpoints (atomic; resume=true)
    log_every: int = 100  # updates between loss rows in metrics.csv
    in_memory: bool = True  # replay buffer over a RAM copy of the train split
    # a non-finite loss or gradient: "stop" (name the term and update, keep the last good
    # checkpoint) or "skip" (leave the parameters as they are, count the batch, go on)
    on_nonfinite: str = "stop"

    def check_values(self, key: str) -> None:
        for name in ("steps", "eval_every", "checkpoint_every", "log_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")
        if self.on_nonfinite not in ("stop", "skip"):
            raise self.error(key, "on_nonfinite", "must be 'stop' or 'skip'")


@dataclass
class Loop:
    """``schedule.steps`` updates of ``updater`` on batches from ``sample``.

    Args:
        updater: the algorithm's updater (its ``update`` returns the scalar terms, or None
            for a batch it skipped as non-finite).
        sample: returns one batch.
        schedule: the budget and the cadence (:class:`ScheduleParams`).
        evaluate: update count -> a metrics row (``kind="eval"``), e.g. a PNNEnv rollout.
        run: the run directory (``metrics.csv``, ``checkpoints/``).
        snapshot: what a checkpoint holds besides the update count and the metrics (the
            loss's and the updater's state, the random state, the config).
        logger: a TorchRL logger, or None.
    """

    updater: Updater
    sample: Callable[[], TensorDictBase]
    schedule: ScheduleParams
    evaluate: Callable[[int], dict[str, Any]]
    run_dir: RunDir
    snapshot: Callable[[], dict[str, Any]]
    logger: Any = None
    desc: str = "training"
    progress: bool = True

    def run(self, start: int, metrics: Metrics) -> float:
        """Updates ``start + 1 .. steps``, appending to ``metrics``; returns the seconds."""
        s = self.schedule
        halt = int(os.environ.get(HALT_ENV, "0") or 0)
        bar = progress_bar(s, start, self.desc, self.progress)
        last_eval = next(
            (r["eval_return"] for r in reversed(metrics.rows) if "eval_return" in r), None
        )
        sums: dict[str, torch.Tensor] = {}
        count, last_checkpoint, t0 = 0, start, time.perf_counter()
        for step in range(start + 1, s.steps + 1):
            try:
                out = self.updater.update(self.sample())
            except NonFiniteError as err:  # no checkpoint holds a non-finite value
                bar.close()
                err.checkpoint = (self.run_dir.checkpoint, last_checkpoint)
                raise
            if out is not None:
                count += 1
                for k, v in out.items():  # summed as tensors: no device sync per update
                    sums[k] = sums[k] + v if k in sums else v
            if step % s.log_every == 0:
                row = train_row(step, sums, count, self.updater.skipped)
                log_row(metrics, self.logger, row)
                sums, count = {}, 0
                shown = {k: f"{v:.3g}" for k, v in row.items() if k.startswith("loss_")}
                if last_eval is not None:
                    shown["eval"] = f"{last_eval:.1f}"
                bar.set_postfix(shown)
            if step % s.eval_every == 0 or step == s.steps:
                row = self.evaluate(step)
                last_eval = row.get("eval_return")
                log_row(metrics, self.logger, row)
            if step % s.log_every == 0 or step % s.eval_every == 0:
                metrics.write()
            if step % s.checkpoint_every == 0 or step == s.steps:
                state = {"step": step, **self.snapshot(), "metrics": metrics.rows}
                save_checkpoint(self.run_dir.checkpoint, state)
                last_checkpoint = step
            bar.update(1)
            if halt and step == halt:
                bar.close()
                metrics.write()
                os._exit(75)  # a kill, as far as the run directory can tell
        bar.close()
        metrics.write()
        return time.perf_counter() - t0


def progress_bar(schedule: ScheduleParams, start: int, desc: str, progress: bool) -> tqdm:
    """The training's progress bar (updates ``start`` .. ``schedule.steps``, on stderr)."""
    return tqdm(
        total=schedule.steps,
        initial=start,
        desc=desc,
        unit="upd",
        file=sys.stderr,
        disable=not progress,
        mininterval=1.0,
    )


def train_row(step: int, sums: dict[str, torch.Tensor], count: int, skipped: int) -> dict:
    """A ``kind=train`` row of ``metrics.csv``: the scalars summed over ``count`` updates,
    averaged, and the skipped batches so far."""
    row: dict[str, Any] = {"step": step, "kind": "train"}
    row.update({k: float(v) / count for k, v in sums.items()})
    if skipped:
        row["skipped_batches"] = skipped
    return row


def log_row(metrics: Metrics, logger: Any, row: dict[str, Any]) -> None:
    """Add ``row`` to ``metrics`` and send its scalars to the TorchRL logger (if any)."""
    metrics.add(row)
    if logger is not None:
        for k, v in row.items():
            if k not in ("step", "kind") and isinstance(v, int | float):
                logger.log_scalar(k, v, step=row["step"])
