"""Training: from a checked config to a trained (or designed) controller in its run directory.

============  ===============================================================================
``settings``  a run's whole config checked once (:func:`read_settings` → :class:`RunSettings`)
``loop``      the training loop (:class:`Loop`, ``train.*`` = :class:`ScheduleParams`)
``agent``     what a run trains or designs (:class:`Agent`, :class:`MPCAgent`) and the
              behaviour clone of a mill's logged controller
``job``       the main job: :func:`train` = :func:`start_job` → loop → :func:`finish_job`
``summary``   ``summary.json`` and the lines ``flatness-train`` prints of it
``policy``    the saved policy, ``policy.pt`` (:func:`save_policy`, :func:`load_policy`)
``population``  a sweep group trained as one population (:func:`train_population`)
============  ===============================================================================

May import: the ground floor, ``plant``, ``data``, ``models``, ``envs``, ``objectives`` and
``evaluation``; never ``report``, ``export`` or ``cli`` (checked by
``tests/test_architecture.py``). Hydra never: the commands in ``flatness/cli`` compose the
config and hand a plain mapping to :func:`read_settings`.
"""

from flatness.training.agent import Agent, DesignedMPC, MPCAgent, behaviour_clone, design_mpc
from flatness.training.job import Job, finish_job, run_job, start_job, train
from flatness.training.loop import (
    HALT_ENV,
    Loop,
    ScheduleParams,
    log_row,
    progress_bar,
    train_row,
)
from flatness.training.policy import load_policy, policy_info, save_policy
from flatness.training.settings import (
    LoggerSettings,
    RunSettings,
    check_resume,
    flat_config,
    read_settings,
    resolve_device,
)
from flatness.training.summary import make_summary, summary_lines

__all__ = [
    "HALT_ENV",
    "Agent",
    "DesignedMPC",
    "Job",
    "LoggerSettings",
    "Loop",
    "MPCAgent",
    "RunSettings",
    "ScheduleParams",
    "behaviour_clone",
    "check_resume",
    "design_mpc",
    "finish_job",
    "flat_config",
    "load_policy",
    "log_row",
    "make_summary",
    "policy_info",
    "progress_bar",
    "read_settings",
    "resolve_device",
    "run_job",
    "save_policy",
    "start_job",
    "summary_lines",
    "train",
    "train_row",
]
