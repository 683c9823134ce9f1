"""What several test modules share: a composed config and the stages run from it, as the
commands run them (parse once, hand plain settings down)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from hydra import compose, initialize_config_dir

from flatness.cli.config import (
    CONF_DIR,
    dataset_request_of,
    model_settings_of,
    register_configs,
    run_settings,
)
from flatness.data.build import build_dataset
from flatness.models.evaluation import evaluation_model as _evaluation_model
from flatness.training import train as _train

register_configs()


def compose_config(cache_dir: str | Path, *overrides: str):
    """``flatness/conf/config.yaml`` with ``overrides``, caching under ``cache_dir``."""
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=[f"paths.cache_dir={cache_dir}", *overrides])


def build(cfg, report_dir: Path | None = None):
    """The dataset of a composed config, built or found: ``(path, meta, cached)``."""
    return build_dataset(dataset_request_of(cfg), cfg.paths.cache_dir, report_dir)


def check_config(cfg):
    """The run settings of a composed config (raises ConfigError on a bad one)."""
    return run_settings(cfg)


def train(cfg, run_dir, progress: bool = True):
    """``flatness-train``'s job on a composed config; returns the summary."""
    return _train(run_settings(cfg), run_dir, progress)


def evaluation_model(cfg, verbose: bool = True):
    """The dataset and the PNN of a composed config, as ``flatness-model`` gets them."""
    settings = model_settings_of(cfg)
    path, _, _ = build(cfg)
    return _evaluation_model(path, settings, cfg.paths.cache_dir, verbose)


def model_settings(cfg):
    """``(PNNParams, QualitySettings)`` of a composed config."""
    s = model_settings_of(cfg)
    return s.pnn, s.quality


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
