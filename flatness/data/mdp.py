"""The MDP builder: from a per-step log to transitions in TorchRL's offline layout.

``paper`` (Deng et al. 2023): observation = the four flatness values, action = the four
actuator setpoints, reward (Eq. 9) = ``-mean_i |flatness_i|`` of the next observation.
``markov``: the observation also holds the four actual actuator positions (columns
``<actuator>_actual``), which makes the state Markov under actuator lag.

Transitions never cross a coil boundary; the last transition of a coil is *truncated*
(rolling goes on), never *terminated*.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch
from tensordict import TensorDict

from flatness import schema
from flatness.schema import ConfigError

MDPS = ("paper", "markov")


def observation_names(mdp: str) -> tuple[str, ...]:
    """Names of the observation entries for ``mdp``."""
    if mdp == "paper":
        return schema.FLATNESS_NAMES
    if mdp == "markov":
        return schema.FLATNESS_NAMES + schema.ACTUAL_NAMES
    raise ConfigError(f"mdp.name must be one of {MDPS}, got {mdp!r}")


def build_transitions(log: pd.DataFrame, mdp: str = "paper") -> tuple[TensorDict, list]:
    """Turn a per-step log into a transition TensorDict.

    Args:
        log: per-step log (DESIGN.md historian format), any row order.
        mdp: ``"paper"`` or ``"markov"``.

    Returns:
        ``(td, coil_ids)``: ``td`` has batch ``[n]`` and keys ``observation``, ``action``,
        ``done/terminated/truncated`` and under ``next``: ``observation``, ``reward``,
        ``done``, ``terminated``, ``truncated``; plus ``coil_id`` (an index into
        ``coil_ids``, the sorted original ids) and ``step``.

    Example:
        >>> import pandas as pd
        >>> from flatness.plant.simulate import simulate_log
        >>> td, coils = build_transitions(simulate_log(num_coils=2, coil_length=4))
        >>> td.batch_size, int(td["next", "truncated"].sum()), coils
        (torch.Size([6]), 2, [1, 2])
    """
    obs_names = observation_names(mdp)
    missing = [c for c in ("coil_id", "step", *obs_names, *schema.ACTION_NAMES) if c not in log]
    if missing:
        raise ValueError(f"mdp {mdp!r} needs column(s) {missing}, which the log does not have")
    log = log.sort_values(["coil_id", "step"], kind="stable")
    codes, coil_ids = pd.factorize(log["coil_id"], sort=True)
    obs = log[list(obs_names)].to_numpy(np.float32)
    act = log[list(schema.ACTION_NAMES)].to_numpy(np.float32)
    step = log["step"].to_numpy(np.int64)
    same_coil = codes[1:] == codes[:-1]
    i = np.flatnonzero(same_coil)  # transition from row i to row i + 1
    last = np.ones(len(codes), dtype=bool)
    last[:-1] = ~same_coil  # row is the last of its coil
    n = len(i)
    flatness_next = obs[i + 1, : schema.N_FLATNESS]
    truncated = torch.from_numpy(last[i + 1]).unsqueeze(-1)
    false = torch.zeros(n, 1, dtype=torch.bool)
    td = TensorDict(
        {
            "observation": torch.from_numpy(obs[i]),
            "action": torch.from_numpy(act[i]),
            "done": false,
            "terminated": false.clone(),
            "truncated": false.clone(),
            "next": {
                "observation": torch.from_numpy(obs[i + 1]),
                "reward": -torch.from_numpy(np.abs(flatness_next).mean(-1, keepdims=True)),
                "done": truncated.clone(),
                "terminated": false.clone(),
                "truncated": truncated,
            },
            "coil_id": torch.from_numpy(codes[i].astype(np.int64)),
            "step": torch.from_numpy(step[i]),
        },
        batch_size=[n],
    )
    return td, [v.item() if hasattr(v, "item") else v for v in coil_ids]
