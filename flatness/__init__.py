"""flatness: offline reinforcement learning for strip flatness control in cold rolling.

The package is built in floors, each importing only the floors below it (the picture and the
rule: ``docs/architecture.md``; checked by ``tests/test_architecture.py``):

======================  =========================================================
``cli``                 the commands: Hydra, config files and the command line
``report``, ``export``  figures and Markdown of runs; a policy for deployment
``training``            settings, the loop, agents, the main job, populations, ``policy.pt``
``evaluation``          protocols, yardsticks, the evaluator, the zoo's ranking
``objectives``          the losses (``SQLLoss``, FQE, model rollouts) and their updater
``models``, ``envs``    networks, evaluation models, the learned MPC; TorchRL environments
``data``                historian logs, validation, the MDPs, datasets, the replay buffer
``plant``               the simulated stand, the factory PI, the oracle
``schema``, ``params``,  signals and bounds, checked parameters, caches, the run directory
``cache``, ``runs``
======================  =========================================================

Modules that moved keep their old import path for one release (0.2), with a
``FutureWarning`` naming the new one: see :data:`MOVED`.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings

# old module -> the modules its names live in now (searched in order); removed after 0.2
MOVED: dict[str, tuple[str, ...]] = {
    "flatness.evaluate": ("flatness.evaluation",),
    "flatness.ood": ("flatness.evaluation.ood",),
    "flatness.ranking": ("flatness.evaluation.ranking",),
    "flatness.pipeline": (
        "flatness.training.settings",
        "flatness.training.job",
        "flatness.training.agent",
        "flatness.training.summary",
    ),
    "flatness.policy": ("flatness.training.policy",),
    "flatness.population": ("flatness.training.population.loop",),
    "flatness.objectives.population": (
        "flatness.training.population.stacked",
        "flatness.training.population.losses",
    ),
    "flatness.cli.population": (
        "hydra_plugins.flatness_population.jobs",
        "flatness.training.population.groups",
    ),
}


# names that moved under another name: (old module, old name) -> (new module, new name)
RENAMED: dict[tuple[str, str], tuple[str, str]] = {
    ("flatness.pipeline", "policy_info"): ("flatness.training.job", "policy_provenance"),
}


class _MovedModule(types.ModuleType):
    """An old module path: every attribute is looked up in the modules it moved to."""

    def __getattr__(self, name: str):
        if name == "__all__":  # ``from <old> import *``: the public names of the new modules
            return sorted({n for n in self.__dir__() if not n.startswith("_")})
        if name.startswith("__"):  # the import system's own attributes: never forwarded
            raise AttributeError(name)
        if (self.__name__, name) in RENAMED:
            module, new = RENAMED[self.__name__, name]
            return getattr(importlib.import_module(module), new)
        for source in MOVED[self.__name__]:
            module = importlib.import_module(source)
            if hasattr(module, name):
                return getattr(module, name)
        raise AttributeError(
            f"module {self.__name__!r} (moved to {', '.join(MOVED[self.__name__])}) has no "
            f"attribute {name!r}"
        )

    def __dir__(self) -> list[str]:
        names = set()
        for source in MOVED[self.__name__]:
            module = importlib.import_module(source)
            names.update(getattr(module, "__all__", None) or dir(module))
        return sorted(names)


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Answers an import of a path in :data:`MOVED` with a :class:`_MovedModule` and a
    ``FutureWarning`` pointing at the importing line."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec):
        return _MovedModule(spec.name)

    def exec_module(self, module) -> None:
        old, new = module.__name__, MOVED[module.__name__]
        where = new[0] if len(new) == 1 else ", ".join(new[:-1]) + " and " + new[-1]
        warnings.warn(
            f"{old} has moved: its names are now in {where}; import them from there ({old} "
            "is removed after flatness 0.2)",
            FutureWarning,
            stacklevel=2,
        )


if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
    sys.meta_path.append(_MovedFinder())
