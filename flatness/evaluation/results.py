"""What a final comparison's results say beside the numbers: the flat views of
``summary.json``, which PI the policy was compared with, and the labels of the traced
episode (the logged coil it starts from, the signals' tags, units and bounds)."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from flatness.evaluation.protocols import PROTOCOLS
from flatness.stand import Stand


def trace_signals(meta: dict[str, Any]) -> list[dict[str, Any]]:
    """How the report labels the traced signals: for each flatness and actuator signal its
    name on the stand, its tag (the column of the mill's log it came from: ``data.columns``
    of a historian export, the signal's name for the simulator), unit, bounds and
    description."""
    columns = (meta.get("source", {}).get("config") or {}).get("columns") or {}
    stand = Stand.from_meta(meta)
    return [
        {
            "name": s.name,
            "kind": kind,
            "tag": columns.get(s.name) or s.name,
            "unit": "I" if kind == "flatness" else s.unit,  # zones in I, whatever reports
            "low": s.low,
            "high": s.high,
            "description": s.description,
            "label": s.label or s.name,
            **({"position": s.position} if kind == "flatness" else {}),
        }
        for kind, signals in (("flatness", stand.zones), ("action", stand.actuators))
        for s in signals
    ]


def trace_start(view: TensorDictBase, meta: dict[str, Any], observation: torch.Tensor):
    """The logged coil an evaluation episode started from: ``{"coil_id", "step"}`` of the
    first transition of ``view`` (a split) whose observation is ``observation``, or None."""
    obs = view["observation"].float()
    observation = observation.float().reshape(-1)[-obs.shape[-1] :]  # a history's newest frame
    hit = (obs == observation.reshape(1, -1)).all(-1).nonzero()
    if not len(hit):
        return None
    row = int(hit[0, 0])
    return {"coil_id": meta["coil_ids"][int(view["coil_id"][row])], "step": int(view["step"][row])}


def add_flat_views(final: dict[str, Any]) -> None:
    """The documented flat paths of ``summary.json`` beside the nested results (the same
    numbers): ``final.<env>.<protocol>.policy_mean_abs`` / ``pi_mean_abs`` and
    ``final.plant.baselines.<name>.steady.mean_abs``."""
    for where in ("pnn", "plant"):
        for protocol in PROTOCOLS:
            res = (final.get(where) or {}).get(protocol)
            if res:
                res["policy_mean_abs"] = list(res["policy"]["mean_abs"])
                res["pi_mean_abs"] = list(res["pi"]["mean_abs"])
    steady = (final.get("plant") or {}).get("steady")
    if steady:
        final["plant"]["baselines"] = {
            name: {"steady": {"mean_abs": list(b["mean_abs"])}}
            for name, b in steady.get("baselines", {}).items()
        }


# What results["pi"] names in the final comparison: the controller that made the simulated
# data, or, for a mill's own data, the tool's generic PI, which is not the mill's controller.
FACTORY_PI = "factory PI (the controller that made the simulated data)"


GENERIC_PI = (
    "generic PI (flatness.controllers.pi defaults), not the mill's controller: the mill's own "
    "baselines are the logged behaviour (and the behaviour clone, where final.reference says "
    "so)"
)


def generic_pi(final: dict[str, Any]) -> bool:
    """Whether a run's final comparison is against the tool's generic PI (a mill's own data,
    no known controller), also for runs from before the label read "generic PI"."""
    return "generic" in str(final.get("pi", ""))
