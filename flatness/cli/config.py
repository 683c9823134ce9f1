"""The configuration, at the edge: Hydra's schemas, the shipped configs, and the
translation of a composed config into the checked settings the stages take.

Hydra composes ``flatness/conf/`` on top of the dataclasses registered here, so an unknown
key or a value of the wrong type is rejected with the key's name before any work starts;
the parameter dataclasses (:class:`~flatness.plant.MillParams`,
:class:`~flatness.controllers.pi.PIParams`, ...) then check the values themselves. Every
default lives in the code, once: a block with a parameter dataclass is that dataclass in the
schema (``algo.residual`` is :class:`~flatness.controllers.residual.ResidualParams`), and
the few schemas written here take their defaults from the code they configure
(``data.num_coils`` from :func:`~flatness.plant.simulate.simulate_log`, ``algo.networks``
from :data:`~flatness.objectives.recipes.NETWORK_DEFAULTS`). Below this package nothing
reads YAML or sees Hydra: :func:`run_settings`, :func:`dataset_request_of` and
:func:`model_settings_of` hand plain, checked objects down.
"""

from __future__ import annotations

import importlib.resources
import inspect
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from flatness.controllers.mpc import MPCParams
from flatness.controllers.pi import PIParams
from flatness.controllers.residual import ResidualParams
from flatness.controllers.teacher import TeacherParams
from flatness.data.build import DatasetRequest, dataset_request
from flatness.data.historian import HistorianSpec
from flatness.data.mdp import DEFAULT_HISTORY
from flatness.data.validate import ValidationParams
from flatness.evaluation import EvalParams
from flatness.models.dynamics import ModelSettings, QualitySettings, read_model_config
from flatness.models.offset_free import OffsetFreeParams
from flatness.models.pnn import PNNParams
from flatness.objectives import OptimSettings, UpdateParams
from flatness.objectives.model_based import ModelBasedParams
from flatness.objectives.recipes import NETWORK_DEFAULTS
from flatness.plant.family import FamilyParams
from flatness.plant.mill import MillParams
from flatness.plant.simulate import simulate_log
from flatness.training import LoggerSettings, RunSettings, ScheduleParams, read_settings

# The shipped Hydra configs, package data of flatness.conf: Hydra finds them as
# ``CONF_PACKAGE`` whatever the working directory and the kind of install (a wheel, an
# editable checkout); ``CONF_DIR`` is the same directory on disk, for reading one file.
CONF_PACKAGE = "pkg://flatness.conf"
CONF_DIR = str(importlib.resources.files("flatness.conf"))


@dataclass
class SplitConfig:
    train: float = 0.8
    val: float = 0.1
    test: float = 0.1


# the simulator's own defaults (flatness.plant.simulate.simulate_log) are data=synthetic's
_SIMULATE = inspect.signature(simulate_log).parameters


@dataclass
class SyntheticDataConfig:
    """``flatness/conf/data/synthetic.yaml``: the simulated mill under PI control."""

    source: str = "synthetic"
    num_coils: int = _SIMULATE["num_coils"].default  # C: coils rolled
    coil_length: int = _SIMULATE["coil_length"].default  # T: samples per coil
    batch_coils: int | None = _SIMULATE["batch_coils"].default  # simulated together; null: all
    seed: int = _SIMULATE["seed"].default  # the coil split and the simulation
    coil_gap_s: float = _SIMULATE["coil_gap_s"].default
    split: SplitConfig = field(default_factory=SplitConfig)
    validation: ValidationParams = field(default_factory=ValidationParams)
    mill: MillParams = field(default_factory=MillParams)
    controller: PIParams = field(default_factory=PIParams)
    family: FamilyParams = field(default_factory=FamilyParams)  # seed null: the mill above


_SPEC = HistorianSpec()


@dataclass
class HistorianDataConfig:
    """``flatness/conf/data/historian.yaml``: a mill's own log files
    (:mod:`flatness.data.historian`)."""

    source: str = "historian"
    path: str = MISSING
    format: str = "auto"
    columns: dict[str, str | None] = field(default_factory=lambda: dict(_SPEC.columns))
    units: dict[str, float] = field(default_factory=lambda: dict(_SPEC.units))
    layout: str = _SPEC.layout  # wide: a column per zone; long: a row per zone and sample
    zone_column: str = _SPEC.zone_column  # long: each row's zone
    value_column: str = _SPEC.value_column  # long: its flatness
    csv_sep: str = _SPEC.csv_sep
    csv_decimal: str = _SPEC.csv_decimal
    csv_encoding: str = _SPEC.csv_encoding
    chunk_rows: int = _SPEC.chunk_rows
    seed: int = 0
    split: SplitConfig = field(default_factory=SplitConfig)
    validation: ValidationParams = field(default_factory=ValidationParams)


@dataclass
class MDPConfig:
    """``flatness/conf/mdp/*.yaml``: how transitions are built from the log."""

    name: str = "paper"
    action: str = "absolute"  # or "increment": setpoint minus the previous setpoint
    history: int = DEFAULT_HISTORY  # mdp=history: the frames of memory the policy observes
    # [I] the flatness target at the zones: the one target of the reward, the simulated
    # factory PI and every comparison; null: the stand's (stand.target; zero on stand=paper,
    # the paper's goal, Eq. 9)
    target: Optional[list[float]] = None  # noqa: UP045 (Hydra reads Optional)


@dataclass
class NetworksConfig:
    """``algo.networks``: the actor's and the critics' layers
    (:data:`~flatness.objectives.recipes.NETWORK_DEFAULTS`)."""

    hidden_sizes: list[int] = field(default_factory=lambda: list(NETWORK_DEFAULTS["hidden_sizes"]))
    activation: str = NETWORK_DEFAULTS["activation"]


_UPDATE = UpdateParams()


@dataclass
class AlgoConfig:
    """``flatness/conf/algo/*.yaml``: a loss (``loss._target_`` + its options) and how to train it.

    :func:`flatness.objectives.read_algo` checks the values and knows, per loss class, which
    networks to build and which terms train what.
    """

    name: str = MISSING
    loss: dict[str, Any] = MISSING
    networks: NetworksConfig = field(default_factory=NetworksConfig)
    optim: OptimSettings = field(default_factory=OptimSettings)
    gamma: float = _UPDATE.gamma
    tau: float = _UPDATE.tau
    policy_delay: int = _UPDATE.policy_delay
    batch_size: int = _UPDATE.batch_size
    model_based: Optional[ModelBasedParams] = None  # noqa: UP045 (Hydra reads Optional)
    residual: Optional[ResidualParams] = None  # noqa: UP045
    teacher: Optional[TeacherParams] = None  # noqa: UP045


@dataclass
class MPCAlgoConfig:
    """``flatness/conf/algo/mpc.yaml``: the learned-model predictive controller
    (:class:`~flatness.controllers.mpc.MPCParams`), designed from the offset-free model
    (``model.offset_free.*``), not trained."""

    name: str = "mpc"
    mpc: MPCParams = field(default_factory=MPCParams)


@dataclass
class ModelConfig:
    """``flatness/conf/model/pnn.yaml``: the PNN ensemble (:class:`~flatness.models.pnn.PNNParams`)
    and its quality report (:class:`~flatness.models.dynamics.QualitySettings`);
    ``flatness/conf/model/offset_free.yaml``: the offset-free ensemble
    (:class:`~flatness.models.offset_free.OffsetFreeParams`)."""

    name: str = "pnn"
    pnn: PNNParams = field(default_factory=PNNParams)
    quality: QualitySettings = field(default_factory=QualitySettings)
    offset_free: OffsetFreeParams = field(default_factory=OffsetFreeParams)


@dataclass
class PathsConfig:
    cache_dir: str = "outputs/cache"


@dataclass
class RootConfig:
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:<i>
    resume: bool = False
    report: bool = True  # flatness-train: the run's report/report.md and figures at its end
    # ``bounds.<signal>=[low, high]`` overrides a range of the stand's description by the
    # signal's name (checked against the stand: flatness.stand.Stand.with_bounds)
    bounds: Any = field(default_factory=dict)
    stand: Any = None  # flatness/conf/stand/<name>.yaml (flatness.stand.Stand.from_dict)
    paths: PathsConfig = field(default_factory=PathsConfig)
    train: ScheduleParams = field(default_factory=ScheduleParams)
    data: Any = None
    mdp: Any = None
    model: Any = None
    algo: Any = None
    clone: Any = None
    eval: Any = None
    logger: Any = None


def _open(schema_class: type, *keys: str) -> DictConfig:
    """The schema of ``schema_class`` with ``keys`` open to new entries: maps keyed by a
    stand's signal names (``bounds.<signal>``, ``data.columns.<signal>``), which the stand
    decides and :mod:`flatness.stand` checks, so that a name the stand does not have is
    refused with the stand's names, not Hydra's "not in struct"."""
    node = OmegaConf.structured(schema_class)
    for key in keys:
        OmegaConf.set_struct(node[key], False)
    return node


def register_configs() -> None:
    """Register the schemas (idempotent); called by every Hydra entry point.

    They live in their own group, ``schema``, which the group files name in their defaults
    (``- /schema/algo@_here_``), so that Hydra's list of a group's options (``algo=sql2``:
    "Available options in 'algo'") holds only the options a user can choose.
    """
    cs = ConfigStore.instance()
    cs.store(name="root_schema", node=_open(RootConfig, "bounds"))
    cs.store(group="schema", name="synthetic", node=SyntheticDataConfig)
    cs.store(group="schema", name="historian", node=_open(HistorianDataConfig, "columns", "units"))
    cs.store(group="schema", name="mdp", node=MDPConfig)
    cs.store(group="schema", name="model", node=ModelConfig)
    cs.store(group="schema", name="algo", node=AlgoConfig)
    cs.store(group="schema", name="algo_mpc", node=MPCAlgoConfig)
    cs.store(group="schema", name="eval", node=EvalParams)
    cs.store(group="schema", name="logger", node=LoggerSettings)


def plain(cfg: DictConfig) -> dict[str, Any]:
    """A composed config as plain, resolved containers."""
    return OmegaConf.to_container(cfg, resolve=True)


def run_settings(cfg: DictConfig) -> RunSettings:
    """The composed config of ``flatness-train``, checked once."""
    return read_settings(plain(cfg))


def dataset_request_of(cfg: DictConfig) -> DatasetRequest:
    """The dataset that a composed config asks for, checked."""
    return dataset_request(plain(cfg.data), plain(cfg.mdp), plain(cfg.bounds), plain(cfg.stand))


def model_settings_of(cfg: DictConfig) -> ModelSettings:
    """``model.*`` of a composed config, checked."""
    return read_model_config(plain(cfg.model))
