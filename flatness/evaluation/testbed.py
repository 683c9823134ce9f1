"""What every evaluation of a run draws from: :class:`Testbed` holds the learned model
and the evaluation split of the dataset, and builds the episodes of both protocols — the
learned model's env from the split's coil starts (the paper) or from logged mid-coil
states (steady rolling), and the true plant's env where the data is the simulated mill —
with the same starts and random numbers at every call."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from flatness.controllers.integral import identified_law, pi_loop_law
from flatness.controllers.pi import PIParams
from flatness.data.mdp import absolute_setpoints
from flatness.data.replay import split_view
from flatness.envs import MillEnv, PNNEnv, initial_states, steady_windows
from flatness.envs.offset_free_env import OffsetFreeEnv, context_windows
from flatness.envs.pnn_env import initial_rows
from flatness.envs.specs import start_coverage
from flatness.evaluation.ood import logged_disagreement, ood_reference, ood_share
from flatness.evaluation.protocols import EvalParams
from flatness.evaluation.rollout import env_target, error_stats
from flatness.models.offset_free import OffsetFreeEnsemble
from flatness.schema import ConfigError
from flatness.stand import Stand


class Testbed:
    """The learned model, the evaluation split and the envs of one run's evaluations.

    Args:
        model: the evaluation model (the PNN or the offset-free ensemble).
        td, meta: the stored dataset.
        params: ``eval.*``.
        pi_params: the factory PI's parameters (the controller that made the simulated
            data), or None for the tool's generic PI (a mill's own data).
        mill: the simulated mill's parameters, or None when there is no true plant.
        coil_length: the simulated coils' length (MillEnv episodes are at least this long).
    """

    def __init__(
        self,
        model,
        td: TensorDictBase,
        meta: dict[str, Any],
        params: EvalParams,
        pi_params: PIParams | None = None,
        mill=None,
        coil_length: int = 0,
    ) -> None:
        self.model, self.meta, self.params = model, meta, params
        self.pi_params, self.mill, self.coil_length = pi_params, mill, coil_length
        self.td = td
        self.pool = initial_states(td, meta, params.split, params.start)
        self.test = split_view(td, meta, params.split)
        self.pool_rows = initial_rows(self.test) if params.start == "coil_start" else None
        mdp = meta["mdp"]
        self.history = int(mdp["history"]) if mdp["name"] == "history" else None
        self.increments = mdp["action_kind"] == "increment"
        # the offset-free model starts from logged windows (its disturbance observer's past)
        self.context = model.context if isinstance(model, OffsetFreeEnsemble) else None
        self.env_class = OffsetFreeEnv if self.context else PNNEnv
        self.steady_pool = None  # mid-coil states and the setpoints logged there
        try:
            self.steady_rows = steady_windows(
                td, meta, params.split, params.steady_start, params.steady_horizon
            )
            self.steady_pool = self.test["observation"][self.steady_rows].float()
            self.steady_start_pool = self.window_pool(self.steady_rows)
            self.steady_setpoints = absolute_setpoints(
                self.steady_pool, self.test["action"][self.steady_rows].float(), meta
            )
        except ConfigError:
            if params.protocol == "steady":
                raise
            # eval.protocol=paper: the steady protocol is left out where the data is short
        self.stand = stand = Stand.from_meta(meta)
        # what every env takes: absolute setpoints (an increment policy integrates its own)
        self.low, self.high = stand.action_bounds()
        self.target = meta["mdp"]["target"]  # mdp.target
        self.pi_kwargs = {
            "pi_params": pi_params,
            "sample_period_s": meta["sample_period_s"],
            "stand": stand,
        }
        self.ood_ref = None  # the out-of-data reference, calibrated at the first use
        self.integral_law = integral_law(model, pi_params, stand)

    def window_pool(self, rows: torch.Tensor) -> torch.Tensor:
        """What the model env starts from at the evaluation split's ``rows``: the states, or
        for the offset-free model the logged windows ending there."""
        if self.context is None:
            return self.test["observation"][rows].float()
        return context_windows(self.test, rows, self.context)

    def pnn_env(self, batch_size: int, seed: int, steady: bool = False, replay: bool = False):
        """The learned model's env (PNNEnv, or OffsetFreeEnv for the offset-free model):
        episodes of ``horizon`` steps from the evaluation pool (coil starts), or, ``steady``,
        of ``steady_horizon`` steps from logged mid-coil states (``replay``: on the log's
        disturbance after each, :meth:`replay_env`)."""
        p = self.params
        log = {"replay": (self.test["next", "observation"], self.steady_rows)} if replay else {}
        log.update(start_coverage(self.test, self.steady_rows if steady else self.pool_rows))
        return self.env_class(
            self.model,
            self.steady_start_pool if steady else self.pool,
            (self.low, self.high),
            batch_size=batch_size,
            horizon=p.steady_horizon if steady else p.horizon,
            mode=p.mode,
            seed=seed,
            target=self.target,
            history=self.history,
            increments=self.increments,
            disturbances=self.stand.n_disturbances,
            **log,
        )

    def replay_env(self, batch_size: int, seed: int) -> OffsetFreeEnv | None:
        """The steady episodes of :meth:`pnn_env` (the same starts, members and random
        numbers for ``seed``) on the log's own disturbance (``OffsetFreeEnv``'s ``replay``:
        the logged windows after each start); None for a model that cannot replay it (the
        PNN) or without steady windows."""
        if self.context is None or self.steady_pool is None:
            return None
        return self.pnn_env(batch_size, seed, steady=True, replay=True)

    def logged_setpoints(self, env) -> torch.Tensor:
        """The setpoints logged at the states a steady PNNEnv drew at its last reset."""
        return self.steady_setpoints[env.drawn.cpu()]

    def logged_rows(self, episodes: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The rows of the evaluation split that the steady PNNEnv episodes of ``seed`` cover
        (``[episodes, steady_horizon]``: each drawn start and the logged window after it) and
        the episodes' flatness target."""
        env = self.pnn_env(episodes, seed, steady=True)
        env.reset()
        rows = self.steady_rows[env.drawn.cpu()][:, None] + torch.arange(self.params.steady_horizon)
        return rows, env_target(env)

    def episode_coils(self, env) -> torch.Tensor:
        """The test coil each episode of a steady PNNEnv starts on (its last reset's draws):
        what the model's intervals resample (episodes of one coil are not independent)."""
        return self.test["coil_id"][self.steady_rows[env.drawn.cpu()]]

    def logged_errors(
        self, rows: torch.Tensor, target: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The logged |flatness - target| over the windows ``rows`` (:meth:`logged_rows`:
        ``[episodes, steady_horizon, zones]``, aligned with the episodes' rollouts' next
        flatness) and the test coil each window lies on."""
        flat = self.test["next", "observation"][rows][..., : self.stand.n_flatness].float()
        if "coverage" in self.test.keys():  # a zone off the strip: no flatness (NaN)
            flat = torch.where(self.test["next", "coverage"][rows], flat, torch.nan)
        return (flat - target).abs(), self.test["coil_id"][rows[:, 0]]

    def logged_behaviour(self, episodes: int, seed: int) -> dict[str, Any]:
        """Mean and STD of the logged |flatness - target| over the same windows as the
        steady PNNEnv episodes of ``seed`` (the log's own controller, as it ran)."""
        return error_stats(self.logged_errors(*self.logged_rows(episodes, seed))[0])

    def logged_ood(self, rows: torch.Tensor) -> dict[str, float]:
        """The logged behaviour's share of steps outside the data over the windows ``rows``
        (:meth:`logged_rows`; :func:`flatness.evaluation.ood.ood_share`): one step of the
        model from each logged state with the setpoint logged there, the logged setpoints'
        range and moves."""
        flat_rows = rows.reshape(-1)
        d = self.disagreement_at(flat_rows)["values"]
        obs = self.test["observation"][flat_rows].float()
        setpoints = absolute_setpoints(obs, self.test["action"][flat_rows].float(), self.meta)
        window = TensorDict(
            {
                "action": setpoints.reshape(*rows.shape, -1),
                ("next", "model_disagreement"): d.reshape(*rows.shape, 1),
            },
            list(rows.shape),
        )
        return ood_share(window, self.out_of_data_reference())

    def logged_disagreement(self) -> dict[str, float]:
        """The PNN's disagreement at (at most ~2000) logged pairs of the evaluation split."""
        return self.disagreement_at(
            torch.arange(0, self.test.batch_size[0], max(1, self.test.batch_size[0] // 2000))
        )

    def disagreement_at(self, rows: torch.Tensor) -> dict[str, Any]:
        """The model's one-step disagreement at the logged pairs of the evaluation split's
        ``rows`` (:func:`flatness.evaluation.ood.logged_disagreement`)."""
        test = self.test[rows]
        obs = test["observation"].float()
        return logged_disagreement(
            lambda obs: self.env_class(
                self.model,
                self.window_pool(rows),
                (self.low, self.high),
                batch_size=len(obs),
                draw="in_order",
                target=self.target,
                history=self.history,
                increments=self.increments,
                disturbances=self.stand.n_disturbances,
                **start_coverage(self.test, rows),
            ),
            obs,
            absolute_setpoints(obs, test["action"].float(), self.meta),
        )

    def mill_env(self, seed: int, length: int) -> MillEnv:
        """The true plant (the simulated mill that made the data): ``final_episodes`` coils of
        at least ``length`` samples, observed as the dataset's MDP observes it."""
        p = self.params
        return MillEnv(
            p.final_episodes,
            self.mill,
            coil_length=max(length, self.coil_length),
            mdp=self.meta["mdp"]["name"],
            stand=self.stand,
            seed=seed,
            target=self.target,
            history=self.history or 1,
            actual=self.stand.actual_names[0] in self.meta["mdp"]["observation"],
        )

    def out_of_data_reference(self) -> dict[str, Any]:
        """The out-of-data reference (:func:`flatness.evaluation.ood.ood_reference`),
        calibrated on the logged pairs at the first call."""
        if self.ood_ref is None:
            self.ood_ref = ood_reference(self.td, self.meta, self.logged_disagreement()["values"])
        return self.ood_ref


def integral_law(model: Any, pi_params: PIParams | None, stand: Stand) -> torch.Tensor | None:
    """The law of the simple yardstick (:class:`flatness.controllers.integral.
    IntegralController`): the factory PI's loops on its setup model where it is known (the
    simulated mill), else the steady gains the offset-free model identified from the log (a
    mill's own data; the elites' mean), else None (the PNN identifies no gains)."""
    if pi_params is not None:
        return pi_loop_law(pi_params, stand)
    if isinstance(model, OffsetFreeEnsemble):
        gains = model.steady_gains(model.elites).mean(0)[:, : stand.n_actions]
        return identified_law(gains, stand)
    return None
