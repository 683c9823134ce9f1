"""What a run trains or designs, as the main job uses it: :class:`Agent` (a loss, its updater
and the replay buffer; the actor as a policy in physical units) and :class:`MPCAgent`
(``algo=mpc``: the learned MPC of :mod:`flatness.controllers.mpc`, designed from the log,
nothing to train), both behind the same methods — ``build``, ``fit`` (train, or nothing
left to do), ``policy``, ``teacher_policy``, ``save_policy``, ``made`` (what the summary
says of how it was made) — so that the job never asks which kind it holds
(:func:`build_agent`, :func:`resume_checkpoint`); :func:`design_for_run` (a learned MPC of
the run's log, for ``algo=mpc``, the base of ``algo.residual`` and the teacher of
``algo.teacher``) and :func:`behaviour_clone` (a mill's own data: its logged controller
cloned as its baseline)."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from flatness.controllers.mpc import DesignedMPC, design_mpc
from flatness.controllers.teacher import Teacher, teacher_of, teacher_range
from flatness.data.mdp import increment_integration, policy_observation
from flatness.data.replay import make_replay_buffer
from flatness.evaluation import Evaluator
from flatness.models import physical_policy
from flatness.objectives import NonFiniteError, build_algorithm
from flatness.objectives.model_based import ModelRollouts, model_rollouts
from flatness.runs import RunDir, load_checkpoint, rng_state, set_rng_state
from flatness.schema import ConfigError
from flatness.stand import Stand
from flatness.training.loop import Loop
from flatness.training.policy import save_policy
from flatness.training.settings import RunSettings, check_resume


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
    teacher: Teacher | None = None  # algo.teacher: the controller the actor is distilled from
    teacher_design: DesignedMPC | None = None  # its design

    @classmethod
    def build(
        cls,
        settings: RunSettings,
        td,
        meta: dict[str, Any],
        model=None,
        base: Any = None,
        teacher: Any = None,
    ) -> Agent:
        """The algorithm on the dataset's statistics (seeded by ``settings.seed``) and the
        replay buffer of the train split (its own generator, also seeded); with
        ``algo.model_based``, the rollouts of ``model`` (the run's learned model) beside it;
        with ``algo.residual``, ``base`` is the :class:`DesignedMPC` the actor corrects; with
        ``algo.teacher``, ``teacher`` is the :class:`DesignedMPC` it is distilled from (every
        batch labelled with its action; the model's rollouts by the actor or by it)."""
        obs_stats = policy_observation(meta)[1]
        torch.manual_seed(settings.seed)
        loss, updater = build_algorithm(
            settings.algo,
            obs_stats,
            len(meta["mdp"]["action"]),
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
        if teacher is not None and increment is not None:  # the teacher's setpoint range
            increment = {**increment, **teacher_range(teacher)}
        agent = cls(settings, loss, updater, buffer, generator, obs_stats, low, high, increment)
        agent.base = base
        rollout_actor = agent.actor
        if teacher is not None:
            agent.teacher, agent.teacher_design = teacher_of(teacher, low, high, increment), teacher
            if settings.algo.teacher.rollouts == "teacher":
                rollout_actor = agent.teacher.actor
        mb = settings.algo.model_based
        if mb is not None:
            if model is None:
                raise ConfigError("algo.model_based needs the run's learned model")
            batch = settings.algo.update.batch_size
            agent.rollouts = model_rollouts(
                mb, model, td, meta, buffer, batch, rollout_actor, generator, increment
            )
        return agent

    def fit(self, job, progress: bool = True) -> dict[str, float]:
        """The training loop of ``train.*`` from the job's start (a resumed run's
        checkpoint), with the job's learning curve, checkpoints and logger; returns its
        seconds (``{"training": ...}``)."""
        settings = self.settings
        loop = Loop(
            self.updater,
            self.sample,
            settings.schedule,
            job.curve_row,
            job.run,
            job.snapshot,
            job.logger,
            desc=f"{settings.algo.name} seed {settings.seed}",
            progress=progress,
        )
        return {"training": loop.run(job.start, job.metrics)}

    @property
    def steps(self) -> int:
        """The updates the policy is made of (``train.steps``)."""
        return self.settings.schedule.steps

    def made(self) -> dict[str, Any]:
        """What ``summary.json`` says of how the policy was made."""
        return {"steps": self.steps, "skipped_batches": self.updater.skipped}

    def sample(self):
        """One training batch: the log's, or the log's and the model's; with a teacher,
        labelled with its action."""
        batch = self.buffer.sample() if self.rollouts is None else self.rollouts.sample()
        return batch if self.teacher is None else self.teacher.label(batch)

    def actor(self):
        return self.loss.get_stateful_net("actor_network").to("cpu").eval()

    def policy(self, max_rate: list[float] | None = None):
        """The actor in physical units (on the CPU, in eval mode); ``max_rate``: with that
        rate limit per actuator and sample, as :func:`flatness.training.policy.load_policy`
        gives it."""
        return physical_policy(
            self.actor(), self.low, self.high, max_rate=max_rate, increment=self.increment
        )

    def teacher_policy(self):
        """The teacher of ``algo.teacher`` in physical units behind the same guard as the
        actor; None without one."""
        return None if self.teacher_design is None else self.teacher_design.policy()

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
        if self.teacher_design is not None:  # where the teacher came from (not needed to run)
            info = {**info, "teacher_model": self.teacher_design.model_entry}
            info["teacher"] = asdict(algo.teacher)
        save_policy(
            path,
            self.actor(),
            algo.actor_kind,
            networks,
            self.obs_stats,
            self.low,
            self.high,
            info,
            **policy_signals(meta),
            increment=self.increment,
        )


def policy_signals(meta: dict[str, Any]) -> dict[str, Any]:
    """What a ``policy.pt`` records of the dataset's signals (:func:`save_policy`): the
    observation's entries and the actions by name, and the stand's description."""
    return {
        "observation_names": policy_observation(meta)[0],
        "action_names": meta["mdp"]["action"],
        "stand": meta["stand"],
    }


def design_for_run(
    settings: RunSettings, params, path: Path, td, meta: dict[str, Any], progress: bool
) -> DesignedMPC:
    """The learned MPC of ``params`` (``algo.mpc``, ``algo.residual.mpc`` or
    ``algo.teacher.mpc``) designed from the run's log (:func:`flatness.controllers.mpc.
    design_mpc`): the run's offset-free model settings, seed, cache and flatness limit."""
    return design_mpc(
        params,
        settings.model,
        path,
        td,
        meta,
        seed=settings.seed,
        cache_dir=settings.cache_dir,
        flatness_limit=settings.dataset.validation.flatness_limit,
        progress=progress,
    )


@dataclass
class MPCAgent:
    """``algo=mpc``: the learned-model predictive controller designed from the offset-free
    model of the run's train coils (:mod:`flatness.controllers.mpc`; bootstrap seeded by
    ``seed``), with the Table 1 bounds and the log's rate limit. Nothing to train: no
    updater, no replay buffer, no checkpoint; ``fit`` has nothing left to do."""

    settings: RunSettings
    design: DesignedMPC
    steps = 0  # no updates: designed

    @classmethod
    def build(cls, settings: RunSettings, path: Path, td, meta, model, progress: bool):
        design = design_for_run(settings, settings.algo.params, path, td, meta, progress)
        return cls(settings, design)

    def fit(self, job, progress: bool = True) -> dict[str, float]:
        """Nothing to train: the learning curve's one point is written; returns the
        design's seconds (``{"design": ...}``)."""
        job.metrics.write()
        return {"design": self.design.seconds}

    def made(self) -> dict[str, Any]:
        return {"steps": self.steps, "skipped_batches": 0}

    def actor(self):
        return self.design.actor()

    def policy(self, max_rate: list[float] | None = None):
        """The MPC in physical units behind the same guard as a trained actor."""
        return self.design.policy(max_rate)

    def teacher_policy(self) -> None:
        """No teacher: the MPC is the controller."""
        return None

    def state(self) -> dict[str, Any]:
        return {}

    def restore(self, checkpoint: dict[str, Any]) -> None:
        """Nothing to restore: a resumed run designs the MPC again."""

    def save_policy(self, path: Path, info: dict[str, Any], meta: dict[str, Any]) -> None:
        save_policy(
            path,
            self.actor(),
            "mpc",
            self.design.net.config,
            {},
            self.design.low,
            self.design.high,
            {
                **info,
                "controller_model": self.design.model_entry,
                "mpc": asdict(self.settings.algo.params),
            },
            **policy_signals(meta),
        )


def resume_checkpoint(settings: RunSettings, run: RunDir) -> dict[str, Any] | None:
    """With ``resume=true``, the run's last checkpoint, checked against its config; None
    otherwise and for a designed controller (designed again: it has no checkpoint)."""
    if not (settings.resume and settings.algo.trained):
        return None
    checkpoint = load_checkpoint(run.checkpoint)
    check_resume(checkpoint["config"], settings.config)
    return checkpoint


def build_agent(settings: RunSettings, path: Path, td, meta, model, progress: bool):
    """The run's agent, built: a designed MPC, or the algorithm with the learned MPCs it
    needs designed first (the base of ``algo.residual``, the teacher of ``algo.teacher``)."""
    if not settings.algo.trained:
        return MPCAgent.build(settings, path, td, meta, model, progress)
    if settings.algo.mpc_designs and Stand.from_meta(meta).partial:
        what = settings.algo.mpc_designs[0][0]
        raise ConfigError(
            f"{what}: a learned MPC inside a trained actor is not built for a measuring "
            "roll's stand (zones a strip leaves uncovered: its cost needs each sample's "
            "coverage, which the residual and the teacher do not pass); train without it, or "
            "use algo=mpc"
        )
    designed = {
        what: design_for_run(settings, params, path, td, meta, progress)
        for what, params in settings.algo.mpc_designs
    }
    base = designed.get("algo.residual.base=mpc")
    teacher = designed.get("algo.teacher.base=mpc")
    return Agent.build(settings, td, meta, model, base, teacher)
