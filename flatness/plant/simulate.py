"""Roll the PI-controlled simulated mill over many coils and log it like a historian.

The output is the per-step log of docs/architecture.md (one row per sample: ``coil_id, step,
time_s``, the stand's flatness zones, its actuators' setpoints and its measured
disturbances) plus the actual actuator positions (``<actuator>_actual``) and the strip
width (``width_mm``), which a historian export may or may not carry.

Row ``t`` of a coil holds the flatness measured at sample ``t``, the setpoints the
controller sent after seeing it, and the actuator positions and measured disturbances at
the time of the measurement.

The plant is rolled directly (:func:`roll_coils`), as :class:`~flatness.envs.MillEnv` under
TorchRL's ``InitTracker`` rolls it (the same random numbers; tested), so that the plant's
floor needs no environment.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd
import torch
from tensordict import TensorDict

from flatness.controllers.pi import PIController, PIParams
from flatness.plant.mill import MillParams, MillPlant
from flatness.schema import ConfigError
from flatness.stand import STRIP_WIDTH, Stand, paper


def chunk_seeds(seed: int, chunk: int) -> tuple[int, int]:
    """Independent plant and controller seeds for one chunk of coils."""
    plant_seed, ctrl_seed = np.random.SeedSequence([int(seed), int(chunk)]).generate_state(2)
    return int(plant_seed), int(ctrl_seed)


def simulate_log(
    num_coils: int = 100,
    coil_length: int = 1000,
    seed: int = 0,
    mill: MillParams | None = None,
    controller: PIParams | None = None,
    stand: Stand | None = None,
    batch_coils: int | None = None,
    coil_gap_s: float = 60.0,
    on_step: Callable[[int], None] | None = None,
    target: list[float] | tuple[float, ...] | None = None,
) -> pd.DataFrame:
    """Simulate ``num_coils`` coils of ``coil_length`` samples under PI control.

    Args:
        num_coils: coils to roll (``C >= 1``).
        coil_length: samples per coil (``T >= 2``, so that each coil has a transition).
        seed: one seed for everything; the same seed gives the same log.
        mill, controller: plant and PI parameters (defaults: the embedded mill).
        stand: the stand's description (its signals, bounds and target); default the paper's.
        batch_coils: coils simulated in parallel (default: all at once).
        coil_gap_s: idle time between coils on the log's clock.
        on_step: called with the number of coil-samples done after each step (progress).
        target: the flatness target at the sensors [I] the PI regulates to (``mdp.target``;
            default the stand's).

    Returns:
        The per-step log as a DataFrame, sorted by coil then step; a zone that reports
        tension stress in N/mm2, as the mill logs it (:attr:`flatness.stand.Zone.to_i`).

    Example:
        >>> log = simulate_log(num_coils=2, coil_length=5, seed=0)
        >>> log.shape[0], list(log.columns[:4])
        (10, ['coil_id', 'step', 'time_s', 'flatness_1'])
    """
    for key, value, least in (("num_coils", num_coils, 1), ("coil_length", coil_length, 2)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ConfigError(f"data.{key} must be an integer >= {least}, got {value!r}")
    batch = num_coils if batch_coils is None else batch_coils
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ConfigError(f"data.batch_coils must be an integer >= 1, got {batch_coils!r}")
    mill = mill if mill is not None else MillParams()
    stand = paper() if stand is None else stand  # the plant checks it is the twin
    dt = mill.sample_period_s
    frames = []
    for chunk, start in enumerate(range(0, num_coils, batch)):
        n = min(batch, num_coils - start)
        plant_seed, ctrl_seed = chunk_seeds(seed, chunk)
        plant = MillPlant(mill, batch_size=n, stand=stand, seed=plant_seed)
        pi = PIController(controller, n, dt, stand=stand, seed=ctrl_seed, target=target, mill=mill)
        callback = None if on_step is None else (lambda n=n: on_step(n))
        obs, act = roll_coils(plant, pi, coil_length, callback)
        obs, act = obs.numpy(), act.numpy()  # [n, T, zones + 2 A + D], [n, T, A]
        coil = np.arange(start, start + n)
        step = np.arange(coil_length)
        cols: dict[str, np.ndarray] = {
            "coil_id": np.repeat(coil + 1, coil_length).astype(np.int64),
            "step": np.tile(step, n).astype(np.int64),
            "time_s": (coil[:, None] * (coil_length * dt + coil_gap_s) + step[None] * dt).ravel(),
        }
        for j, zone in enumerate(stand.zones):  # in the shapemeter's unit, as a mill logs it
            cols[zone.name] = obs[..., j].ravel() / np.float32(zone.to_i)
        for j, name in enumerate(stand.action_names):
            cols[name] = act[..., j].ravel()
        for j, name in enumerate(stand.disturbance_names):
            cols[name] = obs[..., stand.n_flatness + stand.n_actions + j].ravel()
        for j, name in enumerate(stand.actual_names):
            cols[name] = obs[..., stand.n_flatness + j].ravel()
        cols[STRIP_WIDTH] = np.repeat(plant.width_mm.numpy(), coil_length)
        frames.append(pd.DataFrame(cols))
    return pd.concat(frames, ignore_index=True)


@torch.no_grad()
def roll_coils(
    plant: MillPlant,
    controller,
    steps: int,
    on_step: Callable[[], None] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Start a coil in every row of ``plant`` and roll ``steps`` samples under
    ``controller`` (a TensorDict module reading ``observation``, ``is_init`` and, where the
    stand has them, the measured ``disturbance``, writing ``action``): ``(observations [B,
    T, zones + actuators + disturbances], setpoints [B, T, actuators])``, each observation
    the measured flatness, the actual positions and the measured disturbances before the
    setpoints that follow it.

    Example:
        >>> plant = MillPlant(batch_size=2, seed=0)
        >>> obs, act = roll_coils(plant, PIController(batch_size=2, seed=1), 5)
        >>> tuple(obs.shape), tuple(act.shape)
        ((2, 5, 8), (2, 5, 4))
    """
    b = plant.batch_size
    measured = plant.reset()
    is_init = torch.ones(b, 1, dtype=torch.bool)
    observations, actions = [], []
    for _ in range(steps):
        disturbance = plant.measured_disturbance
        observation = torch.cat((measured, plant.actual, disturbance), -1)
        entries = {"observation": observation, "is_init": is_init, "disturbance": disturbance}
        entries[STRIP_WIDTH] = plant.width_mm.unsqueeze(-1)  # the PI's on a measuring roll
        td = TensorDict(entries, batch_size=[b])
        action = controller(td).get("action")
        observations.append(observation)
        actions.append(action)
        measured = plant.step(action.cpu())
        is_init = torch.zeros_like(is_init)
        if on_step is not None:
            on_step()
    return torch.stack(observations, 1), torch.stack(actions, 1)
