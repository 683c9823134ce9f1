"""``MillEnv``: the simulated stand as a TorchRL environment (the ground truth).

Observation: the four measured flatness values (``mdp="paper"``), or those followed by the
four actual actuator positions (``mdp="markov"``, Markov under actuator lag). Action: the
four actuator setpoints in physical units, bounded by the schema (the plant saturates
there). Reward: paper Eq. 9, ``-mean_i |flatness_i|`` of the next measurement. A coil ends
after ``coil_length`` steps as *truncated*; it is never *terminated* (rolling goes on).

Example:
    >>> from torchrl.envs.utils import check_env_specs
    >>> from flatness.plant import MillEnv
    >>> env = MillEnv(batch_size=8, coil_length=50, seed=0)
    >>> check_env_specs(env)
    >>> td = env.rollout(5)
    >>> td["next", "reward"].shape
    torch.Size([8, 5, 1])
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from flatness import schema
from flatness.plant.mill import MillParams, MillPlant
from flatness.schema import ConfigError

MDPS = ("paper", "markov")


def set_flatness_specs(
    env: EnvBase, obs_dim: int, low: torch.Tensor, high: torch.Tensor, *extra: str
) -> None:
    """The specs every flatness environment shares (MillEnv, PNNEnv): ``observation``
    ``[B, obs_dim]`` (plus ``[B, 1]`` entries named in ``extra``), the bounded physical
    action, a ``[B, 1]`` reward and the done / terminated / truncated flags."""
    b, dev = int(env.batch_size[0]), env.device
    entries = {"observation": Unbounded(shape=(b, obs_dim), dtype=torch.float32, device=dev)}
    entries.update({k: Unbounded(shape=(b, 1), dtype=torch.float32, device=dev) for k in extra})
    env.observation_spec = Composite(**entries, shape=(b,))
    env.action_spec = Bounded(
        low=low.to(dev).expand(b, -1).clone(), high=high.to(dev).expand(b, -1).clone(),
        shape=(b, len(low)), dtype=torch.float32, device=dev,
    )  # fmt: skip
    env.reward_spec = Unbounded(shape=(b, 1), dtype=torch.float32, device=dev)
    flag = lambda: Categorical(2, shape=(b, 1), dtype=torch.bool, device=dev)  # noqa: E731
    env.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(b,))


def flatness_output(
    env: EnvBase, observation: torch.Tensor, truncated: torch.Tensor | None = None, **extra
) -> TensorDict:
    """A reset output (``truncated=None``) or a step output with the Eq. 9 reward,
    ``-mean_i |flatness_i|`` of the observation's first four entries; never terminated."""
    dev = env.device
    false = torch.zeros(*env.batch_size, 1, dtype=torch.bool, device=dev)
    out = {"observation": observation.to(dev), **{k: v.to(dev) for k, v in extra.items()}}
    if truncated is None:
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
    else:
        truncated = truncated.reshape(*env.batch_size, 1).to(dev)
        flat = observation[..., : schema.N_FLATNESS]
        out.update(reward=-flat.abs().mean(-1, keepdim=True).to(dev), done=truncated.clone(),
                   terminated=torch.zeros_like(truncated), truncated=truncated)  # fmt: skip
    return TensorDict(out, batch_size=env.batch_size, device=dev)


class MillEnv(EnvBase):
    """The simulated cold-rolling stand, ``batch_size=[B]`` independent coils.

    Args:
        batch_size: number of coils rolled in parallel.
        params: :class:`~flatness.plant.mill.MillParams` (physics and disturbances).
        coil_length: steps per coil; the step that reaches it is truncated.
        mdp: ``"paper"`` (observation = 4 flatness) or ``"markov"`` (+ 4 actuator positions).
        bounds: signal bounds ``{name: (low, high)}``; default the schema's Table 1.
        seed: seed of the plant's generator.

    ``self.plant`` holds the true state, for reference controllers and checks.
    """

    batch_locked = True

    def __init__(
        self,
        batch_size: int = 1,
        params: MillParams | None = None,
        coil_length: int = 1000,
        mdp: str = "paper",
        bounds: dict[str, tuple[float, float]] | None = None,
        seed: int | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ConfigError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        if isinstance(coil_length, bool) or not isinstance(coil_length, int) or coil_length < 1:
            raise ConfigError(f"coil_length must be an integer >= 1, got {coil_length!r}")
        if mdp not in MDPS:
            raise ConfigError(f"mdp must be one of {MDPS}, got {mdp!r}")
        super().__init__(batch_size=torch.Size([batch_size]), device=device)
        self.coil_length = coil_length
        self.mdp = mdp
        self.plant = MillPlant(params, batch_size=batch_size, bounds=bounds, seed=seed)
        obs_dim = schema.N_FLATNESS + (schema.N_ACTIONS if mdp == "markov" else 0)
        set_flatness_specs(self, obs_dim, self.plant.low, self.plant.high)
        if seed is not None:
            self.set_seed(seed)

    def _observation(self, measured: torch.Tensor) -> torch.Tensor:
        if self.mdp == "markov":
            measured = torch.cat((measured, self.plant.position), -1)
        return measured.to(self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.batch_size).cpu()
        return flatness_output(self, self._observation(self.plant.reset(mask)))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").cpu()
        measured = self.plant.step(action)
        return flatness_output(self, self._observation(measured),
                               self.plant.step_count >= self.coil_length)  # fmt: skip

    def _set_seed(self, seed: int | None) -> None:
        self.plant.generator.manual_seed(0 if seed is None else int(seed))
