"""What every flatness environment shares (:class:`~flatness.envs.MillEnv`,
:class:`~flatness.envs.PNNEnv`): the specs and the step output with the reward against
``mdp.target`` (paper Eq. 9 at zero target), so that evaluation code cannot tell the
environments apart."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from flatness.schema import ConfigError
from flatness.stand import STRIP_WIDTH, Stand, paper


def set_flatness_specs(
    env: EnvBase,
    obs_dim: int,
    low: torch.Tensor,
    high: torch.Tensor,
    *extra: str,
    coverage: bool = False,
) -> None:
    """The specs every flatness environment shares (MillEnv, PNNEnv): ``observation``
    ``[B, obs_dim]``, ``flatness`` ``[B, zones]`` (the measured flatness, whatever the
    observation holds; what evaluations score; as many zones as ``env.target`` has), the
    measured ``disturbance`` ``[B, env.n_disturbances]`` where the stand has any (the
    observation's last entries; what a controller feeds forward), plus ``[B, 1]`` entries
    named in ``extra``, the bounded physical action, a ``[B, 1]`` reward and the done /
    terminated / truncated flags; with ``coverage`` (a measuring roll's stand) which zones
    the strip covers, ``coverage`` ``[B, zones]``, and the strip's width ``[B, 1]``
    (:data:`flatness.stand.STRIP_WIDTH`)."""
    b, dev = int(env.batch_size[0]), env.device
    entries = {
        "observation": Unbounded(shape=(b, obs_dim), dtype=torch.float32, device=dev),
        "flatness": Unbounded(shape=(b, len(env.target)), dtype=torch.float32, device=dev),
    }
    d = n_disturbances(env)
    if d:
        entries["disturbance"] = Unbounded(shape=(b, d), dtype=torch.float32, device=dev)
    entries.update({k: Unbounded(shape=(b, 1), dtype=torch.float32, device=dev) for k in extra})
    if coverage:
        zones = len(env.target)
        entries["coverage"] = Categorical(2, shape=(b, zones), dtype=torch.bool, device=dev)
        entries[STRIP_WIDTH] = Unbounded(shape=(b, 1), dtype=torch.float32, device=dev)
    env.observation_spec = Composite(**entries, shape=(b,))
    env.action_spec = Bounded(
        low=low.to(dev).expand(b, -1).clone(),
        high=high.to(dev).expand(b, -1).clone(),
        shape=(b, len(low)),
        dtype=torch.float32,
        device=dev,
    )
    env.reward_spec = Unbounded(shape=(b, 1), dtype=torch.float32, device=dev)
    flag = lambda: Categorical(2, shape=(b, 1), dtype=torch.bool, device=dev)  # noqa: E731
    env.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(b,))


def zone_mean(values: torch.Tensor, coverage: torch.Tensor | None = None) -> torch.Tensor:
    """The mean over the zones (the last dimension) of ``values``, over the covered ones
    where ``coverage`` says which (0 where none is), ``[..., 1]``."""
    if coverage is None:
        return values.mean(-1, keepdim=True)
    c = coverage.to(values.dtype)
    return (values * c).sum(-1, keepdim=True) / c.sum(-1, keepdim=True).clamp_min(1.0)


def flatness_output(
    env: EnvBase,
    observation: torch.Tensor,
    truncated: torch.Tensor | None = None,
    coverage: torch.Tensor | None = None,
    **extra,
) -> TensorDict:
    """A reset output (``truncated=None``) or a step output with the reward
    ``-mean_i |flatness_i - target_i|`` of the observation's first entries, one per zone
    (paper Eq. 9 at zero target; ``env.target``, ``mdp.target``), and those at ``flatness``;
    never terminated. ``coverage`` ``[B, zones]``: the zones the strip covers (a measuring
    roll's), the only ones the reward averages over, given beside (``coverage``)."""
    dev, zones = env.device, len(env.target)
    false = torch.zeros(*env.batch_size, 1, dtype=torch.bool, device=dev)
    out = {
        "observation": observation.to(dev),
        "flatness": observation[..., :zones].to(dev),
        **{k: v.to(dev) for k, v in extra.items()},
    }
    if coverage is not None:
        out["coverage"] = coverage.to(dev)
    d = n_disturbances(env)
    if d:
        out["disturbance"] = observation[..., -d:].to(dev)
    if truncated is None:
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
    else:
        truncated = truncated.reshape(*env.batch_size, 1).to(dev)
        err = observation[..., :zones] - env.target.to(observation)
        out.update(
            reward=-zone_mean(err.abs(), coverage).to(dev),
            done=truncated.clone(),
            terminated=torch.zeros_like(truncated),
            truncated=truncated,
        )
    return TensorDict(out, batch_size=env.batch_size, device=dev)


def n_disturbances(env: EnvBase) -> int:
    """How many measured disturbances an environment's observation ends with."""
    return int(getattr(env, "n_disturbances", 0))


def target_tensor(target, stand: Stand | int | None = None) -> torch.Tensor:
    """``mdp.target`` as the ``[zones]`` tensor an environment holds: default the stand's
    (the paper's stand when none is given; zero at each zone where ``stand`` is a number of
    zones, as a model's environment knows it)."""
    if isinstance(stand, int):
        default, zones = (0.0,) * stand, stand
    else:
        stand = paper() if stand is None else stand
        default, zones = stand.target, stand.n_flatness
    target = default if target is None else target
    t = torch.as_tensor(list(target), dtype=torch.float32).reshape(-1)
    if t.shape != (zones,) or not torch.isfinite(t).all():
        raise ValueError(f"target must be {zones} finite values [I], got {target!r}")
    return t


def start_coverage(part, rows: torch.Tensor | None = None) -> dict[str, Any]:
    """A model env's ``coverage`` argument (:class:`PoolCoverage`) for starts at ``rows``
    (None: every row) of a dataset slice ``part``: which zones each start's strip covers and
    its width, on a measuring roll's stand; nothing on any other (no ``coverage`` stored)."""
    if "coverage" not in part.keys():
        return {}
    covered, width = part["coverage"], part[STRIP_WIDTH].reshape(-1)
    if rows is not None:
        covered, width = covered[rows], width[rows]
    return {"coverage": (covered, width)}


class PoolCoverage:
    """What a learned model's env (PNNEnv, OffsetFreeEnv) knows of the strip on a measuring
    roll's stand: per entry of its pool of starts which zones the strip covers and its width
    (``coverage``: ``([N, zones] bool, [N] mm)``, the dataset's at those rows), and per
    episode the drawn start's, held for the episode (a coil's strip). A zone off the strip
    holds the target in the emitted observation, as in the dataset, and the reward and the
    disturbance average over the covered ones only; without ``coverage`` (every other
    stand) it does nothing."""

    def __init__(self, env: EnvBase, coverage, pool_size: int) -> None:
        self.pool = None
        if coverage is None:
            return
        covered, width = (torch.as_tensor(x).to(env.device) for x in coverage)
        if covered.shape != (pool_size, len(env.target)) or width.shape != (pool_size,):
            raise ConfigError(
                f"coverage must be ([{pool_size}, {len(env.target)}] bool, [{pool_size}] mm) "
                f"for a pool of {pool_size} starts, got {tuple(covered.shape)}, "
                f"{tuple(width.shape)}"
            )
        self.pool = (covered.bool(), width.float())
        self.target = env.target
        dev = env.device
        self.covered = torch.ones(*env.batch_size, len(env.target), dtype=torch.bool, device=dev)
        self.width = torch.zeros(*env.batch_size, 1, device=dev)

    def reset(self, rows: torch.Tensor, idx: torch.Tensor) -> None:
        """Episodes of ``rows`` start from the pool's entries ``idx``."""
        if self.pool is not None:
            self.covered = torch.where(rows[:, None], self.pool[0][idx], self.covered)
            self.width = torch.where(rows[:, None], self.pool[1][idx, None], self.width)

    def fill(self, flatness: torch.Tensor) -> torch.Tensor:
        """``flatness`` ``[..., B, zones]`` with the target at the zones off the strip."""
        if self.pool is None:
            return flatness
        return torch.where(self.covered, flatness, self.target.to(flatness))

    def filled(self, observation: torch.Tensor, zones: int) -> torch.Tensor:
        """``observation`` ``[B, ...]`` with the target at its first ``zones`` entries where
        they are off the strip (the start of an episode, as the dataset holds it)."""
        if self.pool is None:
            return observation
        return torch.cat((self.fill(observation[:, :zones]), observation[:, zones:]), -1)

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """The mean over the zones of ``values`` ``[B, zones]``, over the covered ones."""
        return zone_mean(values, None if self.pool is None else self.covered)

    def output(self) -> dict[str, torch.Tensor]:
        """What a step or reset output carries beside (``flatness_output``'s arguments)."""
        if self.pool is None:
            return {}
        return {"coverage": self.covered.clone(), STRIP_WIDTH: self.width.clone()}
