"""Networks: actor / critic / value builders (and, later, the PNN dynamics ensemble)."""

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
from flatness.models.stacked import Plan, plan_of, run_plan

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
