"""The PNN dynamics ensemble: the learned environment in which policies are evaluated.

Paper Eq. 10: a probabilistic neural network (PNN) gives a Gaussian over the next state
given the state and the action, predicting the *difference* to the current state. As in
PETS (Chua et al. 2018) it is an ensemble of ``E`` such networks, each fitted on its own
bootstrap resample of the train coils, of which the ``K`` best on the validation coils (the
*elites*) are used.

Per member ``e``, with inputs normalised by the train statistics of the observation and
the action, and the target ``Δ = s' − s`` standardised by its own train mean and std::

    h = MLP_e([norm(s), norm(a)])                   (hidden_sizes, activation)
    μ_e, raw = split(h)
    log σ²_e = max_lv − softplus(max_lv − raw);  log σ²_e = min_lv + softplus(log σ²_e − min_lv)
    loss_e = mean_batch,dims [ (μ_e − Δ̃)² e^(−log σ²_e) + log σ²_e ] + c · Σ(max_lv − min_lv)

``min_lv``, ``max_lv`` are learned soft bounds of the log-variance (PETS), kept from growing
apart by the regulariser ``c = logvar_bound_coef``; the weights carry an L2 penalty
(``weight_decay``). The members' parameters are stacked (leading dim ``E``) and evaluated
with batched matrix products. Fitting stops early when no member has improved its
validation NLL by more than ``improvement`` (relative) for ``patience`` epochs; each
member keeps the parameters of its best validation epoch.

``predict`` returns next-state means and variances in physical units. A prediction is never
used blindly: :mod:`flatness.models.quality` measures it against two baselines on the test
coils, and :class:`flatness.envs.PNNEnv` reports the elites' disagreement at every step.

Example:
    >>> import torch
    >>> from flatness.models.pnn import PNNEnsemble, PNNParams
    >>> n = 2000
    >>> s, a = torch.randn(n, 4), torch.randn(n, 4)
    >>> s2 = s + 0.1 * a + 0.01 * torch.randn(n, 4)
    >>> params = PNNParams(ensemble_size=3, num_elites=2, hidden_sizes=[32, 32], max_epochs=3)
    >>> model, log = fit_pnn((s, a, s2), (s, a, s2), params)
    >>> mean, var = model.predict(s[:5], a[:5])          # [elites, 5, 4] each
    >>> mean.shape, model.elites.tolist() == log["elites"]
    (torch.Size([2, 5, 4]), True)
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from flatness.models.networks import ACTIVATIONS
from flatness.params import Params

LOG_2PI = math.log(2 * math.pi)
_PER_MEMBER = ("weights", "biases", "max_logvar", "min_logvar")  # state keys with a member dim


@dataclass
class PNNParams(Params):
    """``model.*`` (``flatness/conf/model/pnn.yaml``): the ensemble and how it is fitted."""

    ensemble_size: int = 7  # E members
    num_elites: int = 5  # K members used for prediction, best validation NLL
    # a small ReLU network with a strong L2 rather than PETS's wider swish layers with a weak
    # one, which fit the train coils' peculiarities: it predicts the embedded mill's test
    # coils better and costs less per evaluation step (docs/results-archive.md, "The
    # evaluation model")
    hidden_sizes: list[int] = field(default_factory=lambda: [64, 64])
    activation: str = "relu"
    lr: float = 1e-3  # Adam
    weight_decay: float = 5e-3  # L2 on the weights
    batch_size: int = 256  # per member
    max_epochs: int = 100  # passes over the train split (bootstrap resample per member)
    patience: int = 5  # epochs without a relative val-NLL gain > improvement
    improvement: float = 0.01
    logvar_bound_coef: float = 0.01  # c of the log-variance bound regulariser
    bootstrap: bool = True  # each member on its own resample of the train transitions
    max_train_transitions: int = 0  # 0: all; else a seeded random subset for the fit
    seed: int = 0

    VARIABLE_LENGTH = ("hidden_sizes",)

    def check_values(self, key: str) -> None:
        for name in ("ensemble_size", "num_elites", "batch_size", "max_epochs", "patience"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")
        if self.num_elites > self.ensemble_size:
            raise self.error(key, "num_elites", f"must be <= ensemble_size={self.ensemble_size}")
        if any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden_sizes):
            raise self.error(key, "hidden_sizes", "must hold integers >= 1")
        if self.activation not in ACTIVATIONS:
            raise self.error(key, "activation", f"must be one of {sorted(ACTIVATIONS)}")
        self.require_positive(key, "lr")
        for name in ("weight_decay", "improvement", "logvar_bound_coef", "max_train_transitions"):
            if getattr(self, name) < 0:
                raise self.error(key, name, "must be >= 0")


class PNNEnsemble(nn.Module):
    """E probabilistic MLPs with stacked parameters; see the module docstring.

    Buffers hold everything a prediction needs (input and target normalisation, the
    observation clip range, the elites), so :meth:`save` / :meth:`load` round-trip a model.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        params: PNNParams,
        obs_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
        action_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
        delta_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.params = obs_dim, action_dim, params
        e = params.ensemble_size
        sizes = [obs_dim + action_dim, *params.hidden_sizes, 2 * obs_dim]
        gen = torch.Generator().manual_seed(params.seed)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for n_in, n_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(n_in)  # nn.Linear's default, drawn per member
            w = (torch.rand(e, n_in, n_out, generator=gen) * 2 - 1) * bound
            b = (torch.rand(e, 1, n_out, generator=gen) * 2 - 1) * bound
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))
        self.max_logvar = nn.Parameter(torch.full((e, 1, obs_dim), 0.5))
        self.min_logvar = nn.Parameter(torch.full((e, 1, obs_dim), -10.0))
        self.act = ACTIVATIONS[params.activation]()

        def stats(pair, dim):
            if pair is None:
                return torch.zeros(dim), torch.ones(dim)
            return tuple(torch.as_tensor(x, dtype=torch.float32).reshape(dim) for x in pair)

        in_mean = torch.cat((stats(obs_stats, obs_dim)[0], stats(action_stats, action_dim)[0]))
        in_std = torch.cat((stats(obs_stats, obs_dim)[1], stats(action_stats, action_dim)[1]))
        self.register_buffer("in_mean", in_mean)
        self.register_buffer("in_std", in_std.clamp_min(1e-6))
        d_mean, d_std = stats(delta_stats, obs_dim)
        self.register_buffer("delta_mean", d_mean)
        self.register_buffer("delta_std", d_std.clamp_min(1e-6))
        self.register_buffer("obs_low", torch.full((obs_dim,), -math.inf))
        self.register_buffer("obs_high", torch.full((obs_dim,), math.inf))
        self.register_buffer("elites", torch.arange(params.num_elites))

    # ------------------------------------------------------------------------- forward
    def forward_normalized(
        self, x: torch.Tensor, members: torch.Tensor | None = None, bound: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``x``: normalised inputs ``[M, B, in]`` for the members ``members`` (default
        all E); returns the standardised Δ mean and its bounded log-variance ``[M, B, D]``
        (with ``bound=False`` the raw log-variance output, for :meth:`bound_logvar`)."""
        h = x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if members is not None:
                w, b = w[members], b[members]
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = self.act(h)
        mean, raw = h.split(self.obs_dim, dim=-1)
        if not bound:
            return mean, raw
        if members is None:
            return mean, self.bound_logvar(raw)
        return mean, self.bound_logvar(raw, members)

    def bound_logvar(self, raw: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """The soft bounds ``min_lv < log σ² < max_lv`` applied to a raw output.

        ``raw`` is ``[E, B, D]`` for all members, ``[M, B, D]`` for ``members``, or
        ``[B, D]`` with ``members`` ``[B]`` naming each row's member.
        """
        max_lv, min_lv = self.max_logvar, self.min_logvar
        if members is not None:
            max_lv, min_lv = max_lv[members], min_lv[members]
            if raw.ndim == 2:
                max_lv, min_lv = max_lv[:, 0], min_lv[:, 0]
        logvar = max_lv - F.softplus(max_lv - raw)
        return min_lv + F.softplus(logvar - min_lv)

    def normalize_inputs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return (torch.cat((obs, action), -1) - self.in_mean) / self.in_std

    def predict(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        members: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Next-observation mean and variance, physical units, ``[M, B, obs_dim]`` each.

        ``members`` defaults to the elites; ``obs`` and ``action`` are ``[B, ·]`` (the same
        inputs for every member) or ``[M, B, ·]``.
        """
        members = self.elites if members is None else members
        x = self.normalize_inputs(obs, action)
        if x.ndim == 2:
            x = x.expand(len(members), *x.shape)
        mean, logvar = self.forward_normalized(x, members)
        next_mean = obs + self.delta_mean + self.delta_std * mean
        return next_mean, self.delta_std**2 * logvar.exp()

    def clip(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Clip to the observation range; returns ``(clipped, number of clipped values)``."""
        out = torch.maximum(torch.minimum(obs, self.obs_high), self.obs_low)
        return out, (out != obs).sum(-1)

    def select(self, members: torch.Tensor) -> PNNEnsemble:
        """A copy holding only ``members`` (in that order), all of them its elites."""
        members = torch.as_tensor(members, dtype=torch.long)
        params = PNNParams(
            **{**asdict(self.params), "ensemble_size": len(members), "num_elites": len(members)}
        )
        out = PNNEnsemble(self.obs_dim, self.action_dim, params)
        state = self.state_dict()
        for k, v in state.items():
            if k.startswith(_PER_MEMBER):
                state[k] = v[members].clone()
        state["elites"] = torch.arange(len(members))
        out.load_state_dict(state)
        return out.eval()

    # ----------------------------------------------------------------------- save / load
    def save(self, path: str | Path, metrics: dict[str, Any] | None = None) -> None:
        """Parameters, normalisation, elites, the fit parameters and any metrics."""
        torch.save(
            {
                "state_dict": self.state_dict(),
                "obs_dim": self.obs_dim,
                "action_dim": self.action_dim,
                "params": asdict(self.params),
                "metrics": metrics or {},
            },
            path,
        )

    @classmethod
    def load(cls, path: str | Path) -> tuple[PNNEnsemble, dict[str, Any]]:
        """The model saved by :meth:`save` and its metrics."""
        blob = torch.load(path, map_location="cpu", weights_only=True)
        model = cls(blob["obs_dim"], blob["action_dim"], PNNParams(**blob["params"]))
        model.load_state_dict(blob["state_dict"])
        return model.eval(), blob["metrics"]


# --------------------------------------------------------------------------- fitting
Arrays = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # observation, action, next obs


def gaussian_nll(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-element Gaussian negative log-likelihood, constant included."""
    return 0.5 * ((mean - target) ** 2 * torch.exp(-logvar) + logvar + LOG_2PI)


def _normalized(model: PNNEnsemble, data: Arrays) -> tuple[torch.Tensor, torch.Tensor]:
    obs, action, nxt = data
    x = model.normalize_inputs(obs, action)
    y = (nxt - obs - model.delta_mean) / model.delta_std
    return x, y


@torch.no_grad()
def member_nll(model: PNNEnsemble, x: torch.Tensor, y: torch.Tensor, chunk: int = 65536):
    """Mean NLL per member (standardised Δ space) over ``(x, y)``: shape ``[E]``."""
    e = model.params.ensemble_size
    total = torch.zeros(e)
    for i in range(0, len(x), chunk):
        xb = x[i : i + chunk].expand(e, -1, -1)
        mean, logvar = model.forward_normalized(xb)
        total += gaussian_nll(mean, logvar, y[i : i + chunk]).sum((1, 2))
    return total / (len(x) * model.obs_dim)


def fit_pnn(
    train: Arrays,
    val: Arrays,
    params: PNNParams,
    obs_range: tuple[torch.Tensor, torch.Tensor] | None = None,
    obs_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
    action_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[PNNEnsemble, dict[str, Any]]:
    """Fit the ensemble on ``train`` with early stopping and elites on ``val``.

    ``train`` and ``val`` are ``(observation, action, next observation)`` in physical units.
    ``obs_stats`` / ``action_stats`` (mean, std) default to those of ``train``;
    ``obs_range`` (low, high) is the clip range of predicted observations (default: none).
    ``progress`` is called with each epoch's record. Returns the model and the fit log.
    """
    gen = torch.Generator().manual_seed(params.seed)
    obs, action, nxt = _train_subset(train, params, gen)
    n = len(obs)
    if n < 2 or len(val[0]) < 1:
        raise ValueError(
            f"the PNN needs >= 2 train and >= 1 val transitions, got {n}, {len(val[0])}"
        )
    model = _new_model((obs, action, nxt), params, obs_range, obs_stats, action_stats)
    x, y = _normalized(model, (obs, action, nxt))
    xv, yv = _normalized(model, tuple(t.float() for t in val))
    resample = _member_samples(n, params, gen)
    best, epochs, stopped_early, t0 = _fit_members(
        model, (x, y), (xv, yv), resample, gen, params, progress
    )
    elites = torch.argsort(best)[: params.num_elites].sort().values
    model.elites.copy_(elites)
    log = {
        "epochs": len(epochs),
        "stopped_early": stopped_early,
        "seconds": time.perf_counter() - t0,
        "train_transitions": n,
        "val_transitions": len(xv),
        "val_nll_per_member": best.tolist(),
        "elites": elites.tolist(),
        "history": epochs,
    }
    return model.eval(), log


def _train_subset(train: Arrays, params: PNNParams, gen: torch.Generator) -> Arrays:
    """``train`` as float32, or its seeded random subset of ``max_train_transitions``."""
    obs, action, nxt = (t.float() for t in train)
    if params.max_train_transitions and len(obs) > params.max_train_transitions:
        keep = torch.randperm(len(obs), generator=gen)[: params.max_train_transitions]
        obs, action, nxt = obs[keep], action[keep], nxt[keep]
    return obs, action, nxt


def _new_model(
    train: Arrays,
    params: PNNParams,
    obs_range: tuple[torch.Tensor, torch.Tensor] | None,
    obs_stats: tuple[torch.Tensor, torch.Tensor] | None,
    action_stats: tuple[torch.Tensor, torch.Tensor] | None,
) -> PNNEnsemble:
    """A fresh ensemble normalised by the given statistics (default: those of ``train``),
    the target Δ by its own train statistics, with the clip range ``obs_range``."""
    obs, action, nxt = train
    delta = nxt - obs
    obs_stats = obs_stats or (obs.mean(0), obs.std(0))
    action_stats = action_stats or (action.mean(0), action.std(0))
    model = PNNEnsemble(
        obs.shape[1],
        action.shape[1],
        params,
        obs_stats,
        action_stats,
        (delta.mean(0), delta.std(0)),
    )
    if obs_range is not None:
        model.obs_low.copy_(torch.as_tensor(obs_range[0]))
        model.obs_high.copy_(torch.as_tensor(obs_range[1]))
    return model


def _member_samples(n: int, params: PNNParams, gen: torch.Generator) -> torch.Tensor:
    """Per member, the indices of its train transitions ``[E, n]``: a bootstrap resample,
    or all of them."""
    e = params.ensemble_size
    if params.bootstrap:
        return torch.randint(0, n, (e, n), generator=gen)
    return torch.arange(n).expand(e, n)


def _optimizer(model: PNNEnsemble, params: PNNParams) -> torch.optim.Optimizer:
    """Adam, with the L2 weight decay on the weights only."""
    others = [*model.biases, model.max_logvar, model.min_logvar]
    groups = [
        {"params": list(model.weights), "weight_decay": params.weight_decay},
        {"params": others, "weight_decay": 0.0},
    ]
    return torch.optim.Adam(groups, lr=params.lr)


def _fit_members(
    model: PNNEnsemble,
    train: tuple[torch.Tensor, torch.Tensor],
    val: tuple[torch.Tensor, torch.Tensor],
    resample: torch.Tensor,
    gen: torch.Generator,
    params: PNNParams,
    progress: Callable[[dict[str, Any]], None] | None,
) -> tuple[torch.Tensor, list[dict[str, Any]], bool, float]:
    """The epochs until early stopping, on normalised ``(x, y)`` pairs; leaves each member
    at its best validation epoch. Returns the best validation NLL per member, the epoch
    records, whether it stopped early and when the epochs started (``perf_counter``)."""
    x, y = train
    xv, yv = val
    e, n = params.ensemble_size, len(x)
    optim = _optimizer(model, params)
    best = member_nll(model, xv, yv)
    best_state = copy.deepcopy(model.state_dict())
    epochs, stale, t0 = [], 0, time.perf_counter()
    for epoch in range(params.max_epochs):
        model.train()
        order = resample.gather(1, torch.argsort(torch.rand(e, n, generator=gen), dim=1))
        train_loss = _train_epoch(model, optim, x, y, order, params)
        model.eval()
        nll = member_nll(model, xv, yv)
        gain = (best - nll) / best.abs().clamp_min(1e-8)
        best = _keep_improved(model, nll, best, best_state)
        stale = 0 if (gain > params.improvement).any() else stale + 1
        record = {
            "epoch": epoch + 1,
            "train_loss": train_loss,
            "val_nll": nll.tolist(),
            "seconds": time.perf_counter() - t0,
        }
        epochs.append(record)
        if progress is not None:
            progress(record)
        if stale >= params.patience:
            break
    model.load_state_dict(best_state)
    return best, epochs, stale >= params.patience, t0


def _train_epoch(
    model: PNNEnsemble,
    optim: torch.optim.Optimizer,
    x: torch.Tensor,
    y: torch.Tensor,
    order: torch.Tensor,
    params: PNNParams,
) -> float:
    """One pass over the members' transitions in ``order`` ``[E, n]``; the mean loss per
    batch and member."""
    e, bs = params.ensemble_size, params.batch_size
    total, batches = 0.0, 0
    for start in range(0, order.shape[1], bs):
        idx = order[:, start : start + bs]  # [E, b]
        mean, logvar = model.forward_normalized(x[idx])
        loss = gaussian_nll(mean, logvar, y[idx]).mean((1, 2)).sum()
        loss = loss + params.logvar_bound_coef * (model.max_logvar - model.min_logvar).sum()
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        total += float(loss.detach())
        batches += 1
    return total / max(batches, 1) / e


def _keep_improved(
    model: PNNEnsemble, nll: torch.Tensor, best: torch.Tensor, best_state: dict[str, Any]
) -> torch.Tensor:
    """Copy the parameters of the members whose validation NLL improved into
    ``best_state``; returns the best NLL per member."""
    improved = nll < best
    if improved.any():
        state = model.state_dict()
        for k in best_state:  # keep each member's best epoch
            if k.startswith(_PER_MEMBER):
                best_state[k][improved] = state[k][improved]
        best = torch.where(improved, nll, best)
    return best


def arrays(td, start: int | None = None, stop: int | None = None) -> Arrays:
    """``(observation, action, next observation)`` of a dataset slice, float32, in memory."""
    part = td[start:stop]
    return (
        part["observation"].float().clone(),
        part["action"].float().clone(),
        part["next", "observation"].float().clone(),
    )


def observation_range(
    train_obs: torch.Tensor, low: Sequence[float], high: Sequence[float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The clip range of predicted observations: the schema ranges, widened to the logged
    train range where the data goes beyond them (no logged state is ever clipped)."""
    lo = torch.minimum(torch.as_tensor(low, dtype=torch.float32), train_obs.min(0).values)
    hi = torch.maximum(torch.as_tensor(high, dtype=torch.float32), train_obs.max(0).values)
    return lo, hi
