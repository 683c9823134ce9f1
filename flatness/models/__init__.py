"""Models: the networks (actor, critics, value; :mod:`.networks`, :mod:`.functional`) and the
learned dynamics models — the PNN ensemble (:mod:`.pnn`) and the offset-free dynamics
ensemble (:mod:`.offset_free`) with their quality report (:mod:`.quality`) and their stage
(:mod:`.dynamics`: fit or find in the cache). The controllers built on them (the learned
MPC, the residual, the teacher) are in :mod:`flatness.controllers`, on this floor.

May import: the ground floor, ``plant``, ``data`` and ``envs`` (the same floor: the model
stage measures a model through its env); never ``controllers``, ``objectives`` or above.
"""

from flatness.models.functional import Plan, plan_of, run_plan
from flatness.models.networks import (
    ActionGuard,
    Normalize,
    QValueNet,
    Unscale,
    make_actor,
    make_critics,
    make_tanh_normal_actor,
    make_value,
    physical_policy,
    scaled_action_spec,
)

__all__ = [
    "ActionGuard",
    "Normalize",
    "Plan",
    "QValueNet",
    "Unscale",
    "make_actor",
    "make_critics",
    "make_tanh_normal_actor",
    "make_value",
    "physical_policy",
    "plan_of",
    "run_plan",
    "scaled_action_spec",
]
