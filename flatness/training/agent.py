"""What a run trains or designs: :class:`Agent` (a loss, its updater and the replay buffer;
the actor as a policy in physical units), :class:`MPCAgent` (``algo=mpc``, the learned MPC
designed from the offset-free model, nothing to train; :func:`design_mpc`, shared with the
base of ``algo.residual``) and :func:`behaviour_clone` (a mill's own data: its logged
controller cloned as its baseline)."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule

from flatness import schema
from flatness.data.limits import operating_limits
from flatness.data.mdp import increment_integration, policy_observation
from flatness.data.replay import make_replay_buffer
from flatness.evaluation import Evaluator
from flatness.evaluation.ood import logged_range
from flatness.models import physical_policy
from flatness.models.evaluation import evaluation_model
from flatness.models.mpc import LearnedMPC
from flatness.models.teacher import Teacher, ToIncrement
from flatness.objectives import NonFiniteError, build_algorithm
from flatness.objectives.model_based import ModelRollouts, model_rollouts
from flatness.runs import (
    rng_state,
    set_rng_state,
)
from flatness.schema import ConfigError
from flatness.training.policy import save_policy
from flatness.training.settings import RunSettings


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
            increment = {**increment, **_teacher_range(teacher)}
        agent = cls(settings, loss, updater, buffer, generator, obs_stats, low, high, increment)
        agent.base = base
        rollout_actor = agent.actor
        if teacher is not None:
            agent.teacher, agent.teacher_design = _teacher(teacher, low, high, increment), teacher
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
        if self.teacher is None:
            return None
        mpc = TensorDictModule(self.teacher.net, in_keys=["observation"], out_keys=["action"])
        return physical_policy(mpc.eval(), self.teacher_design.low, self.teacher_design.high)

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


def _teacher_range(teacher: DesignedMPC) -> dict[str, list[float]]:
    """The setpoints the teacher may choose (with ``bounds=logged`` the logged range): a
    distilled policy of increments integrates its moves within them, as the MPC does, so
    that it stays where the log and its teacher's model are."""
    net = teacher.net
    return {"low": net.limit_low.tolist(), "high": net.limit_high.tolist()}


def _teacher(teacher: DesignedMPC, low, high, increment: dict | None) -> Teacher:
    """The labeller of ``teacher`` for an actor of scaled setpoints between ``low`` and
    ``high`` or, with ``increment`` (:func:`flatness.data.mdp.increment_integration`), of
    increments whose spread ``low``/``high`` are."""
    if increment is None:
        if not (torch.equal(teacher.low, low) and torch.equal(teacher.high, high)):
            raise ConfigError(  # the teacher's scaled action must be the actor's
                "algo.teacher: the teacher's setpoint bounds differ from the dataset's action "
                "normalisation (Table 1 bounds); check the dataset's meta.json"
            )
        return Teacher(teacher.net)
    to_action = ToIncrement(increment["previous"], teacher.low, teacher.high, low, high)
    return Teacher(teacher.net, to_action)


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

    def teacher_policy(self) -> None:
        """No teacher: the MPC is the controller."""
        return None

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
