"""The main job: dataset → evaluation model → algorithm → training → comparison with PI.

:func:`train` runs the stages of a checked :class:`~flatness.training.settings.RunSettings`,
each a plain function of its own module:

1. the dataset, built or found (:func:`flatness.data.build.dataset_for_run`);
2. the evaluation model, fitted or found (:func:`flatness.models.dynamics.evaluation_model`);
3. the loss and its updater (:func:`flatness.objectives.build_algorithm`) and the replay
   buffer of the train split (:func:`flatness.data.replay.make_replay_buffer`), in an
   :class:`~flatness.training.agent.Agent`;
4. the training loop (:class:`flatness.training.loop.Loop`) with an evaluation in the
   learned model every ``train.eval_every`` updates (the same initial states and noise each
   time: the paper's reward curve) and checkpoints (``resume=true`` reproduces the
   uninterrupted run);
5. the final comparison with the factory PI in the learned model and, when the data is the
   simulated mill, on MillEnv, the ground truth (:class:`flatness.evaluation.Evaluator`);
6. ``policy.pt`` and ``summary.json`` in the run directory (:mod:`flatness.runs`).

:func:`start_job` and :func:`finish_job` are a run's two ends, so that the loop between
them can be a lone run's (:func:`run_job`) or a population's
(:mod:`flatness.training.population`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from flatness.data.build import dataset_for_run
from flatness.data.dataset import load_dataset
from flatness.data.limits import operating_limits
from flatness.data.validate import report_lines
from flatness.envs import steady_windows
from flatness.evaluation import Evaluator
from flatness.evaluation.verdict import DETUNE_RATE
from flatness.models.dynamics import evaluation_model
from flatness.runs import (
    METRICS,
    POLICY,
    SUMMARY,
    Metrics,
    RunDir,
    close_logger,
    make_logger,
)
from flatness.schema import ConfigError
from flatness.training.agent import behaviour_clone, build_agent, resume_checkpoint
from flatness.training.settings import RunSettings
from flatness.training.summary import make_summary


def train(settings: RunSettings, run_dir: str | Path, progress: bool = True) -> dict[str, Any]:
    """The whole job; returns the summary (also written to ``summary.json``)."""
    return run_job(start_job(settings, run_dir, progress), progress)


def run_job(job: Job, progress: bool = True) -> dict[str, Any]:
    """A started run's training (alone; a designed controller has none) and its end;
    returns the summary."""
    return finish_job(job, job.agent.fit(job, progress), progress)


@dataclass
class Job:
    """One run between its start (:func:`start_job`: everything up to the training loop)
    and its end (:func:`finish_job`: the comparison, ``policy.pt``, ``summary.json``), so
    that the loop itself can be a lone run's (:func:`train`) or a population's
    (:mod:`flatness.training.population`)."""

    settings: RunSettings
    run: RunDir
    path: Path
    td: Any
    meta: dict[str, Any]
    model: Any
    model_metrics: Any
    model_info: Any
    agent: Any
    evaluator: Evaluator
    logger: Any
    metrics: Metrics
    start: int  # the update the loop starts after (a resumed run's checkpoint)
    t_start: float

    def curve_row(self, step: int) -> dict[str, Any]:
        """The learning curve's row after ``step`` updates."""
        return self.evaluator.curve_row(self.agent.policy(), step)

    def snapshot(self) -> dict[str, Any]:
        """What a checkpoint holds besides the update count and the metrics."""
        return {"config": self.settings.config, **self.agent.state()}


def start_job(settings: RunSettings, run_dir: str | Path, progress: bool = True) -> Job:
    """A run up to its training loop: config.yaml, the dataset, the evaluation model, the
    algorithm (restored from its checkpoint with ``resume=true``) and the learning curve's
    first point."""
    t_start = time.perf_counter()
    run = RunDir(run_dir)
    checkpoint = resume_checkpoint(settings, run)
    run.write_config(yaml.safe_dump(settings.config, sort_keys=False))
    path, td, meta = open_dataset(settings, run, progress)
    model, model_metrics, model_info = evaluation_model(
        path, settings.model, settings.cache_dir, progress, loaded=(td, meta)
    )
    agent = build_agent(settings, path, td, meta, model, progress)
    request = settings.dataset
    coil_length = request.data.get("coil_length", 0)
    evaluator = Evaluator(
        model, td, meta, settings.eval, request.controller, request.mill, coil_length
    )
    log = settings.logger
    logger = make_logger(log.backend, log.project, log.kwargs or {}, run.path)
    metrics, start = Metrics(run / METRICS), 0
    if checkpoint is not None:
        agent.restore(checkpoint)
        metrics, start = Metrics(run / METRICS, checkpoint["metrics"]), checkpoint["step"]
    else:
        metrics.add(evaluator.curve_row(agent.policy(), 0))
    return Job(
        settings,
        run,
        path,
        td,
        meta,
        model,
        model_metrics,
        model_info,
        agent,
        evaluator,
        logger,
        metrics,
        start,
        t_start,
    )


def finish_job(job: Job, seconds: dict[str, float], progress: bool = True) -> dict[str, Any]:
    """The end of a run: the behaviour clone where the data wants one, the final
    comparison, ``policy.pt``, the traces and ``summary.json`` (``seconds``: what the agent's
    ``fit`` spent, ``{"training": ...}`` or ``{"design": ...}``); returns the summary."""
    settings, run, agent, evaluator = job.settings, job.run, job.agent, job.evaluator
    clone, clone_note = behaviour_clone(settings, job.td, job.meta, evaluator, progress)
    info = policy_provenance(settings, run, job.meta, job.td, agent.steps)
    limits = info["limits"]  # the export's rate limit: the policy as a mill would run it
    limited = agent.policy(limits["max_rate"]) if limits else None
    # a detuned start, as the verdict may advise it: the export's rate limit halved
    detuned_rate = [r * DETUNE_RATE for r in limits["max_rate"]] if limits else None
    detuned = agent.policy(detuned_rate) if limits else None
    teacher = agent.teacher_policy()  # algo.teacher: the MPC beside its distilled actor
    final, traces, curve_pi = evaluator.final(agent.policy(), clone, limited, teacher, detuned)
    if clone_note:
        final["clone_note"] = clone_note
    if traces:
        run.write_traces(traces)
    agent.save_policy(run / POLICY, info, job.meta)
    trace_info = evaluator.trace_info(traces) if traces else None
    summary = make_summary(
        settings,
        run,
        job.path,
        (job.model_metrics, job.model_info),
        job.metrics,
        agent.made(),
        (final, curve_pi, trace_info),
    )
    if (summary.get("verdict") or {}).get("detune_rate") and limits:
        summary["verdict"]["detune_max_rate"] = detuned_rate  # the detuned export's limit
    summary["seconds"] = {"total": time.perf_counter() - job.t_start, **seconds}
    run.write_json(SUMMARY, summary)
    close_logger(job.logger)
    return summary


def open_dataset(settings: RunSettings, run: RunDir, progress: bool):
    """The run's dataset, built or found, opened once: ``(path, td, meta)``. Prints what
    validation found (also for a reused entry) when ``progress``."""
    path, _, cached = dataset_for_run(settings.dataset, settings.cache_dir, run.path)
    td, meta = load_dataset(path)
    if progress:
        for line in report_lines(meta["validation"], cached=cached):
            print(line)
    ep = settings.eval
    if ep.protocol == "steady":
        # the data must support the headline protocol: checked before the model is fitted
        steady_windows(td, meta, ep.split, ep.steady_start, ep.steady_horizon)
    n_train = meta["split_transitions"]["train"]
    clone = settings.clone if settings.dataset.controller is None else None  # used: a mill's
    for key, algo in (("algo", settings.algo), ("clone", clone)):
        batch_size = algo.batch_size if algo is not None else 0  # a designed one samples none
        if batch_size > n_train:
            raise ConfigError(
                f"{key}.batch_size={batch_size} is larger than the {n_train} train transitions "
                f"of the dataset; lower {key}.batch_size or use more data (data.num_coils)"
            )
    return path, td, meta


def policy_provenance(
    settings: RunSettings, run: RunDir, meta: dict[str, Any], td, steps: int
) -> dict[str, Any]:
    """The provenance stored in ``policy.pt`` (``steps``: the updates the policy is made of,
    0 for a designed one), with the log's operating limits (absolute setpoints, or those an
    increment sets): the rate limit, preset and observation ranges an export starts from."""
    limits = operating_limits(td, meta, settings.dataset.validation.flatness_limit)
    return {
        "algo": settings.algo.name,
        "seed": settings.seed,
        "steps": steps,
        "run_dir": str(run.path),
        "mdp": meta["mdp"],
        "dataset_hash": meta.get("content_hash"),
        "limits": limits,
    }
