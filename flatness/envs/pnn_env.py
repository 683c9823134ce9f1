"""``PNNEnv``: the learned PNN ensemble as a TorchRL environment (paper Sect. 4.4).

It has the specs and keys of :class:`flatness.envs.MillEnv` — ``observation``, ``action``
(physical units, the dataset's bounds), ``reward`` (``-mean_i |flatness_i - target_i|`` of
the next observation, ``target`` = ``mdp.target``; paper Eq. 9 at zero target), ``done`` /
``terminated`` / ``truncated`` — so the evaluation code cannot tell them apart, plus
``model_disagreement``: the spread (std across the elites, averaged over the four flatness
values, I-units) of the elites' predicted means at that
step. A large disagreement says the policy has driven the model where the data is thin.

* **Reset** draws initial observations from a pool (:func:`initial_states`: the test coils
  by default, at coil starts or at any step) at random with the env's own generator, or
  in order (``draw="in_order"``: row i of the first reset gets pool entry i, and so on
  cyclically), e.g. to start where the true plant started, for a like-for-like comparison.
* **Step**, ``mode="ts1"`` (default): each row draws one elite at random per step and samples
  the next observation from its Gaussian (PETS's TS1); ``mode="mean"``: the mean of the
  elites' means, deterministic. Actions are clamped to the bounds first (the mill saturates
  there), predicted observations are clipped to the model's observation range (schema
  ranges widened to the logged data) and the clipped values counted in ``clip_count``.
* A rollout is truncated after ``horizon`` steps (default 50, the paper's evaluation
  episodes); it is never terminated.

Example:
    >>> import torch
    >>> from torchrl.envs.utils import check_env_specs
    >>> from flatness.envs import PNNEnv
    >>> from flatness.models.pnn import PNNEnsemble, PNNParams
    >>> model = PNNEnsemble(4, 4, PNNParams(ensemble_size=3, num_elites=2, hidden_sizes=[16]))
    >>> env = PNNEnv(model, torch.randn(100, 4), (-torch.ones(4), torch.ones(4)),
    ...              batch_size=8, horizon=10, seed=0)
    >>> check_env_specs(env)
    >>> td = env.rollout(10)
    >>> td["next", "model_disagreement"].shape, bool(td["next", "truncated"][:, -1].all())
    (torch.Size([8, 10, 1]), True)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from flatness.data.dataset import SPLITS
from flatness.data.mdp import absolute_setpoints, piece_offsets, previous_slice
from flatness.data.replay import split_view
from flatness.envs.specs import PoolCoverage, flatness_output, set_flatness_specs, target_tensor
from flatness.models.pnn import PNNEnsemble
from flatness.schema import ConfigError

MODES = ("ts1", "mean")
DRAWS = ("random", "in_order")
STARTS = ("coil_start", "any")


def initial_states(
    td: TensorDictBase, meta: dict[str, Any], split: str = "test", start: str = "coil_start"
) -> torch.Tensor:
    """Observations to start evaluation episodes from: one split's, at coil starts or all.

    A coil start is the first transition of a coil (or of a piece of one that validation
    split at a gap): a transition whose predecessor is of another coil or not one step back.
    """
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {SPLITS}, got {split!r}")
    if start not in STARTS:
        raise ConfigError(f"start must be one of {STARTS}, got {start!r}")
    a, b = meta["split_ranges"][split]
    if b <= a:
        raise ConfigError(f"split {split!r} of the dataset is empty; change data.split")
    part = td[a:b]
    obs = part["observation"].float().clone()
    if start == "any":
        return obs
    return obs[initial_rows(part)]


def initial_rows(part: TensorDictBase) -> torch.Tensor:
    """The rows of a split's view that start a coil or a piece of one (where
    :func:`initial_states` starts episodes with ``start="coil"``)."""
    return (piece_offsets(part["coil_id"], part["step"]) == 0).nonzero().squeeze(-1)


def steady_windows(
    td: TensorDictBase,
    meta: dict[str, Any],
    split: str = "test",
    start_step: int = 50,
    horizon: int = 1,
) -> torch.Tensor:
    """Where logged steady-rolling windows start: the rows (of ``split``'s view) of the
    transitions at step ``start_step`` or later whose coil goes on for ``horizon``
    transitions without a gap, so that the logged behaviour over the same window as a
    rollout from that state exists (rows ``r .. r + horizon - 1``).

    Raises ConfigError when there is none: the data cannot support the protocol."""
    part = split_view(td, meta, split)
    coil, step = part["coil_id"].reshape(-1), part["step"].reshape(-1)
    horizon = max(int(horizon), 1)
    r = torch.arange(max(len(step) - horizon + 1, 0))
    end = r + horizon - 1
    ok = (step[r] >= start_step) & (coil[end] == coil[r]) & (step[end] == step[r] + horizon - 1)
    if not ok.any():
        longest = int(step.max()) + 2 if len(step) else 0  # samples of the longest coil
        raise ConfigError(
            f"eval.steady_start + eval.steady_horizon = {start_step} + {horizon}: no {split} "
            f"coil has that many samples without a gap (the longest has {longest}); lower "
            "them, or evaluate with eval.protocol=paper"
        )
    return r[ok]


def steady_states(
    td: TensorDictBase,
    meta: dict[str, Any],
    split: str = "test",
    start_step: int = 50,
    horizon: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mid-coil starts for steady rolling: the observations at the starts of
    :func:`steady_windows` (after the head end, a whole logged window ahead) and the
    setpoints logged there (:func:`flatness.data.mdp.absolute_setpoints`),
    ``([N, obs_dim], [N, 4])``."""
    rows = steady_windows(td, meta, split, start_step, horizon)
    part = split_view(td, meta, split)
    obs = part["observation"][rows].float()
    return obs, absolute_setpoints(obs, part["action"][rows].float(), meta)


def check_model_env_args(batch_size: int, horizon: int, mode: str, draw: str) -> None:
    """What a learned model's env checks of its arguments (PNNEnv, OffsetFreeEnv)."""
    for name, value in (("batch_size", batch_size), ("horizon", horizon)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
    if draw not in DRAWS:
        raise ConfigError(f"draw must be one of {DRAWS}, got {draw!r}")


def draw_from_pool(env: EnvBase, tensordict: TensorDictBase | None):
    """A model env's reset draw: the rows to reset (``_reset``, default all) and, per row,
    the pool entry it starts from: at random with ``env.generator``, or ``draw="in_order"``
    cyclically from ``env._cursor`` (advanced by the rows reset). ``(rows, idx)``."""
    rows = torch.ones(env.batch_size, dtype=torch.bool, device=env.device)
    if tensordict is not None and "_reset" in tensordict.keys():
        rows = tensordict.get("_reset").reshape(env.batch_size)
    if env.draw == "in_order":
        idx = torch.zeros(env.batch_size, dtype=torch.long, device=env.device)
        k = int(rows.sum())
        idx[rows] = (env._cursor + torch.arange(k, device=env.device)) % len(env.pool)
        env._cursor = (env._cursor + k) % len(env.pool)
    else:
        idx = torch.randint(
            len(env.pool), env.batch_size, generator=env.generator, device=env.device
        )
    return rows, idx


class PNNEnv(EnvBase):
    """The PNN ensemble as an environment, ``batch_size=[B]``; see the module docstring.

    Args:
        model: a fitted :class:`~flatness.models.pnn.PNNEnsemble` (its elites are used).
        initial_states: ``[N, obs_dim]`` pool of initial observations.
        action_bounds: ``(low, high)`` of the action in physical units.
        batch_size: B rollouts in parallel.
        horizon: steps per episode (truncation).
        mode: ``"ts1"`` (random elite per row and step, sampled) or ``"mean"``.
        draw: how resets take initial states from the pool, ``"random"`` or ``"in_order"``.
        seed: seed of the env's generator (initial states, elites, noise).
        target: the flatness target at the zones [I] of the reward (``mdp.target``).
        zones: how many of the observation's first entries are flatness (default: as many
            as ``target`` has, else the whole observation, as in the paper's MDP).
        disturbances: how many of the observation's last entries are measured disturbances
            (the stand's; given at ``disturbance`` for a controller that feeds them forward).
        history: a history MDP's ``mdp.history``: the observation is one frame (the
            flatness, then the setpoints in force, then the actual positions if any), whose
            setpoints in the next state are the action as taken (clamped), not a prediction;
            :func:`flatness.evaluation.closed_loop` stacks the frames with ``CatFrames``.
        increments: the model was fitted on setpoint increments (a history MDP with
            ``mdp.action=increment``): the env still takes absolute setpoints and gives the
            model their difference from the setpoints in force.
    """

    batch_locked = True

    def __init__(
        self,
        model: PNNEnsemble,
        initial_states: torch.Tensor,
        action_bounds: tuple[Sequence[float] | torch.Tensor, Sequence[float] | torch.Tensor],
        batch_size: int = 1,
        horizon: int = 50,
        mode: str = "ts1",
        draw: str = "random",
        seed: int | None = None,
        device: str | torch.device = "cpu",
        target: Sequence[float] | None = None,
        history: int | None = None,
        increments: bool = False,
        zones: int | None = None,
        disturbances: int = 0,
        coverage: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        check_model_env_args(batch_size, horizon, mode, draw)
        pool = torch.as_tensor(initial_states, dtype=torch.float32)
        if pool.ndim != 2 or pool.shape[1] != model.obs_dim or not len(pool):
            raise ConfigError(
                f"initial_states must be [N >= 1, {model.obs_dim}], got {tuple(pool.shape)}"
            )
        super().__init__(batch_size=torch.Size([batch_size]), device=device)
        self.model = model.select(model.elites).to(device)  # only the elites, contiguous
        self.n_elites = len(model.elites)
        self.n_disturbances = int(disturbances)  # the observation's last entries
        self.pool = pool.to(device)
        self.horizon, self.mode, self.draw = horizon, mode, draw
        self.history, self.increments = history, increments
        if increments and history is None:
            raise ConfigError("increments need a history MDP's frames (history=...)")
        low, high = (torch.as_tensor(x, dtype=torch.float32).to(device) for x in action_bounds)
        self.low, self.high = low, high
        if zones is None and target is None and history is not None:
            raise ConfigError("a history MDP's frames need the zones (target=... or zones=...)")
        if zones is None:
            zones = len(list(target)) if target is not None else model.obs_dim
        self.zones = int(zones)
        self.target = target_tensor(target, self.zones).to(device)
        self.strip = PoolCoverage(self, coverage, len(pool))  # a measuring roll's
        # a history frame's setpoints in force follow its flatness
        self.previous = previous_slice((self.zones, len(low)))
        self._cursor = 0  # next pool entry for draw="in_order"
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(0 if seed is None else int(seed))
        b, d = batch_size, model.obs_dim
        self.obs = torch.zeros(b, d, device=device)
        self.step_count = torch.zeros(b, dtype=torch.long, device=device)
        self.drawn = torch.zeros(b, dtype=torch.long, device=device)  # pool rows at reset
        self.clip_count = torch.zeros(b, dtype=torch.long, device=device)  # since each reset
        self._rows = torch.arange(b, device=device)
        covered = coverage is not None
        set_flatness_specs(self, d, low, high, "model_disagreement", coverage=covered)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        rows, idx = draw_from_pool(self, tensordict)
        self.strip.reset(rows, idx)
        start = self.pool[idx]
        self.drawn = torch.where(rows, idx, self.drawn)
        self.obs = self.strip.filled(torch.where(rows.unsqueeze(-1), start, self.obs), self.zones)
        self.step_count = torch.where(rows, 0, self.step_count)
        self.clip_count = torch.where(rows, 0, self.clip_count)
        zero = torch.zeros(*self.batch_size, 1, device=self.device)
        return flatness_output(
            self, self.obs.clone(), model_disagreement=zero, **self.strip.output()
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = torch.maximum(torch.minimum(tensordict.get("action"), self.high), self.low)
        model, obs = self.model, self.obs
        given = action - obs[..., self.previous] if self.increments else action
        with torch.no_grad():
            x = model.normalize_inputs(obs, given).expand(self.n_elites, -1, -1)
            delta, raw = model.forward_normalized(x, bound=False)  # [K, B, D]
        mean = obs + model.delta_mean + model.delta_std * delta  # each elite's next-obs mean
        ensemble_mean = mean.mean(0)
        flat = (mean - ensemble_mean)[..., : self.zones]
        disagreement = self.strip.mean(flat.square().mean(0).sqrt())
        if self.mode == "mean":
            nxt = ensemble_mean
        else:  # TS1: one elite per row, its Gaussian sampled (variance only where needed)
            k = torch.randint(
                self.n_elites, self.batch_size, generator=self.generator, device=self.device
            )
            logvar = model.bound_logvar(raw[k, self._rows], k)
            noise = torch.randn(obs.shape, generator=self.generator, device=self.device)
            nxt = mean[k, self._rows] + model.delta_std * (0.5 * logvar).exp() * noise
        nxt, clipped = self.model.clip(nxt)
        nxt = self.strip.filled(nxt, self.zones)  # the zones off the strip: the target
        if self.history is not None:  # the setpoints in force: the action as taken
            start, stop = self.previous.start, self.previous.stop
            nxt = torch.cat((nxt[..., :start], action, nxt[..., stop:]), -1)
        self.clip_count += clipped
        self.obs = nxt
        self.step_count += 1
        done = self.step_count >= self.horizon
        return flatness_output(
            self, nxt.clone(), done, model_disagreement=disagreement, **self.strip.output()
        )

    def _set_seed(self, seed: int | None) -> None:
        self.generator.manual_seed(0 if seed is None else int(seed))
        self._cursor = 0
