"""Structured-config schemas registered with Hydra's ConfigStore.

Hydra composes ``conf/`` on top of these dataclasses, so an unknown key or a value of
the wrong type is rejected with the key's name before any work starts; the parameter
dataclasses (:class:`~flatness.plant.MillParams`, :class:`~flatness.plant.PIParams`)
then check the values themselves. Every default lives in the code, once.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Any

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig

from flatness import schema
from flatness.data.historian import HistorianSpec
from flatness.data.validate import ValidationParams
from flatness.evaluate import EvalParams
from flatness.models.cache import QualitySettings
from flatness.models.pnn import PNNParams
from flatness.objectives.recipes import OptimSettings, TrainSettings
from flatness.params import Params
from flatness.plant.mill import MillParams
from flatness.plant.pi import PIParams

# The Hydra configs beside the package (DESIGN.md layout); an absolute path, so that the
# console scripts find them whatever the working directory and the kind of install.
CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


@dataclass
class SplitConfig:
    train: float = 0.8
    val: float = 0.1
    test: float = 0.1


@dataclass
class SyntheticDataConfig:
    """``conf/data/synthetic.yaml``: the simulated mill under PI control."""

    source: str = "synthetic"
    num_coils: int = 100
    coil_length: int = 1000
    batch_coils: int | None = None
    seed: int = 0
    coil_gap_s: float = 60.0
    split: SplitConfig = field(default_factory=SplitConfig)
    validation: ValidationParams = field(default_factory=ValidationParams)
    mill: MillParams = field(default_factory=MillParams)
    controller: PIParams = field(default_factory=PIParams)


_SPEC = HistorianSpec()


@dataclass
class HistorianDataConfig:
    """``conf/data/historian.yaml``: a mill's own log files (see flatness.data.historian)."""

    source: str = "historian"
    path: str = MISSING
    format: str = "auto"
    columns: dict[str, str | None] = field(default_factory=lambda: dict(_SPEC.columns))
    units: dict[str, float] = field(default_factory=lambda: dict(_SPEC.units))
    csv_sep: str = _SPEC.csv_sep
    csv_decimal: str = _SPEC.csv_decimal
    csv_encoding: str = _SPEC.csv_encoding
    chunk_rows: int = _SPEC.chunk_rows
    seed: int = 0
    split: SplitConfig = field(default_factory=SplitConfig)
    validation: ValidationParams = field(default_factory=ValidationParams)


@dataclass
class MDPConfig:
    """``conf/mdp/*.yaml``: how transitions are built from the log."""

    name: str = "paper"
    action: str = "absolute"  # or "increment": setpoint minus the previous setpoint


@dataclass
class NetworksConfig:
    hidden_sizes: list[int] = field(default_factory=lambda: [256, 256])
    activation: str = "relu"


_TRAIN = TrainSettings()


@dataclass
class AlgoConfig:
    """``conf/algo/*.yaml``: a loss (``loss._target_`` + its options) and how to train it.

    :mod:`flatness.objectives.recipes` checks the values and knows, per loss class, which
    networks to build and which terms train what.
    """

    name: str = MISSING
    loss: dict[str, Any] = MISSING
    networks: NetworksConfig = field(default_factory=NetworksConfig)
    optim: OptimSettings = field(default_factory=OptimSettings)
    gamma: float = _TRAIN.gamma
    tau: float = _TRAIN.tau
    policy_delay: int = _TRAIN.policy_delay
    batch_size: int = _TRAIN.batch_size


@dataclass
class ModelConfig:
    """``conf/model/pnn.yaml``: the PNN ensemble (:class:`~flatness.models.pnn.PNNParams`)
    and its quality report (:class:`~flatness.models.cache.QualitySettings`)."""

    name: str = "pnn"
    pnn: PNNParams = field(default_factory=PNNParams)
    quality: QualitySettings = field(default_factory=QualitySettings)


@dataclass
class TrainParams(Params):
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
class LoggerConfig:
    """``conf/logger/*.yaml``: the TorchRL logger beside metrics.csv."""

    backend: str = "csv"  # csv | tensorboard | wandb | mlflow | none
    project: str = "flatness"  # experiment name (W&B project, MLflow experiment)
    kwargs: dict[str, Any] = field(default_factory=dict)  # passed to the backend


# ``bounds.<signal>: [low, high]`` overrides a Table 1 range; null keeps it. The fields are
# made from flatness.schema so that the schema stays the one source of truth.
BoundsConfig = make_dataclass(
    "BoundsConfig",
    [(name, list[float] | None, field(default=None)) for name in schema.SIGNALS],
)


@dataclass
class PathsConfig:
    cache_dir: str = "outputs/cache"


@dataclass
class RootConfig:
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:<i>
    resume: bool = False
    bounds: Any = field(default_factory=BoundsConfig)
    paths: PathsConfig = field(default_factory=PathsConfig)
    train: TrainParams = field(default_factory=TrainParams)
    data: Any = None
    mdp: Any = None
    model: Any = None
    algo: Any = None
    eval: Any = None
    logger: Any = None


def register_configs() -> None:
    """Register the schemas (idempotent); called by every Hydra entry point.

    They live in their own group, ``schema``, which the group files name in their defaults
    (``- /schema/algo@_here_``), so that Hydra's list of a group's options (``algo=sql2``:
    "Available options in 'algo'") holds only the options a user can choose.
    """
    cs = ConfigStore.instance()
    cs.store(name="root_schema", node=RootConfig)
    cs.store(group="schema", name="synthetic", node=SyntheticDataConfig)
    cs.store(group="schema", name="historian", node=HistorianDataConfig)
    cs.store(group="schema", name="mdp", node=MDPConfig)
    cs.store(group="schema", name="model", node=ModelConfig)
    cs.store(group="schema", name="algo", node=AlgoConfig)
    cs.store(group="schema", name="eval", node=EvalParams)
    cs.store(group="schema", name="logger", node=LoggerConfig)


def hydra_command(task: Callable[[DictConfig], None]) -> Callable[[], None]:
    """``task`` as a Hydra command on ``conf/config.yaml``, for a console script.

    A config Hydra cannot compose (a typo in an override, an unknown key or group option)
    ends the command with exit code 2, as every other config error does, instead of
    Hydra's 1; a failure inside ``task`` keeps its own code.
    """
    started = False

    @functools.wraps(task)
    def run(cfg: DictConfig) -> None:
        nonlocal started
        started = True
        task(cfg)

    hydra_main = hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")(run)

    @functools.wraps(task)
    def command() -> None:
        try:
            hydra_main()
        except SystemExit as end:
            if end.code == 1 and not started:
                sys.exit(2)
            raise

    return command
