"""Model-based offline RL (MOPO-style): the log plus short rollouts of the learned model.

Every ``refresh_every`` updates, :class:`ModelRollouts` starts ``rollout_starts`` short
rollouts (``rollout_length`` steps) of the current actor, with Gaussian exploration noise on
its scaled action, in the run's learned model (the PNN, or the offset-free ensemble for a
history MDP) from logged states of the **train** coils only, and adds the transitions to a
TorchRL replay buffer beside the logged one (``retain`` refreshes deep, oldest out first). The
reward of a model transition is Eq. 9's minus the MOPO penalty

    r̃ = r − penalty · u(s, a),   u = the model's disagreement (the std of its elites'
                                     predicted next flatness, in I, as ``model_disagreement``)

so that the actor gains nothing from leaving where the ensemble agrees (Yu et al., 2020).
:meth:`ModelRollouts.sample` gives batches of ``real_ratio`` logged and ``1 - real_ratio``
model transitions, with the keys the losses read and ``"logged"`` (true for the log's):
:class:`~flatness.objectives.SQLLoss` clones only the logged actions (its behaviour-cloning
term over the logged rows; the Q term over all), since cloning the actor's own noisy actions
on model states would only weaken the regulariser. A history MDP's rollouts start from the
logged stacked observation (the frames the policy saw there) and shift their own frames in,
so that no model transition sees an invented history.

Any loss of :mod:`flatness.objectives.recipes` takes it (``algo=mopo_sql``, ``mopo_td3bc``: the
shipped losses with a ``model_based`` block). Its replay buffer and generator are part of
a checkpoint, so a resumed run continues with the same model data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler

from flatness.data.mdp import history_index, increment_integration, piece_offsets
from flatness.data.replay import policy_history, split_view
from flatness.envs.offset_free_env import OffsetFreeEnv, context_windows
from flatness.envs.pnn_env import PNNEnv
from flatness.envs.specs import start_coverage
from flatness.models.networks import Integrate, Unscale
from flatness.models.offset_free import OffsetFreeEnsemble
from flatness.params import Params
from flatness.stand import Stand

KEYS = (
    "observation",
    "action",
    "done",
    "terminated",
    "truncated",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)


@dataclass
class ModelBasedParams(Params):
    """``algo.model_based.*`` (``flatness/conf/algo/mopo_sql.yaml``)."""

    rollout_length: int = 5  # [steps] of each model rollout
    penalty: float = 1.0  # λ of r − λ·u, u the model's disagreement [I]
    real_ratio: float = 0.5  # share of each batch from the log
    rollout_starts: int = 1024  # logged train states per refresh
    refresh_every: int = 250  # [updates] between refreshes
    retain: int = 10  # refreshes the model buffer holds
    noise: float = 0.1  # std of the exploration noise on the scaled action in rollouts

    def check_values(self, key: str) -> None:
        for name in ("rollout_length", "rollout_starts", "refresh_every", "retain"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")
        if self.penalty < 0:
            raise self.error(key, "penalty", "must be >= 0")
        if not 0 <= self.real_ratio < 1:
            raise self.error(key, "real_ratio", "must be in [0, 1) (1 is model-free training)")
        if self.noise < 0:
            raise self.error(key, "noise", "must be >= 0")


class ModelRollouts:
    """The model buffer and the mixed sampler (see the module docstring).

    Args:
        params: ``algo.model_based.*``.
        real: the logged replay buffer (its ``sample()`` gives ``batch_size`` transitions).
        batch_size: transitions per mixed batch.
        make_env: ``(pool_rows, seed) -> env``: the learned model's env, ``batch_size`` =
            ``len(pool_rows)``, starting row ``i`` at logged train transition
            ``pool_rows[i]`` (``draw="in_order"``), taking physical setpoints.
        start_observation: ``rows -> [n, obs]``: the policy's observation logged there.
        actor: ``() -> module``: the current actor (scaled actions), read at each refresh.
        to_setpoint: ``(observation, scaled action) -> setpoints``.
        n_rows: the number of logged train transitions to start from.
        history: frames the observation stacks (None: an MDP without memory).
        generator: the starts and the noise.
    """

    def __init__(
        self,
        params: ModelBasedParams,
        real: Any,
        batch_size: int,
        make_env: Any,
        start_observation: Any,
        actor: Any,
        to_setpoint: Any,
        n_rows: int,
        history: int | None,
        generator: torch.Generator,
    ) -> None:
        self.params, self.real = params, real
        self.make_env, self.start_observation = make_env, start_observation
        self.actor, self.to_setpoint = actor, to_setpoint
        self.n_rows, self.history, self.generator = n_rows, history, generator
        self.n_model = round(batch_size * (1 - params.real_ratio))
        self.n_real = batch_size - self.n_model
        capacity = params.rollout_starts * params.rollout_length * params.retain
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(capacity),
            sampler=RandomSampler(),
            batch_size=max(self.n_model, 1),
        )
        self.calls = 0
        self.refreshes = 0
        self.last_rows: torch.Tensor | None = None  # where the last rollouts started
        self.stats: dict[str, float] = {}

    @torch.no_grad()
    def refresh(self) -> None:
        """Roll the current actor out in the model from fresh logged train starts."""
        p = self.params
        rows = torch.randint(self.n_rows, (p.rollout_starts,), generator=self.generator)
        self.last_rows = rows
        seed = int(torch.randint(2**31 - 1, (1,), generator=self.generator))
        env = self.make_env(rows, seed)
        td = env.reset()
        obs = self.start_observation(rows)
        actor = self.actor()
        out, penalties, rewards = [], [], []
        for t in range(p.rollout_length):
            scaled = actor(TensorDict({"observation": obs}, [len(obs)]))["action"]
            noise = torch.randn(scaled.shape, generator=self.generator) * p.noise
            scaled = (scaled + noise).clamp(-1.0, 1.0)
            td.set("action", self.to_setpoint(obs, scaled))
            nxt = env.step(td)["next"]
            frame = nxt.get("observation")
            next_obs = (
                frame if self.history is None else torch.cat((obs[:, frame.shape[-1] :], frame), -1)
            )
            reward = nxt.get("reward")
            u = nxt.get("model_disagreement")
            last = torch.full_like(reward, t == p.rollout_length - 1, dtype=torch.bool)
            no = torch.zeros_like(last)
            out.append(
                TensorDict(
                    {
                        "observation": obs,
                        "action": scaled,
                        "done": no,
                        "terminated": no,
                        "truncated": no,
                        "next": {
                            "observation": next_obs,
                            "reward": reward - p.penalty * u,
                            "done": last,
                            "terminated": no,
                            "truncated": last,
                        },
                    },
                    [len(obs)],
                )
            )
            penalties.append(u.mean())
            rewards.append(reward.mean())
            obs, td = next_obs, nxt
        self.buffer.extend(torch.cat(out, 0))
        self.refreshes += 1
        self.stats = {
            "model_reward": float(torch.stack(rewards).mean()),
            "model_disagreement": float(torch.stack(penalties).mean()),
        }

    def sample(self) -> TensorDictBase:
        """A mixed batch: ``n_real`` logged and ``n_model`` model transitions."""
        if self.calls % self.params.refresh_every == 0:
            self.refresh()
        self.calls += 1
        model = self.buffer.sample(self.n_model).select(*KEYS)
        model.set("logged", torch.zeros(self.n_model, 1, dtype=torch.bool))
        if self.n_real == 0:
            return model
        real = self.real.sample(self.n_real).select(*KEYS)
        real.set("logged", torch.ones(self.n_real, 1, dtype=torch.bool, device=real.device))
        return torch.cat((real, model.to(real.device)), 0)

    def state_dict(self) -> dict[str, Any]:
        return {
            "buffer": self.buffer.state_dict(),
            "calls": self.calls,
            "refreshes": self.refreshes,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.buffer.load_state_dict(state["buffer"])
        self.calls, self.refreshes = int(state["calls"]), int(state["refreshes"])


def model_rollouts(
    params: ModelBasedParams,
    model: Any,
    td: TensorDictBase,
    meta: dict[str, Any],
    real: Any,
    batch_size: int,
    actor: Any,
    generator: torch.Generator,
    increment: dict[str, Any] | None = None,
) -> ModelRollouts:
    """The :class:`ModelRollouts` of a run: ``model`` (a PNN or an offset-free ensemble)
    rolled from the train coils of the dataset ``(td, meta)``, the actor's scaled actions
    mapped to setpoints as the dataset scales them (increments integrated from the setpoints
    in force and clamped to the dataset's bounds, or as ``increment`` says: the policy's own
    :func:`~flatness.data.mdp.increment_integration`), the reward aimed at ``mdp.target``."""
    train = split_view(td, meta, "train")
    history = policy_history(meta)
    offsets = piece_offsets(train["coil_id"], train["step"])
    frames = train["observation"]
    low, high = Stand.from_meta(meta).action_bounds()
    norm = meta["normalisation"]["action"]
    unscale = Unscale(torch.tensor(norm["low"]), torch.tensor(norm["high"]))
    inc = increment_integration(meta) if increment is None else increment
    integrate = None if inc is None else Integrate(inc["previous"], inc["low"], inc["high"])
    offset_free = isinstance(model, OffsetFreeEnsemble)
    mdp = meta["mdp"]

    def make_env(rows: torch.Tensor, seed: int):
        pool = context_windows(train, rows, model.context) if offset_free else frames[rows]
        env_class = OffsetFreeEnv if offset_free else PNNEnv
        return env_class(
            model,
            pool.float(),
            (low, high),
            batch_size=len(rows),
            horizon=params.rollout_length,
            mode="ts1",
            draw="in_order",
            seed=seed,
            target=mdp.get("target"),
            history=history,
            increments=mdp.get("action_kind") == "increment",
            **start_coverage(train, rows),
        )

    def start_observation(rows: torch.Tensor) -> torch.Tensor:
        if history is None:
            return frames[rows].float()
        return frames[history_index(offsets, history, rows)].float().reshape(len(rows), -1)

    def to_setpoint(observation: torch.Tensor, scaled: torch.Tensor) -> torch.Tensor:
        action = unscale(scaled)
        return action if integrate is None else integrate(observation, action)

    return ModelRollouts(
        params, real, batch_size, make_env, start_observation, actor, to_setpoint,
        len(train), history, generator,
    )  # fmt: skip
