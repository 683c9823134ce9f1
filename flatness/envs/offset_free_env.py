"""``OffsetFreeEnv``: the offset-free dynamics ensemble as a TorchRL environment.

It has the specs and keys of :class:`flatness.envs.MillEnv` with ``mdp="history"`` (one frame
per step: the flatness, the setpoints in force, the actual positions where the model's log had
them; :func:`flatness.evaluation.closed_loop` stacks the frames with ``CatFrames``), the
``flatness`` and ``model_disagreement`` keys of :class:`~flatness.envs.PNNEnv` and its
constructor, so that the evaluation code takes either.

* **Warm starts.** ``initial_states`` is a pool of logged windows ``[N, W, frame]`` ending at
  each start (:func:`context_windows`, oldest first, padded at a piece's start): the env
  replays them through every member's disturbance observer, so that each starts mid-coil
  knowing the recent disturbance changes. A pool of single frames ``[N, frame]`` starts from
  rest (no recent changes), as at a coil start.
* **Step.** The action (absolute setpoints, clamped to the bounds) becomes the input change:
  the setpoints themselves, or, for a model on actual positions, its actuator model's next
  positions. The measured disturbances (the frame's last entries, e.g. the force under gauge
  control) are no action: they follow the log (``replay``, or a ``disturbance`` entry beside
  the action) or are held. Every elite predicts the next flatness from its impulse response
  and its own disturbance estimate; ``mode="ts1"`` follows one elite per episode (drawn at
  reset; a disturbance state belongs to a member) and samples its Gaussian, ``mode="mean"``
  takes the elites' mean. Each member's observer then updates from the realised flatness.
* ``model_disagreement``: the std across the elites of the predicted next flatness, averaged
  over the four values (I), as the PNN's.
* **Replaying the log's disturbance** (``replay``): given the logged frames after each
  start, the disturbance is not drawn from the members' autoregression but read off the log
  (what the log's flatness did that its own input changes do not explain, through each
  member's response): the next flatness is the logged one plus the member's response to
  the difference between the env's input changes and the logged ones. A controller that
  sets what the log set reproduces the logged flatness; another is compared with the log on
  the log's own disturbance, the model's error left in its response alone.
* Truncated after ``horizon`` steps; never terminated.

Example:
    >>> import torch
    >>> from torchrl.envs.utils import check_env_specs
    >>> from flatness.envs.offset_free_env import OffsetFreeEnv
    >>> from flatness.models.offset_free import OffsetFreeEnsemble, OffsetFreeParams
    >>> model = OffsetFreeEnsemble(OffsetFreeParams(ensemble_size=3, num_elites=2), True, 12, 4, 4)
    >>> env = OffsetFreeEnv(model, torch.zeros(5, 12), (-torch.ones(4), torch.ones(4)),
    ...                     batch_size=4, horizon=10, seed=0)
    >>> check_env_specs(env)
    >>> env.rollout(10)["next", "model_disagreement"].shape
    torch.Size([4, 10, 1])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from flatness.data.mdp import (
    absolute_setpoints,
    actual_slice,
    disturbance_part,
    history_index,
    piece_offsets,
)
from flatness.envs.pnn_env import check_model_env_args, draw_from_pool
from flatness.envs.specs import (
    PoolCoverage,
    flatness_output,
    set_flatness_specs,
    start_coverage,
    target_tensor,
)
from flatness.models.offset_free import OffsetFreeEnsemble
from flatness.schema import ConfigError
from flatness.stand import Stand


def context_windows(part: TensorDictBase, rows: torch.Tensor, length: int) -> torch.Tensor:
    """The logged frames ``[n, length, frame]`` ending at transition ``rows`` of a
    history-MDP dataset slice, oldest first, padded with a piece's first frame where it
    started less than ``length`` samples before (as ``CatFrames`` pads)."""
    offsets = piece_offsets(part["coil_id"], part["step"])
    index = history_index(offsets, length, rows)
    return part["observation"][index].float()


class OffsetFreeEnv(EnvBase):
    """The offset-free ensemble as an environment, ``batch_size=[B]``; arguments as
    :class:`~flatness.envs.PNNEnv` (``history`` and ``increments`` are accepted for the same
    call; the frames are the history MDP's whatever they say)."""

    batch_locked = True

    def __init__(
        self,
        model: OffsetFreeEnsemble,
        initial_states: torch.Tensor,
        action_bounds: tuple[Sequence[float] | torch.Tensor, Sequence[float] | torch.Tensor],
        batch_size: int = 1,
        horizon: int = 250,
        mode: str = "ts1",
        draw: str = "random",
        seed: int | None = None,
        device: str | torch.device = "cpu",
        target: Sequence[float] | None = None,
        history: int | None = None,
        increments: bool = False,
        replay: tuple[torch.Tensor, torch.Tensor] | None = None,
        disturbances: int | None = None,
        coverage: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        check_model_env_args(batch_size, horizon, mode, draw)
        pool = torch.as_tensor(initial_states, dtype=torch.float32)
        if pool.ndim == 2:
            pool = pool.unsqueeze(1)
        if pool.ndim != 3 or pool.shape[-1] != model.frame or not len(pool):
            raise ConfigError(
                f"initial_states must be [N >= 1, {model.frame}] frames or [N, W, {model.frame}] "
                f"windows, got {tuple(torch.as_tensor(initial_states).shape)}"
            )
        super().__init__(batch_size=torch.Size([batch_size]), device=device)
        self.model = model.select(model.elites).to(device)
        self.n_elites = len(model.elites)
        self.pool = pool.to(device)
        self.horizon, self.mode, self.draw = horizon, mode, draw
        self.history, self.increments = history, increments
        self.zones = F = model.zones
        self.n_disturbances = model.disturbances  # ``disturbances``: as PNNEnv's, the model's
        if disturbances is not None and disturbances != model.disturbances:
            raise ConfigError(
                f"disturbances={disturbances}, but the model has {model.disturbances} inputs "
                "of measured disturbances"
            )
        self.target = target_tensor(target, F).to(device)
        self.strip = PoolCoverage(self, coverage, len(pool))  # a measuring roll's
        self._cursor = 0
        low, high = (torch.as_tensor(x, dtype=torch.float32).to(device) for x in action_bounds)
        self.low, self.high = low, high
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(0 if seed is None else int(seed))
        p = self.model.params
        b, k = batch_size, self.n_elites
        # B as [K, lags * actuators, sensors] for one matmul per step
        self.B_flat = self.model.B.reshape(k, -1, F).contiguous()
        inputs = model.actuators + model.disturbances
        self.du = torch.zeros(b, p.lags, inputs, device=device)  # newest first
        self.dw = torch.zeros(k, b, p.ar_order, F, device=device)  # newest first
        self.frame = torch.zeros(b, model.frame, device=device)
        self.member = torch.zeros(b, dtype=torch.long, device=device)
        self.step_count = torch.zeros(b, dtype=torch.long, device=device)
        self.drawn = torch.zeros(b, dtype=torch.long, device=device)
        self._rows = torch.arange(b, device=device)
        covered = coverage is not None
        set_flatness_specs(self, model.frame, low, high, "model_disagreement", coverage=covered)
        self.replay = None
        if replay is not None:
            self._set_replay(*replay)

    def _set_replay(self, frames: torch.Tensor, rows: torch.Tensor) -> None:
        """``frames`` ``[R, frame]``: logged frames; ``rows`` ``[N]``: for each pool entry the
        row of ``frames`` that follows its last frame (``frames[rows[i] + t]`` is the frame
        ``t + 1`` samples after the start, for ``t < horizon``)."""
        frames = torch.as_tensor(frames, dtype=torch.float32).to(self.device)
        rows = torch.as_tensor(rows, dtype=torch.long).to(self.device)
        if frames.ndim != 2 or frames.shape[-1] != self.model.frame:
            raise ConfigError(
                f"replay frames must be [R, {self.model.frame}], got {tuple(frames.shape)}"
            )
        if rows.shape != (len(self.pool),):
            raise ConfigError(
                f"replay needs one row per pool entry ({len(self.pool)}), got {tuple(rows.shape)}"
            )
        if len(rows) and (int(rows.min()) < 0 or int(rows.max()) + self.horizon > len(frames)):
            raise ConfigError(
                f"replay: the log holds fewer than horizon={self.horizon} frames after a start"
            )
        b = self.batch_size[0]
        self.replay = (frames, rows)
        self.logged = torch.zeros(b, self.model.frame, device=self.device)  # the log's frame
        self.du_logged = torch.zeros_like(self.du)  # the log's input changes, newest first
        self.replay_row = torch.zeros(b, dtype=torch.long, device=self.device)

    # ------------------------------------------------------------------ the model
    def _predict(self, du: torch.Tensor, dw: torch.Tensor, y: torch.Tensor):
        """Every elite's next-flatness mean ``[K, B, 4]`` and its input response
        ``[K, B, 4]`` for input changes ``du`` ``[B, lags, 4]`` (newest first) and the
        members' disturbance changes ``dw`` ``[K, B, P, 4]``."""
        response = self._response(du)
        dist = torch.einsum("kbpf,kpgf->kbg", dw, self.model.phi)
        return y + response + dist, response

    def _response(self, du: torch.Tensor) -> torch.Tensor:
        """Every elite's response ``[K, B, 4]`` to input changes ``du`` ``[B, lags, 4]``
        (newest first)."""
        x = du[:, self.model.params.delay :].reshape(len(du), -1)  # as flattened in B_flat
        return torch.matmul(x, self.B_flat)

    def _advance(self, rows, du_new, y_new, response):
        """Shift the histories of ``rows`` (None: all): the new input change and each
        member's observed disturbance change ``Δy - response``."""
        du = torch.cat((du_new.unsqueeze(1), self.du[:, :-1]), 1)
        self.du = du if rows is None else torch.where(rows[:, None, None], du, self.du)
        if self.dw.shape[2]:
            dy = y_new - self.frame[:, : self.zones]
            new = (dy.unsqueeze(0) - response).unsqueeze(2)
            dw = torch.cat((new, self.dw[:, :, :-1]), 2)
            self.dw = dw if rows is None else torch.where(rows[None, :, None, None], dw, self.dw)

    def _warm(self, rows: torch.Tensor, windows: torch.Tensor) -> None:
        """Replay logged windows ``[B, W, frame]`` through the observers of ``rows``."""
        self.du[rows] = 0.0
        self.dw[:, rows] = 0.0
        self.frame = torch.where(rows[:, None], windows[:, 0], self.frame)
        for t in range(1, windows.shape[1]):
            nxt = windows[:, t]
            du_new = self.model.inputs(nxt) - self.model.inputs(self.frame)
            du = torch.cat((du_new.unsqueeze(1), self.du[:, :-1]), 1)
            _, response = self._predict(du, self.dw, self.frame[:, : self.zones])
            self._advance(rows, du_new, nxt[:, : self.zones], response)
            self.frame = torch.where(rows[:, None], nxt, self.frame)

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        rows, idx = draw_from_pool(self, tensordict)
        self.strip.reset(rows, idx)
        member = torch.randint(
            self.n_elites, self.batch_size, generator=self.generator, device=self.device
        )
        self.member = torch.where(rows, member, self.member)
        self.drawn = torch.where(rows, idx, self.drawn)
        self._warm(rows, self.pool[idx])
        self.frame = self.strip.filled(self.frame, self.zones)
        if self.replay is not None:
            self.logged = torch.where(rows[:, None], self.frame, self.logged)
            self.du_logged = torch.where(rows[:, None, None], self.du, self.du_logged)
            self.replay_row = torch.where(rows, self.replay[1][idx], self.replay_row)
        self.step_count = torch.where(rows, 0, self.step_count)
        zero = torch.zeros(*self.batch_size, 1, device=self.device)
        return flatness_output(
            self, self.frame.clone(), model_disagreement=zero, **self.strip.output()
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = torch.maximum(torch.minimum(tensordict.get("action"), self.high), self.low)
        m, frame = self.model, self.frame
        logged = None if self.replay is None else self._logged_next()
        dist = self._disturbance_next(tensordict, logged)
        if m.actual:
            position = frame[:, actual_slice(m.sizes)]
            position = torch.minimum(
                torch.maximum(m.actuate(position, action), self.low), self.high
            )
            inputs = torch.cat((position, dist), -1)
        else:
            position = None
            inputs = torch.cat((action, dist), -1)
        du_new = inputs - m.inputs(frame)
        du = torch.cat((du_new.unsqueeze(1), self.du[:, :-1]), 1)
        if logged is None:
            mean, response = self._predict(du, self.dw, frame[:, : self.zones])
        else:  # no disturbance forecast: the log's own follows
            response = self._response(du)
            mean = self._replayed(response, frame[:, : self.zones], logged)
        centre = mean.mean(0)
        disagreement = self.strip.mean((mean - centre).square().mean(0).sqrt())
        if self.mode == "mean":
            y = centre
        elif self.replay is not None:  # the log's disturbance: nothing drawn
            y = mean[self.member, self._rows]
        else:
            k = self.member
            noise = torch.randn(centre.shape, generator=self.generator, device=self.device)
            y = mean[k, self._rows] + torch.einsum("bgf,bf->bg", m.noise_chol[k], noise)
        y = self.strip.fill(y)  # a zone off the strip holds the target, as logged
        self._advance(None, du_new, y, response)
        parts = [y, action] + ([position] if position is not None else []) + [dist]
        self.frame = torch.cat(parts, -1)
        self.step_count += 1
        return flatness_output(
            self,
            self.frame.clone(),
            self.step_count >= self.horizon,
            model_disagreement=disagreement,
            **self.strip.output(),
        )

    def _logged_next(self) -> torch.Tensor:
        """The logged frame that follows the current one of each episode (``replay``)."""
        frames, _ = self.replay
        return frames[self.replay_row + self.step_count]

    def _disturbance_next(self, tensordict: TensorDictBase, logged) -> torch.Tensor:
        """The measured disturbances of the next frame ``[B, disturbances]``: the log's
        (``logged``, replaying), the input's ``disturbance`` entry where it has one (the
        logged values, in an open-loop check), else those in force, held."""
        sizes, d = self.model.sizes, self.model.disturbances
        if logged is not None:
            return disturbance_part(logged, sizes)
        given = tensordict.get("disturbance", None) if d else None
        if given is not None:
            return given.to(self.frame).reshape(len(self.frame), d)
        return disturbance_part(self.frame, sizes)

    def _replayed(self, response: torch.Tensor, y: torch.Tensor, nxt: torch.Tensor):
        """Every elite's next flatness ``[K, B, 4]`` on the log's disturbance: the logged
        flatness change (to the logged frame ``nxt``) plus the response to the env's input
        changes (``response``) less the response to the logged ones; advances the logged
        frame."""
        du_new = self.model.inputs(nxt) - self.model.inputs(self.logged)
        self.du_logged = torch.cat((du_new.unsqueeze(1), self.du_logged[:, :-1]), 1)
        change = nxt[:, : self.zones] - self.logged[:, : self.zones]
        self.logged = nxt
        return y + change + response - self._response(self.du_logged)

    def _set_seed(self, seed: int | None) -> None:
        self.generator.manual_seed(0 if seed is None else int(seed))
        self._cursor = 0


@torch.no_grad()
def open_loop(
    model: OffsetFreeEnsemble,
    part: TensorDictBase,
    meta: dict,
    starts: torch.Tensor,
    k: int,
    particles: int,
    seed: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k-step open-loop prediction of the frame logged ``k`` transitions after each of
    the rows ``starts`` of a history-MDP slice, under the logged setpoints: mean and variance
    over ``particles`` TS1 episodes per start, each warm-started from the logged window
    behind it (:func:`context_windows`). ``([n, frame], [n, frame])``."""
    n = len(starts)
    pool = context_windows(part, starts, model.context)
    strip = start_coverage(part, starts)  # a measuring roll's: the zones off the strip
    if strip:
        strip["coverage"] = tuple(x.repeat_interleave(particles, 0) for x in strip["coverage"])
    env = OffsetFreeEnv(
        model,
        pool.repeat_interleave(particles, 0),
        Stand.from_meta(meta).action_bounds(),
        batch_size=n * particles,
        horizon=k,
        draw="in_order",
        seed=seed,
        target=meta["mdp"]["target"] if strip else None,
        **strip,
    )
    td = env.reset()
    obs, act = part["observation"].float(), part["action"].float()
    for j in range(k):
        rows = starts + j
        sp = absolute_setpoints(obs[rows], act[rows], meta).repeat_interleave(particles, 0)
        td["action"] = sp
        if model.disturbances:  # the logged disturbances, as the log measured them next
            nxt = part["next", "observation"][rows].float()
            td["disturbance"] = disturbance_part(nxt, meta).repeat_interleave(particles, 0)
        td = env.step(td)["next"]
    s = td["observation"].reshape(n, particles, -1)
    return s.mean(1), s.var(1, correction=1).clamp_min(1e-12)
