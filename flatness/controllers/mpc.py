"""A learned-model predictive controller: the offset-free model of the log, used to control.

:class:`LearnedMPC` is a policy like any other of the history MDP: a function of the last
``window`` frames (the flatness, the setpoints in force, the actual positions where the log
has them) that writes the next setpoints. It holds no state between calls, so the same
module runs in the evaluation envs, in ``policy.pt`` and in the exported file.

At every sample it predicts, with each elite of the offset-free ensemble
(:mod:`flatness.models.offset_free`), the flatness over the next ``horizon`` samples if the
setpoints moved by ``δ`` now and were then held:

    ŷ_k(t+h) = y(t) + free_k(h) + d_k(h) + G_k(h) (s(t-1) + δ - u(t))

* ``free_k(h)``: what the input changes already made will still do (the impulse response's
  tail), the measured disturbances' among them (the force under gauge control: a known
  input, held at its last value over the horizon, never moved by the MPC);
* ``d_k(h)``: the disturbance change forecast by the member's AR model from the disturbance
  changes its observer saw in the window (``Δy - B Δu``). Starting from the measured ``y(t)``
  makes the prediction offset-free: whatever the disturbance level is, the controller acts
  on it, which is integral action;
* ``G_k(h)``: the step response of a held setpoint change, through the actuator model (the
  first-order lag fitted on the log) where the model's input is the actual positions.

It picks the ``δ`` minimising the expected cost over the members (``members="ensemble"``:
robust to what the log leaves uncertain; ``"mean"``: the elites' mean model)

    J(δ) = mean_{k,h,i} (ŷ_k,i(t+h) - target_i)² + move_penalty · Σ_j (δ_j / span_j)²

subject to the bounds (``low ≤ s(t-1) + δ ≤ high``) and the rate limit (``|δ_j| ≤
max_rate_j``). ``G`` does not depend on the state, so the QP's Hessian is a constant 4 × 4
matrix: the unconstrained solution is one matrix product, and the box constraints are met by
a fixed number of projected coordinate-descent sweeps (exact for a diagonal Hessian, a few
sweeps otherwise), which traces into TorchScript and ONNX as plain arithmetic.

The output is the setpoint scaled to ``[-1, 1]`` between the bounds, as an actor's, so
:func:`flatness.models.networks.physical_policy` and :mod:`flatness.export` wrap it like any
actor (unscale, clamp, finite checks, rate limit).

:func:`design_mpc` designs it from a run's log: the offset-free model of the train coils
(fitted or found in the cache), the Table 1 bounds, the log's rate limit and, with
``bounds=logged``, the logged setpoint range; the :class:`DesignedMPC` it returns is the
controller as a run uses it (``algo=mpc``, the base of ``algo.residual``, the teacher of
``algo.teacher``).

Example:
    >>> import torch
    >>> from flatness.models.offset_free import OffsetFreeEnsemble, OffsetFreeParams
    >>> model = OffsetFreeEnsemble(OffsetFreeParams(ensemble_size=3, num_elites=2), True, 12, 4, 4)
    >>> mpc = LearnedMPC.from_model(model, MPCParams(horizon=10), torch.zeros(4),
    ...                             torch.ones(4), torch.full((4,), 0.1), [0.0] * 4, window=29)
    >>> a = mpc(torch.randn(3, 29 * 12))
    >>> a.shape, bool(a.abs().max() <= 1)
    (torch.Size([3, 4]), True)
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from flatness.data.limits import logged_range, operating_limits
from flatness.data.mdp import input_series, previous_slice
from flatness.models.dynamics import ModelSettings, evaluation_model
from flatness.models.networks import physical_policy
from flatness.models.offset_free import other_half
from flatness.params import Params
from flatness.schema import ConfigError
from flatness.stand import Stand

MEMBERS = ("ensemble", "mean")
BOUNDS = ("logged", "table1")


@dataclass
class MPCParams(Params):
    """``algo.mpc.*`` (``flatness/conf/algo/mpc.yaml``)."""

    horizon: int = 20  # [samples] prediction horizon
    move_penalty: float = 1.0  # weight of a full-range setpoint move against 1 I² of error
    members: str = "ensemble"  # ensemble: expected cost over the elites; mean: their mean
    sweeps: int = 10  # projected coordinate-descent sweeps of the box-constrained QP
    bounds: str = "logged"  # logged: within the train coils' setpoint range; table1: the bounds

    def check_values(self, key: str) -> None:
        for name in ("horizon", "sweeps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")
        if not self.move_penalty > 0:
            raise self.error(key, "move_penalty", "must be > 0")
        if self.members not in MEMBERS:
            raise self.error(key, "members", f"must be one of {MEMBERS}")
        if self.bounds not in BOUNDS:
            raise self.error(key, "bounds", f"must be one of {BOUNDS}")


@dataclass(frozen=True)
class MPCSpec:
    """An ``algo=mpc`` config, checked (:func:`read_mpc`): designed from the log's
    offset-free model, not trained by gradients (nothing to sample: no batch size)."""

    name: str
    params: MPCParams
    config: dict[str, Any]
    actor_kind: str = "mpc"
    trained = False  # designed: no updates, no checkpoint to resume from
    batch_size = 0

    @property
    def mpc_designs(self) -> tuple[tuple[str, MPCParams], ...]:
        """The learned MPCs a run designs for it, each with the setting that asks for it."""
        return (("algo=mpc", self.params),)


MPC_KEYS = ("name", "mpc")


def read_mpc(algo: Any) -> MPCSpec | None:
    """The :class:`MPCSpec` of an algorithm config holding an ``mpc`` block (as ``algo=mpc``
    composes it, the block from the schema), else None (a loss to train:
    :func:`flatness.objectives.read_algo`)."""
    if isinstance(algo, MPCSpec):
        return algo
    if not isinstance(algo, Mapping) or "mpc" not in algo:
        return None
    cfg = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in algo.items()}
    unknown = sorted(set(cfg) - set(MPC_KEYS))
    if unknown:
        raise ConfigError(f"algo: unknown key(s) {unknown} for an MPC; known: {list(MPC_KEYS)}")
    params = MPCParams.from_dict(cfg.get("mpc"), "algo.mpc")
    return MPCSpec(str(cfg.get("name", "mpc")), params, cfg)


def step_weights(gain: torch.Tensor, actual: bool, horizon: int) -> torch.Tensor:
    """``c[j-1]`` ``[horizon, actuators]``: the input change ``j`` samples after a held unit
    setpoint step, through the first-order actuator lag (``gain`` ``[actuators]``; or at
    once, for a model on setpoints)."""
    j = torch.arange(horizon, dtype=torch.float64).unsqueeze(-1)
    if not actual:
        return (j == 0).double().expand(horizon, gain.numel()).clone()
    g = gain.double().clamp(1e-6, 1.0)
    return g * (1.0 - g) ** j


def response_matrices(
    B: torch.Tensor, delay: int, c: torch.Tensor, horizon: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The prediction's two linear maps from impulse responses ``B`` ``[K, lags - delay,
    inputs, sensors]``: ``free`` ``[K, horizon, lags - 1, inputs, sensors]`` (the effect
    on ``y(t+h)`` of the past input change ``Δu(t-q)``) and ``forced`` ``[K, horizon,
    actuators, sensors]`` (of a held setpoint change of the first ``actuators`` inputs, the
    columns of ``c``: input changes ``c``)."""
    k, nl, A, F = B.shape
    own = c.shape[-1]
    lags = nl + delay
    full = torch.zeros(k, lags + horizon + 1, A, F, dtype=torch.float64)
    full[:, delay:lags] = B.double()
    free = torch.zeros(k, horizon, max(lags - 1, 1), A, F, dtype=torch.float64)
    for h in range(1, horizon + 1):
        for q in range(lags - 1):
            free[:, h - 1, q] = full[:, q + 1 : q + h + 1].sum(1)
    forced = torch.zeros(k, horizon, own, F, dtype=torch.float64)
    for h in range(1, horizon + 1):
        for m in range(1, h + 1):
            # input changes at t+1 .. t+m-1 reach y(t+m) through B_{m-j}
            for j in range(1, m):
                forced[:, h - 1] += full[:, m - j, :own] * c[j - 1].unsqueeze(-1)
    return free, forced


class LearnedMPC(nn.Module):
    """The MPC as a plain module: physical observations ``[B, window · frame]`` → setpoints
    scaled to ``[-1, 1]`` between ``low`` and ``high`` (see the module docstring).

    Build it with :meth:`from_model`; its ``config`` (the constructor's arguments) and its
    buffers are what ``policy.pt`` stores. ``zones``, ``actuators`` and ``disturbances``:
    the stand's sizes (a frame holds the zones' flatness first, then the setpoints in force,
    its measured disturbances last; the MPC moves the actuators only).
    """

    __constants__ = ["coverage"]  # TorchScript: a measuring roll's cost, or none, at export

    def __init__(
        self,
        n_members: int,
        lags: int,
        delay: int,
        ar_order: int,
        frame: int,
        window: int,
        actual: bool,
        horizon: int,
        sweeps: int,
        zones: int,
        actuators: int,
        disturbances: int = 0,
        coverage: bool = False,
    ) -> None:
        super().__init__()
        if lags < 2:
            raise ValueError(f"the MPC needs an impulse response of lags >= 2, got {lags}")
        if window < lags + ar_order:
            raise ValueError(
                f"the MPC needs at least lags + ar_order = {lags + ar_order} frames of history "
                f"to estimate the disturbance, got a window of {window}"
            )
        self.config = {
            "n_members": n_members,
            "lags": lags,
            "delay": delay,
            "ar_order": ar_order,
            "frame": frame,
            "window": window,
            "actual": bool(actual),
            "horizon": horizon,
            "sweeps": sweeps,
            "zones": zones,
            "actuators": actuators,
            "disturbances": disturbances,
            **({"coverage": True} if coverage else {}),  # a measuring roll's cost
        }
        self.zones, self.actuators = F, A = int(zones), int(actuators)
        self.coverage = bool(coverage)  # a measuring roll's: the cost over the covered zones
        self.disturbances = D = int(disturbances)
        self.previous = previous_slice((F, A))
        self.lags, self.delay, self.ar_order = lags, delay, ar_order
        self.frame, self.window, self.actual = frame, window, bool(actual)
        self.horizon, self.sweeps = horizon, sweeps
        k, nl = n_members, lags - delay
        self.register_buffer("B", torch.zeros(k, nl, A + D, F))
        self.register_buffer("phi", torch.zeros(k, ar_order, F, F))  # the model's Φ_j
        self.register_buffer("free", torch.zeros(k, horizon, max(lags - 1, 1), A + D, F))
        self.register_buffer("forced", torch.zeros(k, horizon, A, F))  # scaled by span
        self.register_buffer("hessian", torch.eye(A))
        self.register_buffer("hessian_inv", torch.eye(A))  # no linalg.solve: ONNX lacks it
        self.register_buffer("target", torch.zeros(F))
        self.register_buffer("low", torch.zeros(A))  # the output's scale: the bounds
        self.register_buffer("high", torch.ones(A))
        self.register_buffer("limit_low", torch.zeros(A))  # the setpoints it may choose
        self.register_buffer("limit_high", torch.ones(A))
        self.register_buffer("max_rate", torch.ones(A))
        if coverage:  # per number of covered zones c (the c of least reach): H_c, its inverse
            self.register_buffer("pattern_hessian", torch.eye(A).repeat(F + 1, 1, 1))
            self.register_buffer("pattern_hessian_inv", torch.eye(A).repeat(F + 1, 1, 1))

    @classmethod
    def from_model(
        cls,
        model,
        params: MPCParams,
        low: torch.Tensor,
        high: torch.Tensor,
        max_rate: torch.Tensor,
        target: Sequence[float],
        window: int,
        limits: tuple[torch.Tensor, torch.Tensor] | None = None,
        reach: Sequence[float] | None = None,
    ) -> LearnedMPC:
        """The MPC of a fitted :class:`~flatness.models.offset_free.OffsetFreeEnsemble`'s
        elites, for setpoints within ``low``..``high`` (``limits``: a narrower range, e.g.
        the logged one, clipped to the bounds) moving at most ``max_rate`` per sample
        towards ``target``, reading the last ``window`` frames. ``reach``: a measuring
        roll's zones' reach (:attr:`flatness.stand.Zone.reach_mm`): its cost is then over the
        zones the strip covers, which a strip covers from the least reach on."""
        p = model.params
        elites = model.elites
        B, phi = model.B[elites].double(), model.phi[elites].double()
        if params.members == "mean":
            B, phi = B.mean(0, keepdim=True), phi.mean(0, keepdim=True)
        mpc = cls(
            len(B), p.lags, p.delay, p.ar_order, model.frame, window, model.actual,
            params.horizon, params.sweeps, *model.sizes, reach is not None,
        )  # fmt: skip
        F, A = model.zones, model.actuators
        c = step_weights(model.gain, model.actual, params.horizon)
        free, forced = response_matrices(B, p.delay, c, params.horizon)
        span = (torch.as_tensor(high) - torch.as_tensor(low)).double()
        forced = forced * span.view(1, 1, A, 1)  # per unit of x = δ / span
        scale = 1.0 / (forced.shape[0] * params.horizon * F)
        hessian = scale * torch.einsum("khaf,khbf->ab", forced, forced)
        hessian = hessian + params.move_penalty * torch.eye(A, dtype=torch.float64)
        for name, value in (
            ("B", B), ("phi", phi), ("free", free), ("forced", forced), ("hessian", hessian),
            ("hessian_inv", torch.linalg.inv(hessian)),
            ("target", torch.as_tensor(list(target))), ("low", low), ("high", high),
            ("max_rate", max_rate),
        ):  # fmt: skip
            getattr(mpc, name).copy_(torch.as_tensor(value, dtype=torch.float32))
        if reach is not None:
            mpc._pattern_hessians(forced, params.move_penalty, reach)
        lo, hi = (low, high) if limits is None else limits
        lo = torch.maximum(torch.as_tensor(lo, dtype=torch.float32), mpc.low)
        hi = torch.minimum(torch.as_tensor(hi, dtype=torch.float32), mpc.high)
        mpc.limit_low.copy_(torch.minimum(lo, hi))
        mpc.limit_high.copy_(hi)
        return mpc.eval()

    def _pattern_hessians(self, forced: torch.Tensor, penalty: float, reach) -> None:
        """The QP's Hessian and its inverse where the strip covers the ``c`` zones of least
        ``reach``, for ``c = 0 .. zones`` (a strip covers a measuring roll's zones from the
        centre line out); the cost per covered zone as the full cost's per zone."""
        per_zone = torch.einsum("khaf,khbf->fab", forced, forced)  # [F, A, A]
        order = torch.argsort(torch.as_tensor(list(reach), dtype=torch.float64), stable=True)
        eye = torch.eye(self.actuators, dtype=torch.float64)
        for c in range(self.zones + 1):
            scale = 1.0 / (forced.shape[0] * self.horizon * max(c, 1))
            h = scale * per_zone[order[:c]].sum(0) + penalty * eye
            self.pattern_hessian[c] = h.float()
            self.pattern_hessian_inv[c] = torch.linalg.inv(h).float()

    # ------------------------------------------------------------------ prediction
    def predicted_error(
        self, observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``ŷ_k(t+h) - target`` with the setpoints held where they are, ``[K, B, horizon,
        zones]``, the setpoints in force ``s(t-1)`` and the actuators' input ``u(t)``
        (``[B, actuators]`` each)."""
        F = self.zones
        frames = observation.reshape(observation.shape[0], -1, self.frame)[:, -self.window :]
        sizes = (F, self.actuators, self.disturbances)
        y, u = frames[..., :F], input_series(frames, self.actual, sizes)
        dy, du = y[:, 1:] - y[:, :-1], u[:, 1:] - u[:, :-1]  # index i: the change into frame i+1
        n = du.shape[1]  # the newest change is du[:, n-1] = Δu(t)
        # input changes Δu(t-q), q = 0 .. lags-2, newest first
        past = du.flip(1)[:, : self.lags - 1]
        free = torch.einsum("bqa,khqaf->kbhf", past, self.free)
        # the disturbance changes the observer saw: Δw(τ) = Δy(τ) - Σ_k B_k Δu(τ-k)
        nl = self.lags - self.delay
        k = self.B.shape[0]
        dw = []
        for p in range(self.ar_order):  # τ = t - p, newest first
            i = n - 1 - p
            lagged = du[:, i - self.lags + 1 : i - self.delay + 1].flip(1)  # Δu(τ-delay) ...
            resp = torch.einsum("bla,klaf->kbf", lagged[:, :nl], self.B)
            dw.append(dy[:, i].unsqueeze(0) - resp)
        drift = torch.zeros(k, observation.shape[0], F, dtype=observation.dtype)
        cum = []
        hist = torch.stack(dw, 2) if dw else None  # [K, B, P, F], newest first
        for _ in range(self.horizon):
            if hist is not None:
                new = torch.einsum("kbpf,kpgf->kbg", hist, self.phi)
                hist = torch.cat((new.unsqueeze(2), hist[:, :, :-1]), 2)
                drift = drift + new
            cum.append(drift)
        forecast = torch.stack(cum, 2)  # [K, B, horizon, F]
        error = y[:, -1].unsqueeze(0).unsqueeze(2) + free + forecast - self.target
        return error, frames[:, -1, self.previous], u[:, -1, : self.actuators]

    def forward(
        self, observation: torch.Tensor, coverage: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Setpoints in ``[-1, 1]`` for ``observation``; on a measuring roll's stand
        (``config["coverage"]``) ``coverage`` ``[B, zones]`` says which zones the strip
        covers, the only ones the cost weighs."""
        error, previous, u_now = self.predicted_error(observation)
        offset = previous - u_now
        span = self.high - self.low
        # the residual at δ = 0 includes the pending offset s(t-1) - u(t) through G
        error = error + torch.einsum("ba,khaf->kbhf", offset / span, self.forced)
        if self.coverage:
            if coverage is None:
                raise ValueError(
                    "a measuring roll's MPC needs which zones the strip covers (coverage)"
                )
            w = coverage.to(error.dtype)
            count = w.sum(-1)
            scale = 1.0 / (error.shape[0] * self.horizon * count.clamp_min(1.0))
            grad = scale.unsqueeze(-1) * torch.einsum("kbhf,khaf,bf->ba", error, self.forced, w)
            c = count.long()
            hessian, hessian_inv = self.pattern_hessian[c], self.pattern_hessian_inv[c]
        else:
            scale = 1.0 / (error.shape[0] * self.horizon * self.zones)
            grad = scale * torch.einsum("kbhf,khaf->ba", error, self.forced)
            hessian, hessian_inv = self.hessian, self.hessian_inv
        rate = self.max_rate / span
        # the limits' interval clamped into the rate limit's: a setpoint in force outside
        # the limits moves back in at the rate limit
        lo = torch.minimum(torch.maximum((self.limit_low - previous) / span, -rate), rate)
        hi = torch.minimum(torch.maximum((self.limit_high - previous) / span, -rate), rate)
        batched = hessian.dim() == 3
        x = _times(grad, hessian_inv, batched).neg()  # symmetric
        x = torch.minimum(torch.maximum(x, lo), hi)
        for _ in range(self.sweeps):
            for j in range(self.actuators):
                g = _times(x, hessian[..., j, :], batched) + grad[:, j]
                xj = x[:, j] - g / hessian[..., j, j]
                xj = torch.minimum(torch.maximum(xj, lo[:, j]), hi[:, j])
                x = torch.cat((x[:, :j], xj.unsqueeze(1), x[:, j + 1 :]), 1)
        setpoint = previous + x * span
        setpoint = torch.minimum(torch.maximum(setpoint, self.low), self.high)
        return 2.0 * (setpoint - self.low) / span - 1.0


def _times(x: torch.Tensor, m: torch.Tensor, batched: bool) -> torch.Tensor:
    """``x @ m`` ``[B, A]`` for one ``m`` (``[A, A]``, or a row ``[A]``), or with one per row
    of ``x`` (``batched``: ``[B, A, A]`` or ``[B, A]``, a measuring roll's Hessian per row)."""
    if not batched:
        return x @ m
    return (x.unsqueeze(1) @ m).squeeze(1) if m.dim() == 3 else (x * m).sum(-1)


def make_mpc_actor(obs_stats: dict[str, Any] | None, action_dim: int, **config: Any) -> nn.Module:
    """The TensorDict module of a stored MPC (``policy.pt`` kind ``"mpc"``): ``config`` as
    :attr:`LearnedMPC.config`; the buffers come from the file's state dict."""
    if action_dim != config["actuators"]:
        raise ValueError(
            f"the MPC writes {config['actuators']} setpoints, got action_dim={action_dim}"
        )
    net = LearnedMPC(**config)
    return TensorDictModule(net, in_keys=mpc_in_keys(net), out_keys=["action"])


def mpc_in_keys(net: LearnedMPC) -> list[str]:
    """What the MPC reads: the observation, and on a measuring roll's stand which zones the
    strip covers (``coverage``, the env's and the dataset's)."""
    return ["observation", "coverage"] if net.coverage else ["observation"]


@dataclass
class DesignedMPC:
    """The learned MPC designed from the offset-free model of a run's train coils, with
    where that model lies and how long the design took."""

    net: LearnedMPC
    low: torch.Tensor
    high: torch.Tensor
    model_entry: str
    seconds: float

    def actor(self) -> TensorDictModule:
        return TensorDictModule(self.net, in_keys=mpc_in_keys(self.net), out_keys=["action"]).eval()

    def policy(self, max_rate: list[float] | None = None):
        """The MPC in physical units behind the same guard as a trained actor."""
        return physical_policy(self.actor(), self.low, self.high, max_rate=max_rate)


def design_mpc(
    params: MPCParams,
    model: ModelSettings,
    path: Path,
    td,
    meta: dict[str, Any],
    *,
    seed: int,
    cache_dir: str,
    flatness_limit: float,
    progress: bool = False,
) -> DesignedMPC:
    """The learned MPC of ``params`` designed from the log at ``path`` (``td``, ``meta``
    loaded): the offset-free model of ``model.offset_free`` on the train coils (bootstrap
    seeded by ``seed``; fitted or found under ``cache_dir``), the Table 1 bounds, the log's
    rate limit (operating limits at ``flatness_limit``) and, with ``bounds=logged``, its
    setpoint range. Where the run's model (its judge) is fitted on one half of the train
    coils (``model.offset_free.coils``), the design's model is fitted on the other."""
    t0 = time.perf_counter()
    of = dataclasses.replace(
        model.offset_free, seed=seed, coils=other_half(model.offset_free.coils)
    )
    settings = dataclasses.replace(model, name="offset_free", offset_free=of)
    fitted, _, info = evaluation_model(path, settings, cache_dir, verbose=False, loaded=(td, meta))
    stand = Stand.from_meta(meta)
    low, high = stand.action_bounds()
    limits = operating_limits(td, meta, flatness_limit, stand=stand)
    rate = torch.tensor(limits["max_rate"], dtype=torch.float32)
    target = meta["mdp"]["target"]
    window = int(meta["mdp"]["history"])
    logged = logged_range(td, meta) if params.bounds == "logged" else None
    reach = [z.reach_mm for z in stand.zones] if stand.partial else None
    net = LearnedMPC.from_model(fitted, params, low, high, rate, target, window, logged, reach)
    seconds = time.perf_counter() - t0
    if progress:
        print(
            f"learned MPC: the offset-free model of the train coils ({of.coils}; seed {seed}, "
            f"{info['entry']}), horizon {params.horizon}, designed in {seconds:.1f} s"
        )
    return DesignedMPC(net, low, high, str(info["entry"]), seconds)
