"""``hydra/launcher=population``: a multirun's jobs that differ only in population-able keys
trained together, one process per group (:mod:`flatness.training.population`).

    flatness-train -m experiment=paper_fig3b hydra/launcher=population

The jobs of the sweep are grouped by their config with the grouped keys
taken out (the seed, α, the policy noise and its clip): each group trains as one population,
every job's run directory written as its lone run writes it. ``max_members`` splits a large
group into populations of at most that many (by default a group is split into ``n_jobs``
parts); ``n_jobs`` runs that many populations side by side in worker processes (``threads``
torch threads each), as ``hydra/launcher=local`` runs lone jobs; on 2 cores
``hydra.launcher.n_jobs=2 hydra.launcher.threads=1`` is the faster arrangement. Jobs that
cannot share an update (another algorithm, model rollouts, ...) train alone inside their
group's process. The keys that group are ``flatness.training.population.GROUPED_KEYS``.

This module stays light (Hydra imports every module of ``hydra_plugins`` when any Hydra app
starts); setting the jobs up is :mod:`hydra_plugins.flatness_population.jobs` (Hydra and
OmegaConf only at import), the training :mod:`flatness.training.population`.
"""

from collections.abc import Sequence
from dataclasses import dataclass

from hydra.core.config_store import ConfigStore
from hydra.plugins.launcher import Launcher


@dataclass
class PopulationLauncherConf:
    _target_: str = "hydra_plugins.flatness_population.population_launcher.PopulationLauncher"
    max_members: int = 0  # members per population at most (0: a group, split in n_jobs parts)
    n_jobs: int = 1  # populations side by side, each in its own process (1: in this one)
    threads: int = 0  # torch threads per population (0: torch's default; n_jobs > 1: 1)


ConfigStore.instance().store(
    group="hydra/launcher", name="population", node=PopulationLauncherConf, provider="flatness"
)


class PopulationLauncher(Launcher):
    def __init__(self, max_members: int = 0, n_jobs: int = 1, threads: int = 0) -> None:
        self.max_members, self.n_jobs, self.threads = max_members, n_jobs, threads
        self.config = self.hydra_context = self.task_function = None

    def setup(self, *, hydra_context, task_function, config) -> None:
        self.config, self.hydra_context, self.task_function = config, hydra_context, task_function

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int):
        from hydra_plugins.flatness_population.jobs import launch

        return launch(self, job_overrides, initial_job_idx)
