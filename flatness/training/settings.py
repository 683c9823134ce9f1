"""A run's settings: the whole config of ``flatness-train`` checked once, before any work,
into one :class:`RunSettings` (:func:`read_settings`; every error names its key), and what
a resumed run may change (:func:`check_resume`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from flatness.controllers.mpc import MPCSpec, read_mpc
from flatness.data.build import DatasetRequest, dataset_request
from flatness.data.mdp import observation_names
from flatness.evaluation import EvalParams
from flatness.models.dynamics import ModelSettings, read_model_config
from flatness.objectives import AlgoSpec, make_loss, read_algo
from flatness.runs import LOGGERS
from flatness.schema import ConfigError
from flatness.training.loop import ScheduleParams

# keys a resumed run may change: the flag itself, and whether the report is written at the end
RESUMABLE_CHANGES = ("resume", "report")  # report: written after the run, never checkpointed


# ... and what is used only after the training loop, never checkpointed: the behaviour clone
# and FQE's second opinion
RESUMABLE_PREFIXES = ("clone.", "eval.clone_steps", "eval.fqe")


@dataclass
class LoggerSettings:
    """``logger.*``: the TorchRL logger beside metrics.csv."""

    backend: str = "csv"  # csv | tensorboard | wandb | mlflow | none
    project: str = "flatness"  # experiment name (W&B project, MLflow experiment)
    kwargs: dict[str, Any] = field(default_factory=dict)  # passed to the backend


@dataclass
class RunSettings:
    """A training run's whole config, checked once (:func:`read_settings`)."""

    seed: int
    device: torch.device
    resume: bool
    dataset: DatasetRequest
    model: ModelSettings
    algo: AlgoSpec | MPCSpec
    clone: AlgoSpec | None  # ``clone``: the behaviour clone of the logged controller
    schedule: ScheduleParams
    eval: EvalParams
    logger: LoggerSettings
    cache_dir: str
    config: dict[str, Any]  # the resolved config: config.yaml, and what a resume must match


def resolve_device(name: str) -> torch.device:
    """``device``: auto (CUDA where available), cpu, cuda or cuda:<i>."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ConfigError(f"device must be auto, cpu, cuda or cuda:<i>, got {name!r}") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={name}: CUDA is not available here; use device=cpu or auto")
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"device must be auto, cpu, cuda or cuda:<i>, got {name!r}")
    return device


def read_settings(config: dict[str, Any]) -> RunSettings:
    """Check a run's resolved config (``seed``, ``device``, ``resume``, ``bounds``,
    ``paths``, ``data``, ``mdp``, ``model``, ``algo``, ``train``, ``eval``, ``logger``);
    every error names its key. The loss is built once on placeholder statistics, so that
    its options are checked too before the dataset is built."""
    algo = read_mpc(config["algo"]) or read_algo(config["algo"])
    request = dataset_request(
        config["data"], config["mdp"], config.get("bounds"), config.get("stand")
    )
    logger = LoggerSettings(**(config.get("logger") or {}))
    if logger.backend not in LOGGERS:
        raise ConfigError(f"logger.backend must be one of {LOGGERS}, got {logger.backend!r}")
    settings = RunSettings(
        seed=int(config["seed"]),
        device=resolve_device(config.get("device", "auto")),
        resume=bool(config.get("resume", False)),
        dataset=request,
        model=read_model_config(config.get("model")),
        algo=algo,
        clone=read_algo(config["clone"]) if config.get("clone") else None,
        schedule=ScheduleParams.from_dict(config.get("train"), "train"),
        eval=EvalParams.from_dict(config.get("eval"), "eval"),
        logger=logger,
        cache_dir=str(config["paths"]["cache_dir"]),
        config=config,
    )
    check_protocol(settings)
    for what, _ in algo.mpc_designs:  # a learned MPC designed for the run: its frames
        check_mpc(settings, what)
    frame = len(observation_names(request.mdp, stand=request.stand))
    dim = frame * (request.history if request.mdp == "history" else 1)
    placeholder = {"mean": [0.0] * dim, "std": [1.0] * dim}
    actions = request.stand.n_actions
    if algo.trained:  # a designed controller has no loss
        make_loss(algo, placeholder, actions)
    if settings.clone is not None:  # the clone trains after the main loop: checked now
        make_loss(settings.clone, placeholder, actions)
    return settings


def check_mpc(settings: RunSettings, what: str = "algo=mpc") -> None:
    """The learned MPC (``algo=mpc``, the base of ``algo.residual`` or the teacher of
    ``algo.teacher``) reads the disturbance off the history MDP's frames: enough of them.
    (The MPC reads the setpoints in force from the frames and writes setpoints whatever
    ``mdp.action`` is; a residual's critics score setpoints, so a residual needs
    ``mdp.action=absolute``; an actor cloning the MPC clones its setpoints or, on an MDP of
    increments, its moves.)"""
    request, of = settings.dataset, settings.model.offset_free
    need = of.lags + of.ar_order
    experiment = {
        "algo=mpc": "experiment=recommended",
        "algo.teacher.base=mpc": "experiment=recommended_sql",
    }.get(what, "experiment=residual")
    if request.mdp != "history":
        raise ConfigError(
            f"{what} needs mdp=history (frames of flatness, setpoints and positions), got "
            f"mdp={request.mdp}; use {experiment} or add mdp=history mdp.history={need}"
        )
    if request.history < need:
        raise ConfigError(
            f"{what} estimates the disturbance from the last model.offset_free.lags + "
            f"model.offset_free.ar_order = {need} frames; mdp.history={request.history} is "
            f"shorter: set mdp.history={need} ({experiment} does)"
        )
    if "residual" in what and request.action != "absolute":  # the critics score setpoints
        raise ConfigError(
            f"{what}: the residual corrects the MPC's setpoints, which its critics score, not "
            f"increments: mdp.action={request.action}; use mdp.action=absolute "
            f"({experiment} sets it)"
        )


def check_protocol(settings: RunSettings) -> None:
    """Steady rolling must start after the head end and fit in the simulated coils (a mill's
    own coils are checked when its dataset is opened)."""
    request, ep = settings.dataset, settings.eval
    if not request.synthetic or ep.protocol != "steady":
        return
    hold = round(request.controller.start_delay_s / request.mill.sample_period_s)
    if ep.steady_start < hold:
        raise ConfigError(
            f"eval.steady_start={ep.steady_start} is inside the head end: the factory PI holds "
            f"its presets for the first {hold} samples of a coil; start at {hold} or later"
        )
    length = request.data["coil_length"]  # samples: length - 1 transitions
    if ep.steady_start + ep.steady_horizon > length - 1:
        raise ConfigError(
            f"eval.steady_start + eval.steady_horizon = {ep.steady_start} + {ep.steady_horizon} "
            f"is longer than the coils' {length - 1} transitions (data.coil_length={length}); "
            "shorten eval.steady_horizon or roll longer coils"
        )


def flat_config(obj: Any, prefix: str = "") -> dict[str, Any]:
    """A nested config (any mapping: a dict, an OmegaConf ``DictConfig``) as
    ``{"a.b.c": value}``.

    Example:
        >>> flat_config({"algo": {"loss": {"alpha": 2.5}}, "seed": 0})
        {'algo.loss.alpha': 2.5, 'seed': 0}
    """
    if isinstance(obj, Mapping):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(flat_config(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: obj}


def check_resume(saved: dict[str, Any], current: dict[str, Any]) -> None:
    """A resumed run must have the config of the run it continues."""
    a, b = flat_config(saved), flat_config(current)
    changed = sorted(
        k
        for k in set(a) | set(b)
        if a.get(k) != b.get(k)
        and k not in RESUMABLE_CHANGES
        and not k.startswith(RESUMABLE_PREFIXES)
    )
    if changed:
        shown = ", ".join(f"{k} ({a.get(k)!r} -> {b.get(k)!r})" for k in changed[:8])
        raise ConfigError(
            f"resume=true: the config differs from the run's checkpoint in {shown}; resume "
            "with the run's own overrides (see its config.yaml) or start a new run"
        )
