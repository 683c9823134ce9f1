"""Training: from a checked config to a trained (or designed) controller in its run directory.

==============  ===========================================================================
``settings``    a run's whole config checked once (:func:`read_settings` → :class:`RunSettings`)
``loop``        the training loop (:class:`Loop`, ``train.*`` = :class:`ScheduleParams`)
``agent``       what a run trains or designs (:class:`Agent`, :class:`MPCAgent`, built by
                :func:`build_agent`) and the behaviour clone of a mill's logged controller
``job``         the main job: :func:`train` = :func:`start_job` → loop → :func:`finish_job`
``summary``     ``summary.json`` and the lines ``flatness-train`` prints of it
``policy``      the saved policy, ``policy.pt`` (:func:`save_policy`, :func:`load_policy`)
``population``  a sweep group trained as one population
                (:func:`~flatness.training.population.train_population`)
==============  ===========================================================================

May import: the ground floor, ``plant``, ``data``, ``models``, ``envs``, ``controllers``,
``objectives`` and ``evaluation``; never ``report``, ``export`` or ``cli`` (checked by
``tests/test_architecture.py``). Hydra never: the commands in ``flatness/cli`` compose the
config and hand a plain mapping to :func:`read_settings`.

The names below are imported on first use, so that ``flatness.training.policy`` (what an
export reads) loads without the main job's stages.
"""

from __future__ import annotations

import importlib

# name -> the module of this package that defines it
_NAMES = {
    "Agent": "agent",
    "MPCAgent": "agent",
    "behaviour_clone": "agent",
    "build_agent": "agent",
    "design_for_run": "agent",
    "Job": "job",
    "finish_job": "job",
    "run_job": "job",
    "start_job": "job",
    "train": "job",
    "HALT_ENV": "loop",
    "Loop": "loop",
    "ScheduleParams": "loop",
    "log_row": "loop",
    "progress_bar": "loop",
    "train_row": "loop",
    "load_policy": "policy",
    "policy_info": "policy",
    "save_policy": "policy",
    "LoggerSettings": "settings",
    "RunSettings": "settings",
    "check_resume": "settings",
    "flat_config": "settings",
    "read_settings": "settings",
    "resolve_device": "settings",
    "make_summary": "summary",
    "summary_lines": "summary",
}
__all__ = sorted(_NAMES)


def __getattr__(name: str):
    if name in _NAMES:
        value = getattr(importlib.import_module(f"{__name__}.{_NAMES[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_NAMES))
