"""``MillEnv``: the simulated stand as a TorchRL environment (the ground truth).

Observation: the stand's measured flatness values (``mdp="paper"``), or those followed by
its actual actuator positions (``mdp="markov"``, Markov under actuator lag), or one frame
of the history MDP (``mdp="history"``: the flatness, the setpoints in force when it was
measured, i.e. the last action as the plant took it, clamped to the bounds, or the
actuator positions at a coil start, and the actual positions if ``actual``), which
:func:`flatness.evaluation.closed_loop` stacks ``history`` deep with TorchRL's ``CatFrames``;
every one ends with the stand's measured disturbances (the force under gauge control).
Every step also gives the measured flatness at ``flatness`` and the disturbances at
``disturbance``. Action: the setpoints of the stand's actuators in physical units, bounded
by the stand (the plant saturates there); what gauge control owns the plant moves itself.
Reward: ``-mean_i |flatness_i - target_i|`` of the next measurement (paper Eq. 9 at zero
target; ``mdp.target``). A coil ends after ``coil_length`` steps as *truncated*; it is never
*terminated* (rolling goes on).

Example:
    >>> from torchrl.envs.utils import check_env_specs
    >>> from flatness.envs import MillEnv
    >>> env = MillEnv(batch_size=8, coil_length=50, seed=0)
    >>> check_env_specs(env)
    >>> td = env.rollout(5)
    >>> td["next", "reward"].shape
    torch.Size([8, 5, 1])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from flatness.data.mdp import check_history
from flatness.envs.specs import flatness_output, set_flatness_specs, target_tensor
from flatness.plant.mill import MillParams, MillPlant
from flatness.schema import ConfigError
from flatness.stand import STRIP_WIDTH, Stand

MDPS = ("paper", "markov", "history")


class MillEnv(EnvBase):
    """The simulated cold-rolling stand, ``batch_size=[B]`` independent coils.

    Args:
        batch_size: number of coils rolled in parallel.
        params: :class:`~flatness.plant.mill.MillParams` (physics and disturbances).
        coil_length: steps per coil; the step that reaches it is truncated.
        mdp: ``"paper"`` (observation = 4 flatness) or ``"markov"`` (+ 4 actuator positions).
        stand: the stand's description (signals, bounds, target); default the paper's.
        seed: seed of the plant's generator.
        target: the flatness target at the 4 sensors [I] the reward measures against
            (``mdp.target``; default the stand's).
        history: ``mdp="history"``: the frames a policy observes stacked (``mdp.history``).
        actual: ``mdp="history"``: the frames hold the actual positions.

    ``self.plant`` holds the true state, for reference controllers and checks.
    """

    batch_locked = True

    def __init__(
        self,
        batch_size: int = 1,
        params: MillParams | None = None,
        coil_length: int = 1000,
        mdp: str = "paper",
        stand: Stand | None = None,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        target: list[float] | tuple[float, ...] | None = None,
        history: int = 8,
        actual: bool = True,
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
        self.history = check_history(history) if mdp == "history" else None
        self.actual = mdp == "markov" or (mdp == "history" and actual)
        self.plant = MillPlant(params, batch_size=batch_size, stand=stand, seed=seed)
        self.stand = stand = self.plant.stand
        self.n_disturbances = stand.n_disturbances
        self.target = target_tensor(target, stand)
        self.setpoint = self.plant.actual.clone()  # in force (history frames)
        obs_dim = stand.n_flatness + stand.n_actions * (int(self.actual) + int(mdp == "history"))
        obs_dim += stand.n_disturbances
        low, high = self.plant.action_low, self.plant.action_high
        set_flatness_specs(self, obs_dim, low, high, coverage=stand.partial)
        if seed is not None:
            self.set_seed(seed)

    def _observation(self, measured: torch.Tensor) -> torch.Tensor:
        if self.stand.partial:  # a zone the strip leaves holds the target, as in a dataset
            measured = torch.where(self.plant.covered, measured, self.target.to(measured))
        parts = [measured]
        if self.mdp == "history":
            parts.append(self.setpoint)
        if self.actual:
            parts.append(self.plant.actual)
        parts.append(self.plant.measured_disturbance)
        return torch.cat(parts, -1).to(self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.batch_size).cpu()
        measured = self.plant.reset(mask)
        rows = torch.ones(self.batch_size, dtype=torch.bool) if mask is None else mask
        self.setpoint = torch.where(rows.unsqueeze(-1), self.plant.actual, self.setpoint)
        return flatness_output(self, self._observation(measured), **self._coverage())

    def _coverage(self) -> dict[str, torch.Tensor]:
        """Which zones the strips cover and their widths, on a measuring roll's stand."""
        if not self.stand.partial:
            return {}
        width = self.plant.width_mm.unsqueeze(-1).float()
        return {"coverage": self.plant.covered.clone(), STRIP_WIDTH: width}

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").cpu()
        sp = action.to(self.plant.position.dtype)
        low, high = self.plant.action_low, self.plant.action_high
        self.setpoint = torch.minimum(torch.maximum(sp, low), high)
        measured = self.plant.step(action)
        done = self.plant.step_count >= self.coil_length
        return flatness_output(self, self._observation(measured), done, **self._coverage())

    def _set_seed(self, seed: int | None) -> None:
        self.plant.reseed(seed)
