"""Operating limits read off the log: what a policy that leaves this tool may be fed and do.

A controller exported for the mill (``flatness-export``) needs three things the network
itself does not know, and the mill's own log tells them:

* ``observation``: the plausible range of each observation signal. Flatness beyond
  ``data.validation.flatness_limit`` (±60 I by default) is a sensor fault, as validation
  treats it; an actual actuator position (``markov`` mdp) more than 10 % of the actuator's
  range outside its bounds is one too, and so is a measured disturbance (the force under
  gauge control) that far outside its plausible range.
* ``max_rate``: a high percentile (``rate_percentile``, 99.9 by default) of the logged
  setpoint change per sample, per actuator, over consecutive samples of the same coil in
  the train split: how fast the mill's own controller and operators move each actuator.
* ``preset``: the median setpoint at the first sample of each train coil: the setup the mill
  starts a coil with, the safe action when no valid previous setpoint is known.

:func:`logged_range` is the range of the setpoints logged on the train coils (the learned
MPC's ``bounds=logged``, the out-of-data check's setpoint range).

Example:
    >>> from flatness.data.mdp import build_transitions
    >>> from flatness.plant.simulate import simulate_log
    >>> td, _ = build_transitions(simulate_log(num_coils=4, coil_length=50))
    >>> from flatness.stand import paper
    >>> meta = {"split_ranges": {"train": [0, len(td)]}, "stand": paper().to_dict(),
    ...         "mdp": {"observation": ["flatness_1", "flatness_2", "flatness_3", "flatness_4"]}}
    >>> lim = operating_limits(td, meta, flatness_limit=60.0)
    >>> lim["observation"]["low"], len(lim["max_rate"]), lim["rate_percentile"]
    ([-60.0, -60.0, -60.0, -60.0], 4, 99.9)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from flatness.data.mdp import absolute_setpoints, policy_observation, signal_of
from flatness.data.replay import split_view
from flatness.schema import ConfigError
from flatness.stand import Stand

ACTUAL_MARGIN = 0.1  # of the actuator's range, beyond its bounds: an implausible position


def observation_limits(
    names: list[str] | tuple[str, ...], flatness_limit: float, stand: Stand
) -> tuple[list[float], list[float]]:
    """The plausible ``[low, high]`` of each observation signal (see the module docstring)."""
    bounds = stand.bounds
    low, high = [], []
    for full in names:
        name = full.split("[")[0]  # a history's "<signal>[t-<lag>]"
        base = signal_of(name)  # a setpoint in force or an actual position: its actuator
        if name in stand.flatness_names:
            low.append(-float(flatness_limit))
            high.append(float(flatness_limit))
        elif (base != name and base in bounds) or name in stand.disturbance_names:
            lo, hi = bounds[base]
            margin = ACTUAL_MARGIN * (hi - lo)
            low.append(float(lo - margin))
            high.append(float(hi + margin))
        else:
            raise ValueError(f"no plausibility rule for the observation signal {full!r}")
    return low, high


def operating_limits(
    td: TensorDictBase,
    meta: Mapping[str, Any],
    flatness_limit: float,
    rate_percentile: float = 99.9,
    split: str = "train",
    stand: Stand | None = None,
) -> dict[str, Any]:
    """Observation ranges, the logged setpoint rate limit and the preset, as plain lists.

    ``td`` holds the dataset's transitions with ``coil_id`` and ``step``; ``meta`` its
    ``split_ranges`` and ``mdp``. Increments are read as the setpoints they set
    (:func:`flatness.data.mdp.absolute_setpoints`); the observation ranges are those of what
    the policy observes (a history MDP's stacked frames). ``stand``: default the one
    ``meta`` records.
    """
    if not 0.0 < rate_percentile <= 100.0:
        raise ConfigError(f"rate_percentile must be in (0, 100], got {rate_percentile!r}")
    stand = Stand.from_meta(meta) if stand is None else stand
    start, stop = meta["split_ranges"][split]
    part = td[start:stop]
    action = absolute_setpoints(part["observation"], part["action"], meta)
    action = action.to(torch.float64).numpy()
    coil = td["coil_id"][start:stop].numpy()
    step = td["step"][start:stop].numpy()
    if len(action) < 2:
        raise ValueError(f"the {split} split has {len(action)} transitions; too few for limits")
    order = np.lexsort((step, coil))
    action, coil, step = action[order], coil[order], step[order]
    consecutive = (coil[1:] == coil[:-1]) & (step[1:] - step[:-1] == 1)
    if not consecutive.any():
        raise ValueError(f"the {split} split has no consecutive samples to read rates from")
    change = np.abs(np.diff(action, axis=0))[consecutive]
    rate = np.percentile(change, rate_percentile, axis=0)
    # an actuator the log never moves still gets a finite, positive limit
    span = np.array([a.span for a in stand.actuators])
    rate = np.maximum(rate, 1e-6 * span)
    first = np.ones(len(coil), dtype=bool)
    first[1:] = coil[1:] != coil[:-1]
    preset = np.median(action[first], axis=0)
    names = policy_observation(meta)[0] if "normalisation" in meta else meta["mdp"]["observation"]
    obs_low, obs_high = observation_limits(names, flatness_limit, stand)
    return {
        "observation": {
            "names": list(names),
            "low": obs_low,
            "high": obs_high,
            "flatness_limit": float(flatness_limit),
        },
        "max_rate": [float(r) for r in rate],
        "rate_percentile": float(rate_percentile),
        "rate_samples": int(consecutive.sum()),
        "preset": [float(p) for p in preset],
        "preset_coils": int(first.sum()),
        "source": f"{split} split of the dataset",
    }


def train_setpoints(td: TensorDictBase, meta: dict[str, Any]):
    """The train coils' observations and the setpoints logged with them."""
    train = split_view(td, meta, "train")
    obs = train["observation"].float()
    return obs, absolute_setpoints(obs, train["action"].float(), meta)


def logged_range(td: TensorDictBase, meta: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """The range ``(low, high)`` of the setpoints logged on the train coils, per actuator."""
    sp = train_setpoints(td, meta)[1]
    return sp.min(0).values, sp.max(0).values
