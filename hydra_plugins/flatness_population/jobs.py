"""The Hydra side of ``hydra/launcher=population``: a thin adapter over
:mod:`flatness.training.population`.

:func:`launch` sets up every job of the multirun as Hydra's own launchers do (its run
directory, ``.hydra/config.yaml``, ``hydra.yaml``, ``overrides.yaml``), groups the jobs whose
configs differ only in :data:`flatness.training.population.GROUPED_KEYS`
(:func:`~flatness.training.population.groups_of`), and trains each group with
:func:`run_population` (:func:`flatness.training.population.train_population`) in this
process or, with ``n_jobs > 1``, in worker processes side by side. Every job's run directory then
holds what ``flatness-train`` leaves in it (``status.json`` included), so the sweep's
``sweep_status.json``, ``flatness-report`` and ``resume=true`` need no change.
"""

from __future__ import annotations

import copy
import logging
import os
import sys
import traceback
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import (
    JobReturn,
    JobStatus,
    _save_config,
    configure_log,
    filter_overrides,
    setup_globals,
)
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

log = logging.getLogger(__name__)


def _job(launcher, overrides: list[str], idx: int) -> tuple[DictConfig, DictConfig, str]:
    """One job set up as ``hydra.core.utils.run_job`` sets it up: ``(task config, full
    config, run directory)``, its ``.hydra`` files written."""
    config = launcher.hydra_context.config_loader.load_sweep_config(launcher.config, overrides)
    with open_dict(config):
        config.hydra.job.id = idx
        config.hydra.job.num = idx
    HydraConfig.instance().set_config(config)
    out = os.path.join(str(config.hydra.sweep.dir), str(config.hydra.sweep.subdir))
    with read_write(config.hydra.runtime), open_dict(config.hydra.runtime):
        config.hydra.runtime.output_dir = os.path.abspath(out)
    HydraConfig.instance().set_config(config)
    task_cfg = copy.deepcopy(config)
    with read_write(task_cfg), open_dict(task_cfg):
        del task_cfg["hydra"]
    OmegaConf.resolve(task_cfg)
    Path(out).mkdir(parents=True, exist_ok=True)
    if config.hydra.output_subdir is not None:
        hydra_output = Path(config.hydra.runtime.output_dir) / str(config.hydra.output_subdir)
        _save_config(task_cfg, "config.yaml", hydra_output)
        _save_config(copy.deepcopy(HydraConfig.instance().cfg), "hydra.yaml", hydra_output)
        _save_config(config.hydra.overrides.task, "overrides.yaml", hydra_output)
    return task_cfg, config, os.path.abspath(out)


def launch(launcher, job_overrides, initial_job_idx: int) -> list[JobReturn]:
    """Set up, group and train the jobs (see the module docstring)."""
    setup_globals()
    config = launcher.config
    configure_log(config.hydra.hydra_logging, config.hydra.verbose)
    Path(str(config.hydra.sweep.dir)).mkdir(parents=True, exist_ok=True)
    saved = HydraConfig.instance().cfg
    jobs = []
    try:
        for i, overrides in enumerate(job_overrides):
            jobs.append(_job(launcher, list(overrides), initial_job_idx + i))
    finally:
        HydraConfig.instance().cfg = saved
    from flatness.training.population import group_key, groups_of

    keys = [group_key(OmegaConf.to_container(task, resolve=True)) for task, _, _ in jobs]
    groups = groups_of(keys, launcher.max_members, launcher.n_jobs)
    log.info(f"Launching {len(jobs)} jobs as {len(groups)} population(s)")
    work = []
    for group in groups:
        members = [(jobs[i][0], jobs[i][2], list(jobs[i][1].hydra.overrides.task)) for i in group]
        shown = "; ".join(" ".join(filter_overrides(m[2])) for m in members)
        log.info(f"\tpopulation of {len(group)}: {shown}")
        work.append(members)
    if launcher.n_jobs > 1 and len(work) > 1:
        from joblib import Parallel, delayed

        threads = launcher.threads or 1
        Parallel(n_jobs=launcher.n_jobs, backend="loky")(
            delayed(run_population)(members, threads) for members in work
        )
    else:
        for members in work:
            run_population(members, launcher.threads)
    returns = []
    for task, full, _ in jobs:
        ret = JobReturn(
            overrides=list(full.hydra.overrides.task),
            cfg=task,
            hydra_cfg=full,
            working_dir=os.getcwd(),
            task_name=str(full.hydra.job.name),
            status=JobStatus.COMPLETED,  # a failed job says so in its status.json
        )
        ret.return_value = None
        returns.append(ret)
    return returns


def run_population(members: list[tuple[DictConfig, str, list[str]]], threads: int = 0) -> None:
    """Train one group's jobs as ``flatness-train`` trains each (its ``status.json``, its
    messages), those that can as one population."""
    import torch

    from flatness.cli.config import register_configs, run_settings
    from flatness.cli.train import fail, resume_without_run
    from flatness.runs import RunDir
    from flatness.training import summary_lines
    from flatness.training.population import train_population

    register_configs()
    if threads > 0:
        torch.set_num_threads(threads)
    settings, dirs, started = [], [], []
    for cfg, out, overrides in members:
        run = RunDir(out)
        if cfg.resume and not run.has_config():
            resume_without_run(run)
            continue
        run.write_status("running", overrides)
        try:
            settings.append(run_settings(cfg))
        except Exception as err:
            fail(run, overrides, err, traceback.format_exc(), multirun=True)
            continue
        dirs.append(out)
        started.append((run, overrides))
    results = train_population(settings, dirs, progress=sys.stderr.isatty())
    for (run, overrides), result in zip(started, results, strict=True):
        if isinstance(result, BaseException):
            tb = "".join(traceback.format_exception(result))
            fail(run, overrides, result, tb, multirun=True)
            continue
        run.write_status("complete", overrides)
        print(f"{run.path}:")
        for line in summary_lines(result):
            print(line)
