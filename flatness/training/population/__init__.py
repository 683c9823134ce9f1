"""Populations: the runs of a sweep group trained together, one batched update for all.

==========  ===================================================================================
``groups``  which runs train together: :data:`GROUPED_KEYS`, :func:`group_key`, :func:`groups_of`
``stacked`` :class:`Population`: K SQL runs' networks stacked, one batched update with
            per-member batches, α and noise, Adam moments and non-finite checks;
            :class:`MemberRandom` (each member's stream of torch's random numbers);
            :func:`population_blocker` (why a run cannot join)
``losses``  the batched SQL losses :class:`Population` computes (its critics' and actor's)
``loop``    :func:`train_population`: each member started and finished as its lone run, the
            loop shared (:class:`PopulationLoop`, :class:`SharedSampler`)
==========  ===================================================================================

``hydra/launcher=population`` (``hydra_plugins/flatness_population/``) is the thin adapter
that sets the sweep's jobs up as Hydra does and hands each population to
:func:`train_population`. May import: everything below ``training`` and the rest of
``flatness.training``; never ``report``, ``export`` or ``cli``.
"""

from flatness.training.population.groups import GROUPED_KEYS, group_key, groups_of
from flatness.training.population.loop import PopulationLoop, SharedSampler, train_population
from flatness.training.population.stacked import (
    PER_MEMBER,
    MemberRandom,
    Population,
    PopulationStep,
    population_blocker,
)

__all__ = [
    "GROUPED_KEYS",
    "PER_MEMBER",
    "MemberRandom",
    "Population",
    "PopulationLoop",
    "PopulationStep",
    "SharedSampler",
    "group_key",
    "groups_of",
    "population_blocker",
    "train_population",
]
