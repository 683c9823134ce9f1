"""The runs of a sweep group trained together in one process: one batched update for all.

:func:`train_population` takes the settings and run directories of K runs (a group of a
multirun that differ only in ``seed``, the scalars of
:data:`~flatness.training.population.PER_MEMBER` and the actor's and critics' learning
rates, which ``hydra/launcher=population`` forms) and runs each as
:func:`flatness.training.train` would: every member is started
(:func:`~flatness.training.start_job`: its dataset, its evaluation model, its networks seeded
by its own seed, its replay buffer with its own generator, its checkpoint restored with
``resume=true``) and finished (:func:`~flatness.training.finish_job`: its comparison,
``policy.pt``, ``summary.json``) alone; only the training loop is shared
(:class:`PopulationLoop`, one :class:`~flatness.training.population.Population` update per
step). Each member's run directory then holds exactly what its lone run would hold, its
checkpoints in the lone run's format, so ``flatness-report`` reads it and ``resume=true``
continues it, in a population or alone.

A member that cannot share the update (not SQL, model rollouts, a residual, gradient
clipping, ...: :func:`~flatness.training.population.population_blocker`) trains alone,
after the population; members resumed from different updates form separate populations. A
member whose training fails (a non-finite loss) is stopped alone, with its last good
checkpoint kept, as in a sweep of lone runs; a member that fails to start (a config or data
error) fails alone.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import RandomSampler

from flatness.runs import save_checkpoint
from flatness.training.job import Job, finish_job, run_job, start_job
from flatness.training.loop import HALT_ENV, ScheduleParams, log_row, progress_bar, train_row
from flatness.training.population.stacked import MemberRandom, Population, population_blocker
from flatness.training.settings import RunSettings


@dataclass
class _Member:
    """One member's bookkeeping in the loop."""

    job: Job
    sums: dict[str, torch.Tensor] = field(default_factory=dict)
    count: int = 0
    last_checkpoint: int = 0
    error: BaseException | None = None


def _compact(obj: Any) -> Any:
    """``obj`` with every tensor copied out of the population's stacks (a member's
    parameters are views of them; saved as they are, each checkpoint would hold all K)."""
    if isinstance(obj, torch.Tensor):
        return obj.clone() if obj.untyped_storage().nbytes() > obj.nbytes else obj
    if isinstance(obj, dict):
        return {k: _compact(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_compact(v) for v in obj)
    return obj


class SharedSampler:
    """The members' batches, ``[K, batch]``, each drawn as its lone run draws it.

    Members that sample uniformly (TorchRL's ``RandomSampler``) from the same dataset split
    share one storage (:meth:`share`: the first member's; the others' copies are let go):
    a step is then K index draws, each from the member's own generator exactly as
    ``RandomSampler`` draws it, and one gather for all (:meth:`of_jobs`; None where the
    members' buffers are not so, and each member's own ``sample()`` is stacked instead).

    Args:
        storage: the shared storage (a :class:`~flatness.data.replay.GatherStorage`).
        batch_size: rows per member.
        generators: each member's generator, by member index.
    """

    def __init__(self, storage, batch_size: int, generators: Sequence[torch.Generator]) -> None:
        self.storage, self.batch_size, self.generators = storage, batch_size, list(generators)

    @classmethod
    def of_jobs(cls, jobs: Sequence[Job]) -> SharedSampler | None:
        buffers = [j.agent.buffer for j in jobs]
        first = buffers[0]
        shared = all(
            isinstance(b.sampler, RandomSampler)
            and b._storage is first._storage
            and b.batch_size == first.batch_size
            for b in buffers
        )
        if not shared:
            return None
        return cls(first._storage, first.batch_size, [j.agent.generator for j in jobs])

    @staticmethod
    def share(job: Job, storages: dict[tuple, Any]) -> None:
        """Let ``job``'s buffer use the storage of an earlier member of the same dataset,
        split and buffer options (``storages``, filled as members come), its own copy let go."""
        buffer, s = job.agent.buffer, job.settings
        if not isinstance(buffer.sampler, RandomSampler):
            return
        key = (str(job.path), s.schedule.in_memory, str(s.device), buffer.batch_size)
        buffer._storage = storages.setdefault(key, buffer._storage)

    def sample(self, members: Sequence[int]) -> TensorDictBase:
        n, b = len(self.storage), self.batch_size
        index = []
        for k in members:
            g = self.generators[k]
            index.append(torch.randint(0, n, (b,), generator=g, device=g.device))
        index = torch.stack(index)  # [K, batch]
        batch = self.storage.get(index.reshape(-1).to(self.storage.device))
        batch = batch.reshape(len(members), b)
        batch.set("index", index)
        return batch


class PopulationLoop:
    """:class:`flatness.training.Loop` for the members of one population: the same
    schedule, the same rows in each member's ``metrics.csv``, the same checkpoints, with
    one batched update per step.

    Args:
        jobs: the started members (their agents' losses already in ``population``).
        population: their :class:`~flatness.training.population.Population`.
        schedule: the members' shared ``train.*``.
    """

    def __init__(
        self,
        jobs: Sequence[Job],
        population: Population,
        schedule: ScheduleParams,
        desc: str = "population",
        progress: bool = True,
    ) -> None:
        self.members = [_Member(job, last_checkpoint=job.start) for job in jobs]
        self.population, self.schedule = population, schedule
        self.desc, self.progress = desc, progress
        self.sampler = SharedSampler.of_jobs(jobs)

    def run(self, start: int) -> float:
        """Updates ``start + 1 .. steps`` of every member; returns the seconds."""
        s, pop = self.schedule, self.population
        halt = int(os.environ.get(HALT_ENV, "0") or 0)
        bar = progress_bar(s, start, self.desc, self.progress)
        t0 = time.perf_counter()
        for step in range(start + 1, s.steps + 1):
            batch = self._sample(pop.active)
            out = pop.update(batch)
            for k, terms in pop.member_terms(out).items():
                if terms is not None:
                    m = self.members[k]
                    m.count += 1
                    for name, v in terms.items():
                        m.sums[name] = m.sums[name] + v if name in m.sums else v
            for k, err in out.failed.items():
                m = self.members[k]
                err.checkpoint = (m.job.run.checkpoint, m.last_checkpoint)
                m.error = err
                m.job.metrics.write()
            if step % s.checkpoint_every == 0 or step == s.steps:
                pop.sync()  # the members' own optimisers hold their state for the checkpoints
            for k in pop.active:
                self._after_update(k, step)
            bar.update(1)
            if halt and step == halt:
                bar.close()
                for k in pop.active:
                    self.members[k].job.metrics.write()
                os._exit(75)  # a kill, as far as the run directories can tell
            if not pop.active:
                break
        bar.close()
        for k in pop.active:
            self.members[k].job.metrics.write()
        return time.perf_counter() - t0

    def _sample(self, members: list[int]) -> TensorDictBase:
        if self.sampler is not None:
            return self.sampler.sample(members)
        return torch.stack([self.members[k].job.agent.sample() for k in members])

    def _after_update(self, k: int, step: int) -> None:
        """A member's logging, evaluation and checkpoint after ``step``, as a lone run's."""
        s, m = self.schedule, self.members[k]
        metrics = m.job.metrics
        if step % s.log_every == 0:
            row = train_row(step, m.sums, m.count, m.job.agent.updater.skipped)
            log_row(metrics, m.job.logger, row)
            m.sums, m.count = {}, 0
        if step % s.eval_every == 0 or step == s.steps:
            with self.population.random.use(k):
                log_row(metrics, m.job.logger, m.job.curve_row(step))
        if step % s.log_every == 0 or step % s.eval_every == 0:
            metrics.write()
        if step % s.checkpoint_every == 0 or step == s.steps:  # synced by run()
            with self.population.random.use(k):
                state = {"step": step, **m.job.snapshot(), "metrics": metrics.rows}
            save_checkpoint(m.job.run.checkpoint, _compact(state))
            m.last_checkpoint = step


def train_population(
    settings: Sequence[RunSettings], run_dirs: Sequence[str | Path], progress: bool = True
) -> list[dict[str, Any] | BaseException]:
    """Train these runs, those that can as one population; returns, per run, its summary
    or the exception it failed with (the others go on)."""
    results: list[dict[str, Any] | BaseException | None] = [None] * len(settings)
    jobs: dict[int, Job] = {}
    states: dict[int, dict[str, torch.Tensor]] = {}
    alone: dict[int, Job] = {}
    storages: dict[tuple, Any] = {}  # one copy of each dataset split, not K
    for i, (s, run_dir) in enumerate(zip(settings, run_dirs, strict=True)):
        try:
            job = start_job(s, run_dir, progress)
        except Exception as err:  # a config or data error of this run alone
            results[i] = err
            continue
        agent = job.agent
        blocker = None if job.settings.algo.trained else "not trained"
        if blocker is None and agent.rollouts is not None:
            blocker = "model rollouts"
        if blocker is None:
            blocker = population_blocker(agent.loss, agent.updater)
        states[i] = MemberRandom.capture(s.device)
        if blocker is not None:
            alone[i] = job
            continue
        jobs[i] = job
        SharedSampler.share(job, storages)
    for group in _groups(jobs, settings):
        _train_group([jobs[i] for i in group], [states[i] for i in group], group, results, progress)
    for i, job in alone.items():  # as its lone run, from the random state it started with
        try:
            torch.set_rng_state(states[i]["cpu"])
            if "cuda" in states[i]:
                torch.cuda.set_rng_state(states[i]["cuda"], settings[i].device)
            results[i] = run_job(job, progress)
        except Exception as err:
            results[i] = err
    return results  # type: ignore[return-value]


def _groups(jobs: dict[int, Job], settings: Sequence[RunSettings]) -> list[list[int]]:
    """Members that can share an update: the same start, schedule, device, architecture."""
    groups: dict[tuple, list[int]] = {}
    for i, job in jobs.items():
        s = settings[i]
        loss = job.agent.loss
        shapes = tuple((k, tuple(v.shape)) for k, v in loss.state_dict().items())
        key = (
            job.start,
            str(s.device),
            repr(s.schedule),
            repr(s.algo.update),
            repr(replace(s.algo.optim, actor_lr=0.0, critic_lr=0.0)),  # lr: per member
            shapes,
            loss.loss_function,
            loss.actor_q_aggregation,
        )
        groups.setdefault(key, []).append(i)
    return list(groups.values())


def _train_group(jobs: list[Job], states, indices: list[int], results: list, progress) -> None:
    losses = [j.agent.loss for j in jobs]
    updaters = [j.agent.updater for j in jobs]
    population = Population(losses, updaters, states)
    schedule = jobs[0].settings.schedule
    seeds = ",".join(str(j.settings.seed) for j in jobs)
    loop = PopulationLoop(
        jobs,
        population,
        schedule,
        desc=f"{jobs[0].settings.algo.name} x{len(jobs)} (seeds {seeds})",
        progress=progress,
    )
    seconds = loop.run(jobs[0].start)
    population.sync()
    for k, (i, job) in enumerate(zip(indices, jobs, strict=True)):
        member = loop.members[k]
        if member.error is not None:
            results[i] = member.error
            continue
        try:
            with population.random.use(k):
                results[i] = finish_job(job, {"training": seconds}, progress)
        except Exception as err:
            results[i] = err
