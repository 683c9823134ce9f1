"""The run directory: the one owner of its files and their formats.

A training run (``flatness-train``; Hydra picks the directory) holds:

==========================  =============================================================
``config.yaml``             the resolved config (what a resumed run must match)
``status.json``             ``running`` / ``complete`` / ``failed`` (+ error), the overrides
``metrics.csv``             one row per loss log (``kind=train``) or evaluation (``eval``)
``checkpoints/last.pt``     the newest checkpoint (atomic, SHA-256 checked); ``previous.pt``
``policy.pt``               the policy (:mod:`flatness.training.policy`)
``summary.json``            what the run measured (:func:`flatness.training.train`)
``eval_traces.npz``         the traced episodes of the final comparison
``dataset.json``            the dataset used: path, content hash, config key
``validation_report.json``  what validation found in the log
``logs/``                   the TorchRL logger's files (``flatness/conf/logger``)
==========================  =============================================================

A sweep directory holds one run directory per job and ``sweep_status.json``. Training
writes these files through :class:`RunDir`, and :mod:`flatness.report` reads them through
it, so a format changes in one place.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from flatness.cache import replace_atomically, write_json_atomic
from flatness.schema import ConfigError

CONFIG = "config.yaml"
STATUS = "status.json"
METRICS = "metrics.csv"
CHECKPOINTS = "checkpoints"
POLICY = "policy.pt"
SUMMARY = "summary.json"
TRACES = "eval_traces.npz"
DATASET = "dataset.json"
VALIDATION = "validation_report.json"
LOGS = "logs"
SWEEP_STATUS = "sweep_status.json"
CHECKPOINT_FORMAT = "flatness-checkpoint-1"
LAST_CHECKPOINT, PREVIOUS_CHECKPOINT = "last.pt", "previous.pt"
# the files a finished run lists in its summary
RUN_FILES = (CONFIG, METRICS, POLICY, SUMMARY, CHECKPOINTS, TRACES, DATASET, VALIDATION)


class RunDir:
    """One run directory: paths, and reading and writing its files.

    Example:
        >>> import tempfile
        >>> run = RunDir(tempfile.mkdtemp())
        >>> run.write_status("complete", overrides=["seed=3"])
        >>> run.status()["status"], run.overrides()
        ('complete', ['seed=3'])
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINTS / LAST_CHECKPOINT

    def files(self) -> dict[str, str]:
        return {name: str(self.path / name) for name in RUN_FILES}

    # -------------------------------------------------------------------------- writing
    def write_config(self, yaml_text: str) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / CONFIG).write_text(yaml_text)

    def write_status(self, status: str, overrides: list[str] | None = None, **extra: Any) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        entry = {"status": status, "overrides": list(overrides or []), "time": time.time()}
        write_json_atomic(self.path / STATUS, {**entry, **extra})

    def write_json(self, name: str, obj: Any) -> None:
        write_json_atomic(self.path / name, obj)

    def write_traces(self, traces: dict[str, torch.Tensor]) -> None:
        import numpy as np

        arrays = {k: v.numpy() for k, v in traces.items()}
        np.savez_compressed(self.path / TRACES, **arrays)

    # -------------------------------------------------------------------------- reading
    def has_config(self) -> bool:
        return (self.path / CONFIG).is_file()

    def has_summary(self) -> bool:
        return (self.path / SUMMARY).is_file()

    def summary(self) -> dict[str, Any]:
        return json.loads((self.path / SUMMARY).read_text())

    def status(self) -> dict[str, Any]:
        path = self.path / STATUS
        return json.loads(path.read_text()) if path.is_file() else {}

    def overrides(self) -> list[str]:
        return list(self.status().get("overrides") or [])

    def metrics(self) -> pd.DataFrame:
        return pd.read_csv(self.path / METRICS)

    def eval_curve(self) -> pd.Series:
        """The evaluation returns of ``metrics.csv``, indexed by update."""
        m = self.metrics()
        return m[m["kind"] == "eval"].set_index("step")["eval_return"]

    def traces(self) -> dict[str, Any] | None:
        import numpy as np

        path = self.path / TRACES
        return dict(np.load(path)) if path.is_file() else None

    def remove_if_fresh(self) -> None:
        """Remove what Hydra put in a run directory it has just made (``.hydra/``, the
        job's log), and the directory itself if that leaves it empty; nothing else."""
        hydra_dir = self.path / ".hydra"
        for f in list(hydra_dir.glob("*.yaml")) + list(self.path.glob("*.log")):
            f.unlink(missing_ok=True)
        for d in (hydra_dir, self.path):
            try:
                d.rmdir()  # only an empty directory goes
            except OSError:
                pass


def find_runs(root: str | os.PathLike) -> list[RunDir]:
    """``root`` itself if it is a finished run, else its job directories that hold a summary."""
    root = Path(root)
    if (root / SUMMARY).is_file():
        return [RunDir(root)]
    return [RunDir(p.parent) for p in sorted(root.glob(f"*/{SUMMARY}"), key=str)]


def write_sweep_status(sweep: str | os.PathLike) -> dict[str, Any]:
    """``sweep_status.json``: every job's state at the end of a sweep; returns it."""
    sweep = Path(sweep)
    jobs = []
    for status_file in sorted(sweep.glob(f"*/{STATUS}")):
        entry = json.loads(status_file.read_text())
        jobs.append(
            {
                "dir": str(status_file.parent),
                "status": entry.get("status"),
                "overrides": entry.get("overrides"),
                "error": entry.get("error"),
            }
        )
    failed = [j for j in jobs if j["status"] != "complete"]
    result = {"jobs": jobs, "complete": len(jobs) - len(failed), "failed": len(failed)}
    write_json_atomic(sweep / SWEEP_STATUS, result)
    return result


# ------------------------------------------------------------------------------ metrics
class Metrics:
    """``metrics.csv``: one row per loss log or evaluation, rewritten atomically."""

    def __init__(self, path: Path, rows: list[dict[str, Any]] | None = None) -> None:
        self.path, self.rows = Path(path), list(rows or [])

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)

    def write(self) -> None:
        frame = pd.DataFrame(self.rows)
        replace_atomically(self.path, lambda tmp: frame.to_csv(tmp, index=False))

    def evaluations(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("kind") == "eval"]


# -------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` to ``path`` atomically, the one before it kept as ``previous.pt``.

    The file holds the serialised state and its SHA-256, so a truncated or altered file is
    recognised on load (:func:`load_checkpoint`) instead of resuming from bad numbers.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    payload = buffer.getvalue()
    blob = {
        "format": CHECKPOINT_FORMAT,
        "sha256": hashlib.sha256(payload).hexdigest(),
        "payload": torch.frombuffer(bytearray(payload), dtype=torch.uint8),
    }

    def write(tmp: Path) -> None:
        torch.save(blob, tmp)
        if path.exists():  # a kill from here to the rename leaves previous.pt to resume from
            os.replace(path, path.with_name(PREVIOUS_CHECKPOINT))

    replace_atomically(path, write)


def read_checkpoint(path: Path) -> dict[str, Any]:
    """One checkpoint file, checked against its hash (``weights_only``: nothing executes)."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError("not a flatness checkpoint")
    payload = blob["payload"].numpy().tobytes()
    if hashlib.sha256(payload).hexdigest() != blob["sha256"]:
        raise ValueError("its content does not match its SHA-256 (altered or damaged)")
    return torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """The newest readable checkpoint: ``path`` (``last.pt``), else ``previous.pt``.

    A damaged ``last.pt`` is reported on stderr, naming the file and what is wrong, and the
    run resumes from the one before; if neither can be read, a ConfigError names both.
    """
    problems = []
    for candidate in (path, path.with_name(PREVIOUS_CHECKPOINT)):
        if not candidate.is_file():
            problems.append(f"{candidate}: missing")
            continue
        try:
            state = read_checkpoint(candidate)
        except Exception as err:  # truncated zip, wrong hash, not a checkpoint, ...
            problems.append(f"{candidate}: {type(err).__name__}: {err}")
            continue
        if problems:
            print(
                f"flatness-train: warning: {problems[0]}; resuming from {candidate} "
                f"(update {state['step']})",
                file=sys.stderr,
            )
        return state
    raise ConfigError(
        "resume=true but no checkpoint of this run can be read ("
        + "; ".join(problems)
        + "); point hydra.run.dir at the run to continue, or start it afresh"
    )


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    """The random state a checkpoint keeps: torch's global one and the replay generator."""
    state = {"torch": torch.get_rng_state(), "replay": generator.get_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any], generator: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    generator.set_state(state["replay"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ------------------------------------------------------------------------------- logger
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "none")


def make_logger(backend: str, project: str, kwargs: dict[str, Any], run_dir: Path):
    """The TorchRL logger ``backend`` writing under ``<run dir>/logs`` (None for "none")."""
    if backend not in LOGGERS:
        raise ConfigError(f"logger.backend must be one of {LOGGERS}, got {backend!r}")
    if backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    kwargs = dict(kwargs or {})
    hint = f"logger={backend} needs its package: pip install -e '.[{backend}]'"
    if backend == "mlflow" and "tracking_uri" in kwargs:  # a server; get_logger sets a file URI
        try:
            from torchrl.record.loggers.mlflow import MLFlowLogger

            return MLFlowLogger(exp_name=project, **kwargs)
        except ImportError as err:
            raise ConfigError(f"{hint} ({err})") from err
    extra = {
        "wandb": {"wandb_kwargs": {"project": project, "dir": str(run_dir), **kwargs}},
        "mlflow": {"mlflow_kwargs": kwargs},
    }.get(backend, {})
    try:
        return get_logger(
            backend, logger_name=str(Path(run_dir) / LOGS), experiment_name=project, **extra
        )
    except ImportError as err:
        raise ConfigError(f"{hint} ({err})") from err


def close_logger(logger: Any) -> None:
    """Close a logger's experiment where it has one; a logger that cannot close cleanly
    must not fail the run."""
    experiment = getattr(logger, "experiment", None)
    if experiment is not None and hasattr(experiment, "close"):
        try:
            experiment.close()
        except Exception:
            pass
