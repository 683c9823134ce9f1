"""The main job: dataset → evaluation model → algorithm → training → comparison with PI.

:func:`read_settings` checks a whole run's config (a plain, resolved mapping, as the
``flatness-train`` command composes it with Hydra) once, before any work, into one
:class:`RunSettings`; :func:`train` then runs the stages, each a plain function of its own
module:

1. the dataset, built or found (:func:`flatness.data.build.dataset_for_run`);
2. the PNN evaluation model, fitted or found (:func:`flatness.models.evaluation.evaluation_model`);
3. the loss and its updater (:func:`flatness.objectives.build_algorithm`) and the replay
   buffer of the train split (:func:`flatness.data.replay.make_replay_buffer`);
4. the training loop (:class:`flatness.training.Loop`) with an evaluation in PNNEnv every
   ``train.eval_every`` updates (the same initial states and noise each time: the paper's
   reward curve) and checkpoints (``resume=true`` reproduces the uninterrupted run);
5. the final comparison with the factory PI in PNNEnv and, when the data is the simulated
   mill, on MillEnv, the ground truth (:class:`flatness.evaluate.Evaluator`);
6. ``policy.pt`` and ``summary.json`` in the run directory (:mod:`flatness.runs`).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import yaml
from tensordict.nn import TensorDictModule

from flatness import schema
from flatness.data.build import DatasetRequest, dataset_for_run, dataset_request
from flatness.data.dataset import load_dataset
from flatness.data.limits import operating_limits
from flatness.data.mdp import increment_integration, observation_names, policy_observation
from flatness.data.replay import make_replay_buffer
from flatness.data.validate import report_lines
from flatness.envs import steady_windows
from flatness.evaluate import EvalParams, Evaluator, disagreement_reference, generic_pi
from flatness.models import physical_policy
from flatness.models.evaluation import ModelSettings, evaluation_model, read_model_config
from flatness.models.mpc import LearnedMPC, MPCSpec, read_mpc
from flatness.objectives import AlgoSpec, NonFiniteError, build_algorithm, make_loss, read_algo
from flatness.objectives.model_based import ModelRollouts, model_rollouts
from flatness.ood import logged_range
from flatness.policy import save_policy
from flatness.runs import (
    LOGGERS,
    METRICS,
    POLICY,
    SUMMARY,
    Metrics,
    RunDir,
    close_logger,
    load_checkpoint,
    make_logger,
    rng_state,
    set_rng_state,
)
from flatness.schema import ConfigError
from flatness.training import Loop, ScheduleParams

# keys a resumed run may change: the flag itself
RESUMABLE_CHANGES = ("resume",)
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
    request = dataset_request(config["data"], config["mdp"], config.get("bounds"))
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
    if isinstance(algo, MPCSpec):
        check_mpc(settings)
    elif algo.residual is not None:
        check_mpc(settings, "algo.residual.base=mpc")
    dim = len(observation_names(request.mdp)) * (request.history if request.mdp == "history" else 1)
    placeholder = {"mean": [0.0] * dim, "std": [1.0] * dim}
    if not isinstance(algo, MPCSpec):
        make_loss(algo, placeholder)
    if settings.clone is not None:  # the clone trains after the main loop: checked now
        make_loss(settings.clone, placeholder)
    return settings


def check_mpc(settings: RunSettings, what: str = "algo=mpc") -> None:
    """The learned MPC (``algo=mpc``, or the base of ``algo.residual``) reads the
    disturbance off the history MDP's frames: enough of them. (The MPC reads the setpoints
    in force from the frames and writes setpoints whatever ``mdp.action`` is; a residual's
    critics score setpoints, so it needs ``mdp.action=absolute``.)"""
    request, of = settings.dataset, settings.model.offset_free
    need = of.lags + of.ar_order
    experiment = "experiment=recommended" if what == "algo=mpc" else "experiment=residual"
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
    if what != "algo=mpc" and request.action != "absolute":  # the critics score setpoints
        raise ConfigError(
            f"{what}: the residual corrects the MPC's setpoints, which its critics score, not "
            f"increments: mdp.action={request.action}; use mdp.action=absolute "
            "(experiment=residual sets it)"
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
    if isinstance(obj, dict):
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


def train(settings: RunSettings, run_dir: str | Path, progress: bool = True) -> dict[str, Any]:
    """The whole job; returns the summary (also written to ``summary.json``)."""
    return run_job(start_job(settings, run_dir, progress), progress)


def run_job(job: Job, progress: bool = True) -> dict[str, Any]:
    """A started run's training loop (alone) and its end; returns the summary."""
    settings = job.settings
    if job.agent.updater is None:  # an MPC, designed rather than trained
        job.metrics.write()
        return finish_job(job, job.agent.seconds, progress)
    loop = Loop(
        job.agent.updater,
        job.agent.sample,
        settings.schedule,
        job.curve_row,
        job.run,
        job.snapshot,
        job.logger,
        desc=f"{settings.algo.name} seed {settings.seed}",
        progress=progress,
    )
    return finish_job(job, loop.run(job.start, job.metrics), progress)


@dataclass
class Job:
    """One run between its start (:func:`start_job`: everything up to the training loop)
    and its end (:func:`finish_job`: the comparison, ``policy.pt``, ``summary.json``), so
    that the loop itself can be a lone run's (:func:`train`) or a population's
    (:mod:`flatness.population`)."""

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
    checkpoint = None
    if settings.resume and not isinstance(settings.algo, MPCSpec):  # an MPC is redesigned
        checkpoint = load_checkpoint(run.checkpoint)
        check_resume(checkpoint["config"], settings.config)
    run.write_config(yaml.safe_dump(settings.config, sort_keys=False))
    path, td, meta = open_dataset(settings, run, progress)
    model, model_metrics, model_info = evaluation_model(
        path, settings.model, settings.cache_dir, progress, loaded=(td, meta)
    )
    if isinstance(settings.algo, MPCSpec):
        agent = MPCAgent.build(settings, path, td, meta, progress)
    else:
        base = None
        if settings.algo.residual is not None:  # the learned MPC the actor corrects
            base = design_mpc(settings, settings.algo.residual.mpc, path, td, meta, progress)
        agent = Agent.build(settings, td, meta, model, base)
    request = settings.dataset
    coil_length = request.data.get("coil_length", 0)
    evaluator = Evaluator(
        model, td, meta, settings.eval, request.controller, request.mill, coil_length
    )
    log = settings.logger
    logger = make_logger(log.backend, log.project, log.kwargs or {}, run.path)
    metrics, start = Metrics(run / METRICS), 0
    if checkpoint is not None and agent.updater is not None:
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


def finish_job(job: Job, train_seconds: float, progress: bool = True) -> dict[str, Any]:
    """The end of a trained run: the behaviour clone where the data wants one, the final
    comparison, ``policy.pt``, the traces and ``summary.json``; returns the summary."""
    settings, run, agent, evaluator = job.settings, job.run, job.agent, job.evaluator
    clone, clone_note = behaviour_clone(settings, job.td, job.meta, evaluator, progress)
    info = policy_info(settings, run, job.meta, job.td)
    limits = info["limits"]  # the export's rate limit: the policy as a mill would run it
    limited = agent.policy(limits["max_rate"]) if limits else None
    final, traces, curve_pi = evaluator.final(agent.policy(), clone, limited)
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
        agent.updater,
        (final, curve_pi, trace_info),
    )
    summary["seconds"] = {"total": time.perf_counter() - job.t_start, "training": train_seconds}
    run.write_json(SUMMARY, summary)
    close_logger(job.logger)
    return summary


def behaviour_clone(
    settings: RunSettings, td, meta: dict[str, Any], evaluator: Evaluator, progress: bool
) -> tuple[Any, str | None]:
    """A mill's own data (no known factory controller): the logged controller cloned
    (``clone``, ``eval.clone_steps`` updates on the train split, seeded by ``seed``) as a
    policy in physical units, the data's own baseline in steady rolling in the learned model,
    and a note when it could not be trained. ``(None, None)`` for the simulated mill, with
    ``eval.clone_steps=0`` or no ``clone``, or where the test coils
    are too short for steady rolling."""
    steps = settings.eval.clone_steps
    known = settings.dataset.controller is not None  # the simulated mill: its factory PI
    wanted = settings.clone is not None and steps and evaluator.steady_pool is not None
    if known or not wanted:
        return None, None
    clone = Agent.build(dataclasses.replace(settings, algo=settings.clone), td, meta)
    if progress:
        print(f"behaviour clone of the logged controller ({settings.clone.name}, {steps} updates)")
    try:
        for _ in range(steps):
            clone.updater.update(clone.buffer.sample())
    except NonFiniteError as err:  # the run's own training is done: keep it, drop the clone
        return None, f"no behaviour clone: its training failed ({err}); see clone.*"
    return clone.policy(), None


@dataclass
class Agent:
    """What training changes: the loss (the networks), its updater, and the replay buffer
    with its generator; and the actor as a policy in physical units."""

    settings: RunSettings
    loss: Any
    updater: Any
    buffer: Any
    generator: torch.Generator
    obs_stats: dict[str, Any]
    low: torch.Tensor
    high: torch.Tensor
    increment: dict[str, Any] | None = None  # increment_integration of the dataset
    rollouts: ModelRollouts | None = None  # algo.model_based: the model's transitions
    base: DesignedMPC | None = None  # algo.residual: the base controller

    @classmethod
    def build(
        cls, settings: RunSettings, td, meta: dict[str, Any], model=None, base: Any = None
    ) -> Agent:
        """The algorithm on the dataset's statistics (seeded by ``settings.seed``) and the
        replay buffer of the train split (its own generator, also seeded); with
        ``algo.model_based``, the rollouts of ``model`` (the run's learned model) beside it;
        with ``algo.residual``, ``base`` is the :class:`DesignedMPC` the actor corrects."""
        obs_stats = policy_observation(meta)[1]
        torch.manual_seed(settings.seed)
        loss, updater = build_algorithm(
            settings.algo,
            obs_stats,
            on_nonfinite=settings.schedule.on_nonfinite,
            device=settings.device,
            base=None if base is None else base.net,
        )
        generator = torch.Generator().manual_seed(settings.seed)
        buffer = make_replay_buffer(
            (td, meta),
            "train",
            settings.algo.update.batch_size,
            in_memory=settings.schedule.in_memory,
            device=settings.device,
            scale_actions=True,
            generator=generator,
        )
        action = meta["normalisation"]["action"]
        low, high = torch.tensor(action["low"]), torch.tensor(action["high"])
        increment = increment_integration(meta)
        agent = cls(settings, loss, updater, buffer, generator, obs_stats, low, high, increment)
        agent.base = base
        mb = settings.algo.model_based
        if mb is not None:
            if model is None:
                raise ConfigError("algo.model_based needs the run's learned model")
            batch = settings.algo.update.batch_size
            agent.rollouts = model_rollouts(
                mb, model, td, meta, buffer, batch, agent.actor, generator
            )
        return agent

    def sample(self):
        """One training batch: the log's, or the log's and the model's."""
        return self.buffer.sample() if self.rollouts is None else self.rollouts.sample()

    def actor(self):
        return self.loss.get_stateful_net("actor_network").to("cpu").eval()

    def policy(self, max_rate: list[float] | None = None):
        """The actor in physical units (on the CPU, in eval mode); ``max_rate``: with that
        rate limit per actuator and sample, as :func:`flatness.policy.load_policy` gives it."""
        return physical_policy(
            self.actor(), self.low, self.high, max_rate=max_rate, increment=self.increment
        )

    def state(self) -> dict[str, Any]:
        """What a checkpoint holds of it."""
        state = {
            "loss": self.loss.state_dict(),
            "updater": self.updater.state_dict(),
            "rng": rng_state(self.generator),
        }
        if self.rollouts is not None:
            state["rollouts"] = self.rollouts.state_dict()
        return state

    def restore(self, checkpoint: dict[str, Any]) -> None:
        self.loss.load_state_dict(checkpoint["loss"])
        self.updater.load_state_dict(checkpoint["updater"])
        set_rng_state(checkpoint["rng"], self.generator)
        if self.rollouts is not None:
            self.rollouts.load_state_dict(checkpoint["rollouts"])

    def save_policy(self, path: Path, info: dict[str, Any], meta: dict[str, Any]) -> None:
        algo = self.settings.algo
        networks = dict(algo.networks)
        if self.base is not None:  # the residual's bound and its base, rebuilt on loading
            networks.update(bound=algo.residual.bound, base_config=self.base.net.config)
            info = {**info, "controller_model": self.base.model_entry}
            info["residual"] = {"base": algo.residual.base, "bound": algo.residual.bound}
            info["mpc"] = asdict(algo.residual.mpc)
        save_policy(
            path,
            self.actor(),
            algo.actor_kind,
            networks,
            self.obs_stats,
            self.low,
            self.high,
            info,
            observation_names=policy_observation(meta)[0],
            increment=self.increment,
        )


@dataclass
class DesignedMPC:
    """The learned MPC designed from the offset-free model of a run's train coils, with
    where that model lies and how long the design took."""

    net: LearnedMPC
    low: torch.Tensor
    high: torch.Tensor
    model_entry: str
    seconds: float


def design_mpc(
    settings: RunSettings, params, path: Path, td, meta: dict[str, Any], progress: bool
) -> DesignedMPC:
    """The learned MPC of ``params`` (``algo.mpc`` or ``algo.residual.mpc``): the offset-free
    model of the train coils (bootstrap seeded by ``seed``; fitted or found in the cache),
    the Table 1 bounds, the log's rate limit and, with ``bounds=logged``, its setpoint range."""
    t0 = time.perf_counter()
    of = dataclasses.replace(settings.model.offset_free, seed=settings.seed)
    model_settings = dataclasses.replace(settings.model, name="offset_free", offset_free=of)
    model, _, info = evaluation_model(
        path, model_settings, settings.cache_dir, verbose=False, loaded=(td, meta)
    )
    bounds = {e["name"]: (e["low"], e["high"]) for e in meta["schema"]["actions"]}
    low, high = schema.action_bounds(bounds)
    limits = operating_limits(td, meta, settings.dataset.validation.flatness_limit)
    rate = torch.tensor(limits["max_rate"], dtype=torch.float32)
    target = meta["mdp"].get("target") or list(schema.DEFAULT_TARGET)
    window = int(meta["mdp"]["history"])
    limits = logged_range(td, meta) if params.bounds == "logged" else None
    net = LearnedMPC.from_model(model, params, low, high, rate, target, window, limits)
    seconds = time.perf_counter() - t0
    if progress:
        print(
            f"learned MPC: the offset-free model of the train coils (seed {settings.seed}, "
            f"{info['entry']}), horizon {params.horizon}, designed in {seconds:.1f} s"
        )
    return DesignedMPC(net, low, high, str(info["entry"]), seconds)


@dataclass
class MPCAgent:
    """``algo=mpc``: the learned-model predictive controller designed from the offset-free
    model of the run's train coils (:mod:`flatness.models.mpc`; bootstrap seeded by
    ``seed``), with the Table 1 bounds and the log's rate limit. Nothing to train: no
    updater, no replay buffer, no checkpoint."""

    settings: RunSettings
    net: LearnedMPC
    low: torch.Tensor
    high: torch.Tensor
    seconds: float
    model_entry: str
    updater: Any = None

    @classmethod
    def build(cls, settings: RunSettings, path: Path, td, meta: dict[str, Any], progress: bool):
        d = design_mpc(settings, settings.algo.params, path, td, meta, progress)
        return cls(settings, d.net, d.low, d.high, d.seconds, d.model_entry)

    @property
    def params(self):
        return self.settings.algo.params

    def actor(self):
        return TensorDictModule(self.net, in_keys=["observation"], out_keys=["action"]).eval()

    def policy(self, max_rate: list[float] | None = None):
        """The MPC in physical units behind the same guard as a trained actor."""
        return physical_policy(self.actor(), self.low, self.high, max_rate=max_rate)

    def save_policy(self, path: Path, info: dict[str, Any], meta: dict[str, Any]) -> None:
        save_policy(
            path,
            self.actor(),
            "mpc",
            self.net.config,
            {},
            self.low,
            self.high,
            {**info, "controller_model": self.model_entry, "mpc": asdict(self.params)},
            observation_names=policy_observation(meta)[0],
        )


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
    trained = None if isinstance(settings.algo, MPCSpec) else settings.algo  # nothing to sample
    for key, algo in (("algo", trained), ("clone", clone)):
        batch_size = algo.update.batch_size if algo is not None else 0
        if batch_size > n_train:
            raise ConfigError(
                f"{key}.batch_size={batch_size} is larger than the {n_train} train transitions "
                f"of the dataset; lower {key}.batch_size or use more data (data.num_coils)"
            )
    return path, td, meta


def policy_info(settings: RunSettings, run: RunDir, meta: dict[str, Any], td) -> dict[str, Any]:
    """The provenance stored in ``policy.pt``, with the log's operating limits (absolute
    setpoints, or those an increment sets): the rate limit, preset and observation ranges an
    export starts from."""
    limits = operating_limits(td, meta, settings.dataset.validation.flatness_limit)
    return {
        "algo": settings.algo.name,
        "seed": settings.seed,
        "steps": 0 if isinstance(settings.algo, MPCSpec) else settings.schedule.steps,
        "run_dir": str(run.path),
        "mdp": meta["mdp"],
        "dataset_hash": meta.get("content_hash"),
        "limits": limits,
    }


def make_summary(
    settings: RunSettings,
    run: RunDir,
    path: Path,
    model: tuple[dict[str, Any], dict[str, Any]],
    metrics: Metrics,
    updater: Any,
    results: tuple[dict[str, Any], float | None, dict[str, Any] | None],
) -> dict[str, Any]:
    """``summary.json``: what the run measured (the seconds are added by the caller).

    ``model``: the evaluation model's metrics and info; ``results``: the final comparison,
    the PI's return on the learning curve's episodes and the traces' labels."""
    (model_metrics, model_info), (final, curve_pi, trace_info) = model, results
    ep = settings.eval
    report = model_metrics["quality"]
    quality = report["horizons"].get("1", {})
    return {
        "algo": settings.algo.name,
        "seed": settings.seed,
        "steps": 0 if updater is None else settings.schedule.steps,
        "skipped_batches": 0 if updater is None else updater.skipped,
        "device": str(settings.device),
        "seconds": None,
        "run_dir": str(run.path),
        "dataset": str(path),
        "pnn": {
            "entry": str(model_info["entry"]),
            "model": model_info.get("name", "pnn"),
            "fit": model_metrics["fit"],
            "one_step_rmse": quality.get(report.get("model", "pnn")),
            "identifiability": report.get("identifiability"),
        },
        "eval_curve": [
            {"step": r["step"], "return": r["eval_return"]} for r in metrics.evaluations()
        ],
        "final": final,
        "eval_setting": {
            "curve_episodes": ep.episodes,
            "final_episodes": ep.final_episodes,
            "steps": ep.horizon,
            "mode": ep.mode,
            "split": ep.split,
            "start": ep.start,
            "target": list(settings.dataset.target),
            "curve_pi_return": curve_pi,
        },
        "traces": trace_info,
        "files": run.files(),
    }


def _row(label: str, values: list[float], fmt: str = "6.3f") -> str:
    return f"    {label:34s}" + " ".join(f"{v:{fmt}}" for v in values)


def _protocol_lines(
    res: dict[str, Any], protocol: str, label: str, extra: str, pi: str = "factory PI"
) -> list[str]:
    """One protocol's block of the final comparison (policy vs PI, yardsticks, gap); a mill's
    own data leads with the policy against the behaviour clone of its logged controller, and
    ``pi`` names the PI the block compares with."""
    if protocol == "steady" and res.get("origin") == "logged states":
        what = (
            f"steady rolling {label} ({res['episodes']} episodes × {res['horizon']} steps "
            f"from logged test-coil states at sample >= {res['steps'][0]}{extra}, every "
            "controller warm-started from the logged setpoints)"
        )
    elif protocol == "steady":
        a, b = res["steps"]
        what = (
            f"steady rolling {label} ({res['episodes']} episodes, samples {a}-{b} of the "
            f"coil{extra}, every controller taking over from the same factory-PI head end)"
        )
    else:
        what = (
            f"paper protocol {label} ({res['episodes']} episodes × {res['steps']} steps "
            f"from coil starts{extra})"
        )
    lines = [f"  {what}:"]
    clone = res.get("versus", {}).get("clone")
    if clone is not None:
        base = res["baselines"]["clone"]
        lines += [
            f"    return {res['policy']['return']:.1f} vs behaviour clone of the logged "
            f"controller {base['return']:.1f} (the mill's controller as the model plays it)",
            _row("mean |flatness - target|  policy", res["policy"]["mean_abs"]),
            _row("                          clone", base["mean_abs"]),
            *_change_rows(clone, "clone"),
        ]
    lines += [
        f"    return {res['policy']['return']:.1f} vs {pi} {res['pi']['return']:.1f}",
        _row("mean |flatness - target|  policy", res["policy"]["mean_abs"]),
        _row("                          PI", res["pi"]["mean_abs"]),
        *_change_rows(res, "PI"),
    ]
    names = {
        "logged": "logged behaviour (same windows)",
        "clone": "behaviour clone (same episodes)",
        "policy_rate_limited": "policy, export's rate limit",
        "pi_quiet": "PI without operators/dither",
        "pi_retuned": "re-tuned PI",
        "oracle": "oracle (true-model MPC)",
        "hold": "holding the setpoints",
    }
    for name, base in res.get("baselines", {}).items():
        lines.append(_row(f"{names.get(name, name)}", base["mean_abs"]))
    if "gap_closed" in res:
        lines.append(_row("share of the PI->oracle gap closed", res["gap_closed"], "+6.2f"))
    for phase, text in (("head", "head end (PI on presets)"), ("rest", "after")):
        if phase in res.get("phases", {}):
            ph = res["phases"][phase]
            lines.append(
                _row(
                    f"{text}, steps {ph['steps'][0]}-{ph['steps'][1]} [%]",
                    ph["mean_abs_change_pct"],
                    "+6.1f",
                )
            )
    return lines


def _change_rows(res: dict[str, Any], name: str) -> list[str]:
    """% change of mean and STD against ``name`` with the mean's 95 % interval."""
    return [
        _row(f"change vs {name}, mean [%]", res["mean_abs_change_pct"], "+6.1f"),
        _row(f"change vs {name}, STD [%]", res["std_abs_change_pct"], "+6.1f"),
        "    95 % interval of the mean change  "
        + " ".join(f"[{x:+.1f},{y:+.1f}]" for x, y in res["ci95"]["mean_abs_change_pct"]),
    ]


# how the screen names where the learned-model results come from
MODEL_LABELS = {"pnn": "in the PNN model", "offset_free": "in the offset-free model"}


def model_label(summary: dict[str, Any]) -> str:
    """``"in the PNN model"`` or ``"in the offset-free model"``: the run's evaluation model."""
    return MODEL_LABELS.get((summary.get("pnn") or {}).get("model", "pnn"), "in the PNN model")


def _model_warnings(final: dict[str, Any], pi_name: str) -> list[str]:
    """The screen's lines on the learned model's trust: the PNN's disagreement warning, FQE's
    second opinion and the out-of-data warning of the steady rollouts."""
    lines: list[str] = []
    pnn = final.get("pnn", {})
    paper = pnn.get("paper", {})
    if pnn.get("disagreement_logged") and "disagreement_mean" in paper.get("policy", {}):
        ref, got = disagreement_reference(pnn), paper["policy"]["disagreement_mean"]
        if got > ref:
            lines.append(
                f"  WARNING: the policy drives the PNN beyond the data: mean "
                f"disagreement {got:.3f} I > {ref:.3f} I (95th percentile at logged "
                "actions and along the PI's rollouts); trust its PNN scores less"
            )
    fqe = final.get("fqe")
    if fqe:
        lines.append(
            f"  FQE on the log (gamma {fqe['gamma']:g}; a second opinion, blind to the closed "
            f"loop): policy {fqe['policy']:.3f} vs {pi_name} {fqe['pi']:.3f} I per sample "
            f"({fqe['change_pct']:+.1f} %)"
        )
    warning = (pnn.get("steady") or {}).get("ood_warning")
    if warning:
        lines.append(f"  WARNING (out of the data): the policy's steady rollouts: {warning}")
    return lines


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The one-screen summary printed at the end: the headline protocol first."""
    lines = [
        f"flatness-train: {summary['algo']} seed {summary['seed']}, {summary['steps']} "
        f"updates in {summary['seconds']['total']:.0f} s on {summary['device']}"
    ]
    curve, setting = summary["eval_curve"], summary.get("eval_setting") or {}
    final = summary["final"]
    generic = generic_pi(final)
    pi_name = "the generic PI (not the mill's controller)" if generic else "factory PI"
    if curve:
        size = (
            f", {setting['curve_episodes']} episodes × {setting['steps']} steps, the same "
            "starts each time"
            if setting
            else ""
        )
        pi = setting.get("curve_pi_return")
        lines.append(
            f"  learning curve (return {model_label(summary)}{size}): {curve[0]['return']:.1f} "
            f"at update "
            f"{curve[0]['step']} -> {curve[-1]['return']:.1f} at update {curve[-1]['step']}"
            + (f"; {pi_name} on these episodes {pi:.1f}" if pi is not None else "")
        )
    if setting.get("target") is not None:
        shown = ", ".join(f"{t:g}" for t in setting["target"])
        lines.append(
            f"  reward and PI aim at one flatness target [{shown}] I (mdp.target); "
            "|flatness - target| is what the reward measures"
        )
    headline = final.get("protocol", "paper")
    if generic:
        clone = " and the behaviour clone of its controller" * (final.get("reference") == "clone")
        lines.append(
            f"  a mill's own data: its baselines are the logged behaviour{clone}; the generic "
            "PI of flatness.plant.pi is not the mill's controller"
        )
    if final.get("clone_note"):
        lines.append(f"  {final['clone_note']}")
    order = (headline, "paper" if headline == "steady" else "steady")
    model = model_label(summary)
    for where, label in (("pnn", model), ("plant", "on the true plant (MillEnv)")):
        res = final.get(where)
        if not res:
            continue
        for protocol in order:
            r = res.get(protocol)
            if r:
                extra = ""
                if (
                    where == "pnn"
                    and protocol == "paper"
                    and setting
                    and r["episodes"] != setting.get("curve_episodes")
                ):
                    extra = f", not the curve's {setting['curve_episodes']}"
                lines += _protocol_lines(r, protocol, label, extra, pi_name)
    if "note" in final:
        lines.append(f"  {final['note']}")
    lines += _model_warnings(final, pi_name)
    lines.append(
        f"  run dir {summary['run_dir']}: config.yaml, metrics.csv, policy.pt, "
        "summary.json, eval_traces.npz, dataset.json, validation_report.json, "
        "checkpoints/"
    )
    return lines
