"""The shipped config composed in code, and the stages of a composed config: what a command
does between its command line and its stage, for the benchmarks, the tests and a notebook.

    from flatness.cli.compose import build_and_load, compose_config, evaluation_model_of

    cfg = compose_config("experiment=smoke", "mdp=history", cache_dir="/tmp/cache")
    path, td, meta = build_and_load(cfg)                   # the dataset flatness-data builds
    model, metrics, info = evaluation_model_of(cfg, (path, td, meta))  # flatness-model's

The config is composed and checked as the commands compose and check it (the schemas and
the translations of :mod:`flatness.cli.config`), and the work is the stages' own
(:func:`flatness.data.build.build_dataset`, :func:`flatness.models.dynamics.evaluation_model`),
so what is built here is what a command builds, and lands in (or is found in) the same cache
entries. A run's checked settings are :func:`flatness.cli.config.run_settings` of the
composed config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig
from tensordict import TensorDictBase

from flatness.cli.config import (
    CONF_DIR,
    dataset_request_of,
    model_settings_of,
    plain,
    register_configs,
)
from flatness.data.build import build_dataset
from flatness.data.dataset import load_dataset
from flatness.models.dynamics import evaluation_model
from flatness.schema import ConfigError


def compose_config(
    *overrides: str, cache_dir: str | Path | None = None, hydra_config: bool = False
) -> DictConfig:
    """``flatness/conf/config.yaml`` with ``overrides`` (as on a command line:
    ``"mdp=history"``, ``"data.num_coils=20"``), checked against the schemas.

    ``cache_dir`` sets ``paths.cache_dir`` (None: the config's own, ``outputs/cache`` under
    the working directory); ``hydra_config`` keeps the ``hydra`` node (the launcher, the run
    and sweep directories) that a command sees.
    """
    register_configs()
    where = [] if cache_dir is None else [f"paths.cache_dir={cache_dir}"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=[*where, *overrides], return_hydra_config=hydra_config)


def shipped_algo(name: str) -> dict[str, Any]:
    """The shipped ``flatness/conf/algo/<name>.yaml`` as ``algo=<name>`` composes it (the
    schema with the code's defaults, the shipped file it builds on, its own keys), as a plain
    mapping, e.g. for :func:`flatness.objectives.build_algorithm` in a notebook."""
    shipped = sorted(p.stem for p in Path(CONF_DIR, "algo").glob("*.yaml"))
    if name not in shipped:
        raise ConfigError(f"algo {name!r} is not shipped; choose one of {shipped}")
    return plain(compose_config(f"algo={name}").algo)


def build(cfg: DictConfig, report_dir: Path | None = None) -> tuple[Path, dict[str, Any], bool]:
    """The dataset of a composed config, built or found under ``paths.cache_dir``:
    ``(path, meta, cached)``. ``report_dir``: where the validation report is saved when
    validation stops the build."""
    return build_dataset(dataset_request_of(cfg), cfg.paths.cache_dir, report_dir)


def build_and_load(cfg: DictConfig) -> tuple[Path, TensorDictBase, dict[str, Any]]:
    """The dataset of a composed config, built or found, and opened: ``(path, td, meta)``."""
    path, _, _ = build(cfg)
    td, meta = load_dataset(path)
    return path, td, meta


def evaluation_model_of(
    cfg: DictConfig,
    dataset: tuple[Path, TensorDictBase, dict[str, Any]] | None = None,
    verbose: bool = True,
) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """The evaluation model of a composed config (``model.*``, checked before any work) on
    its dataset, fitted or found under ``paths.cache_dir``: ``(model, metrics, info)``.
    ``dataset``: ``(path, td, meta)`` of :func:`build_and_load` when it is open already (else
    it is built or found first); ``verbose``: the fit's progress bar on stderr."""
    settings = model_settings_of(cfg)
    if dataset is None:
        path, loaded = build(cfg)[0], None
    else:
        path, td, meta = dataset
        loaded = td, meta
    return evaluation_model(path, settings, cfg.paths.cache_dir, verbose, loaded)
