"""The offset-free dynamics ensemble: an evaluation model that ranks controllers like the plant.

Why a second model beside the PNN (:mod:`flatness.models.pnn`): the factory PI sets absolute
setpoints to cancel hidden per-coil disturbances, so a model fitted on absolute levels of
closed-loop data learns that the actions barely matter (docs/evaluation.md, "An evaluation
model that ranks like the plant"). This model is identified in *differences* and carries the
disturbance as an explicit state, estimated from the history (a disturbance observer):

    Δy(t+1) = Σ_{k=delay}^{lags-1} B_k Δu(t+1-k) + Δw(t+1)              (4 sensors)
    Δw(t+1) = Σ_{j=1}^{ar_order} Φ_j Δw(t+1-j) + ε,  ε ~ N(0, Σ)

``y`` is the measured flatness, ``u`` the input series: the actual actuator positions where
the log has them (then an actuator model ``a' = a + clip(g (s - a), ±r)``, fitted on the log,
turns the setpoints ``s`` into positions), else the setpoints in force, followed by the
stand's measured disturbances (the force under gauge control: known inputs, which no
controller sets). ``Δw`` is the
disturbance change the inputs do not explain; any constant per-coil offset drops out of the
differences, so the model is offset-free. A model env keeps, per member, the recent ``Δw``
it has observed (``Δy - B Δu`` along the history) and predicts the next from them.

**The disturbance across the width** (``disturbance``): ``vector`` (the default) fits the
disturbance change as one vector autoregression, ``Φ_j`` and ``Σ`` full ``4 × 4``: a sensor's
disturbance is predicted from every sensor's past, and the innovations are correlated. On a
stand the slow disturbance is a profile (the incoming strip's shape, the rolls' thermal
crown), so the sensors' slow changes are correlated across the width although their one-step
changes, the shapemeter's noise and vibration, are not; which share of the profile the
actuators can reach depends on that shape. ``diagonal`` fits each sensor's disturbance on its
own (``Φ_j`` and ``Σ`` diagonal): every direction of the profile then wanders alike, the
directions no actuator reaches among them, and the model finds every controller's floor too
high there (docs/results.md, "The user's path and the negatives").

**Fitting** (closed-loop data). The regression is fitted by generalised least squares
(Clarke's GLS: alternate ``B`` given the disturbance filter ``φ``, on filtered signals, and
``φ`` given ``B``, on the implied disturbance, per sensor; the vector disturbance model is
then fitted on the disturbance that ``B`` implies), which whitens the coloured disturbance (mill
vibration, drift) that a plain least-squares fit would otherwise explain with the feedback's
moves. Two choices remove the two biases that closed-loop data has (measured on a known
linear plant, docs/results-archive.md): lags below ``delay`` are left out (the shapemeter sees
the roll bite late; a contemporaneous input change is correlated with the sensor noise the PI
reacted to), and the head end of every coil (``skip_head`` samples: the weld-seam transient,
which the loops chase) is not fitted. All sums are quadratic forms in one Gram matrix per coil, so a
member on a bootstrap resample of the train coils costs a weighted sum of Grams.

**Ensemble.** ``ensemble_size`` members, each on a bootstrap resample of whole train coils
(blocks: the samples of a coil are not independent), the ``num_elites`` with the lowest
one-step NLL on the validation coils used for prediction, as the PNN.

**Halves** (``coils``): ``even`` or ``odd`` fits on every other train coil in the log's order
(the first, third, ... or the second, fourth, ...), so that both halves span the whole period
the log covers. A controller designed on one half and judged by a model of the other
(:func:`other_half`; the learned MPC's design does so, :func:`flatness.controllers.mpc.
design_mpc`) is not judged by the model whose errors it was optimised against.

**Identifiability** (:func:`identifiability`): how much of each actuator's moves the feedback
does not explain (the independent excitation: dither, operator moves, schedules), and how
well each gain is determined (its spread across the members). A gain with little independent
excitation is a guess, whatever the fit says.

Example:
    >>> import torch
    >>> from flatness.models.offset_free import OffsetFreeParams
    >>> OffsetFreeParams().context
    29
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from flatness.data.mdp import (
    absolute_setpoints,
    actual_slice,
    disturbance_count,
    frame_sizes,
    input_series,
    piece_offsets,
)
from flatness.models.coverage import SensorCoverage, coil_cover
from flatness.params import Params
from flatness.schema import ACTUAL_SUFFIX

LOG_2PI = math.log(2 * math.pi)


@dataclass
class OffsetFreeParams(Params):
    """``model.offset_free.*`` (``flatness/conf/model/offset_free.yaml``)."""

    lags: int = 16  # input-change lags (samples) of the impulse response
    delay: int = 1  # [samples] input changes younger than this do not reach the flatness
    ar_order: int = 12  # lags of the disturbance change's autoregression
    skip_head: int = 50  # [samples] after a coil start not fitted (weld-seam transient)
    gls_iterations: int = 10
    ridge: float = 1.0e-6  # relative Tikhonov term of the least-squares solves
    ensemble_size: int = 7
    num_elites: int = 5
    bootstrap: bool = True  # each member on a resample of whole train coils
    seed: int = 0
    coils: str = "all"  # the train coils fitted: all, or one half (even, odd; other_half)
    disturbance: str = "vector"  # vector: coupled across the sensors; diagonal: each alone

    @property
    def context(self) -> int:
        """Frames a model env needs behind a start to know its disturbance state."""
        return self.lags + self.ar_order + 1

    def check_values(self, key: str) -> None:
        for name in ("lags", "ensemble_size", "num_elites", "gls_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")
        for name in ("delay", "ar_order", "skip_head"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise self.error(key, name, "must be an integer >= 0")
        if self.delay >= self.lags:
            raise self.error(key, "delay", f"must be < lags={self.lags}")
        if self.num_elites > self.ensemble_size:
            raise self.error(key, "num_elites", f"must be <= ensemble_size={self.ensemble_size}")
        if self.ridge < 0:
            raise self.error(key, "ridge", "must be >= 0")
        if self.coils not in COILS:
            raise self.error(key, "coils", f"must be one of {COILS}")
        if self.disturbance not in DISTURBANCES:
            raise self.error(key, "disturbance", f"must be one of {DISTURBANCES}")


COILS = ("all", "even", "odd")  # OffsetFreeParams.coils
DISTURBANCES = ("vector", "diagonal")  # OffsetFreeParams.disturbance


def other_half(coils: str) -> str:
    """The train coils a controller is designed on when a model of ``coils`` judges it: the
    other half, or all of them where the judge sees all (``OffsetFreeParams.coils``)."""
    return {"all": "all", "even": "odd", "odd": "even"}[coils]


def half_of(ids: torch.Tensor, coils: str) -> torch.Tensor:
    """Which of the sorted coil ids ``ids`` the half ``coils`` holds (a bool mask)."""
    keep = torch.ones(len(ids), dtype=torch.bool)
    if coils != "all":
        keep[:] = False
        keep[(0 if coils == "even" else 1) :: 2] = True
    return keep


class OffsetFreeEnsemble(nn.Module):
    """The fitted members (buffers only: nothing here is trained by gradients).

    ``B`` ``[E, lags - delay, inputs, sensors]`` in I per physical input unit (the inputs:
    the ``actuators``, then the ``disturbances``), ``phi``
    ``[E, ar_order, sensors predicted, sensors predicting]`` (the disturbance
    autoregression ``Φ_j``), ``noise_chol`` ``[E, sensors, sensors]`` (the lower Cholesky
    factor of the innovations' covariance ``Σ``); the actuator model ``gain`` / ``rate``
    ``[actuators]`` when ``actual`` (the input series is the actual positions). ``zones``,
    ``actuators`` and ``disturbances``: the stand's sizes (a frame holds the zones'
    flatness first, its measured disturbances last).
    """

    def __init__(
        self,
        params: OffsetFreeParams,
        actual: bool,
        frame: int,
        zones: int,
        actuators: int,
        disturbances: int = 0,
    ) -> None:
        super().__init__()
        self.params, self.actual, self.frame = params, bool(actual), int(frame)
        self.zones, self.actuators = F, A = int(zones), int(actuators)
        self.disturbances = int(disturbances)
        e, nl = params.ensemble_size, params.lags - params.delay
        self.register_buffer("B", torch.zeros(e, nl, A + self.disturbances, F))
        self.register_buffer("phi", torch.zeros(e, params.ar_order, F, F))
        self.register_buffer("noise_chol", torch.zeros(e, F, F))
        self.register_buffer("gain", torch.ones(A))
        self.register_buffer("rate", torch.full((A,), math.inf))
        self.register_buffer("elites", torch.arange(params.num_elites))

    @property
    def context(self) -> int:
        return self.params.context

    @property
    def noise_sd(self) -> torch.Tensor:
        """Each member's one-step innovation standard deviation per sensor ``[E, zones]``."""
        return self.noise_chol.square().sum(-1).sqrt()

    @property
    def sizes(self) -> tuple[int, int, int]:
        """``(zones, actuators, disturbances)``."""
        return self.zones, self.actuators, self.disturbances

    def inputs(self, frames: torch.Tensor) -> torch.Tensor:
        """The input series ``u`` of frames ``[..., frame]``: actual positions or setpoints
        in force, then the measured disturbances."""
        return input_series(frames, self.actual, self.sizes)

    def actuate(self, position: torch.Tensor, setpoint: torch.Tensor) -> torch.Tensor:
        """The actuator model: the positions one sample after ``setpoint`` was sent."""
        move = self.gain * (setpoint - position)
        return position + torch.maximum(torch.minimum(move, self.rate), -self.rate)

    def steady_gains(self, members: torch.Tensor | None = None) -> torch.Tensor:
        """The steady-state gains ``[M, sensors, inputs]`` (I per kN or mm; the actuators'
        first, then the measured disturbances')."""
        b = self.B if members is None else self.B[members]
        return b.sum(1).transpose(-1, -2)

    def select(self, members: torch.Tensor) -> OffsetFreeEnsemble:
        """A copy holding only ``members``, all of them its elites."""
        members = torch.as_tensor(members, dtype=torch.long)
        params = OffsetFreeParams(
            **{**asdict(self.params), "ensemble_size": len(members), "num_elites": len(members)}
        )
        out = OffsetFreeEnsemble(params, self.actual, self.frame, *self.sizes)
        for name in ("B", "phi", "noise_chol"):
            getattr(out, name).copy_(getattr(self, name)[members])
        out.gain.copy_(self.gain)
        out.rate.copy_(self.rate)
        return out.eval()

    def save(self, path: str | Path, metrics: dict[str, Any] | None = None) -> None:
        torch.save(
            {
                "state_dict": self.state_dict(),
                "params": asdict(self.params),
                "actual": self.actual,
                "frame": self.frame,
                "zones": self.zones,
                "actuators": self.actuators,
                "disturbances": self.disturbances,
                "metrics": metrics or {},
            },
            path,
        )

    @classmethod
    def load(cls, path: str | Path) -> tuple[OffsetFreeEnsemble, dict[str, Any]]:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        sizes = blob["zones"], blob["actuators"], blob.get("disturbances", 0)
        model = cls(OffsetFreeParams(**blob["params"]), blob["actual"], blob["frame"], *sizes)
        model.load_state_dict(blob["state_dict"])
        return model.eval(), blob["metrics"]


# --------------------------------------------------------------------------- data
@dataclass
class Series:
    """Per transition row of a dataset slice: ``dy`` (next flatness − flatness), ``du``
    (next input − input, physical units), the piece offset and the sample index."""

    dy: torch.Tensor
    du: torch.Tensor
    offsets: torch.Tensor
    step: torch.Tensor
    coil: torch.Tensor
    covered: torch.Tensor | None = None  # [rows, zones]: a measuring roll's coverage


def series(part, meta: dict[str, Any], actual: bool) -> Series:
    """The differenced series of a history-MDP dataset slice (frames in ``observation``)."""
    obs = part["observation"].double()
    nxt = part["next", "observation"].double()
    zones = frame_sizes(meta)[0]
    return Series(
        dy=nxt[:, :zones] - obs[:, :zones],
        du=input_series(nxt, actual, meta) - input_series(obs, actual, meta),
        offsets=piece_offsets(part["coil_id"], part["step"]),
        step=part["step"].reshape(-1),
        coil=part["coil_id"].reshape(-1),
        covered=part["coverage"] & part["next", "coverage"] if "coverage" in part.keys() else None,
    )


def _columns(s: Series, params: OffsetFreeParams, rows: torch.Tensor) -> torch.Tensor:
    """``Z`` of the fit rows: for shifts ``j = 0..ar_order`` the input-change lags at row
    ``r - j`` (``(lags - delay) * actuators`` columns each), then the flatness changes at
    ``r - j`` (one per zone)."""
    p = params
    ks = torch.arange(p.delay, p.lags)
    xs, ys = [], []
    for j in range(p.ar_order + 1):
        xs.append(s.du[(rows - j).unsqueeze(-1) - ks].reshape(len(rows), -1))
        ys.append(s.dy[rows - j])
    return torch.cat(xs + ys, -1)


def fit_rows(s: Series, params: OffsetFreeParams) -> torch.Tensor:
    """Rows whose lags all lie in their piece, after the head end."""
    need = params.lags - 1 + params.ar_order
    ok = (s.offsets >= need) & (s.step >= params.skip_head)
    return ok.nonzero().squeeze(-1)


def coil_grams(s: Series, params: OffsetFreeParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Per coil, the Gram matrix ``Zᵀ Z`` of its fit rows ``[C, n, n]`` and the row counts."""
    rows = fit_rows(s, params)
    coils = s.coil[rows]
    ids = torch.unique(coils)
    grams, counts = [], []
    for c in ids:
        z = _columns(s, params, rows[coils == c])
        grams.append(z.T @ z)
        counts.append(len(z))
    if not grams:
        raise ValueError(
            "no transitions to fit the offset-free model: every piece is shorter than "
            f"lags - 1 + ar_order = {params.lags - 1 + params.ar_order} samples after "
            f"skip_head = {params.skip_head}"
        )
    return torch.stack(grams), torch.tensor(counts, dtype=torch.float64)


class _Layout:
    """Where the blocks of ``Z`` lie, for ``zones`` sensors and ``actuators`` inputs."""

    def __init__(self, params: OffsetFreeParams, zones: int, actuators: int) -> None:
        self.f = zones
        self.nx = (params.lags - params.delay) * actuators
        self.p = params.ar_order
        self.ny0 = self.nx * (self.p + 1)

    def x(self, j: int) -> slice:
        return slice(j * self.nx, (j + 1) * self.nx)

    def y(self, j: int, i: int) -> int:
        return self.ny0 + j * self.f + i

    @classmethod
    def of_response(cls, params: OffsetFreeParams, b: torch.Tensor) -> _Layout:
        """The layout of a member whose input response is ``b`` ``[nx, zones]``."""
        return cls(params, b.shape[1], b.shape[0] // (params.lags - params.delay))


def _sensor_forms(lay: _Layout, b: torch.Tensor, i: int, n: int) -> torch.Tensor:
    """Coefficients over ``Z`` of sensor ``i``'s implied disturbance changes ``Δw_i(r - j) =
    Δy_i(r - j) - X_j b`` for ``j = 0 .. ar_order`` (``b``: its response), ``[P + 1, n]``."""
    w = torch.zeros(lay.p + 1, n, dtype=torch.float64)
    for j in range(lay.p + 1):
        w[j, lay.y(j, i)] = 1.0
        w[j, lay.x(j)] = -b
    return w


def _residual_vector(lay: _Layout, b: torch.Tensor, phi: torch.Tensor, i: int, n: int):
    """Coefficients over ``Z`` of sensor ``i``'s one-step residual
    ``(1 - φ(q)) (Δy_i - X b)``."""
    c = torch.cat((torch.ones(1, dtype=torch.float64), -phi.double()))
    return c @ _sensor_forms(lay, b, i, n)


def _solve(gram: torch.Tensor, rhs: torch.Tensor, ridge: float) -> torch.Tensor:
    scale = gram.diagonal().mean().clamp_min(1e-30)
    eye = torch.eye(len(gram), dtype=gram.dtype)
    return torch.linalg.solve(gram + ridge * scale * eye, rhs)


def gls(gram: torch.Tensor, count, params: OffsetFreeParams, zones: int):
    """``(B [nx, zones], phi [P, zones], residual variance [zones])`` from one Gram matrix
    of ``zones`` sensors (:func:`coil_grams`), or one per sensor ``[zones, n, n]`` with its
    ``count`` ``[zones]`` (of the coils that cover it, :mod:`flatness.models.coverage`)."""
    per_sensor = gram.dim() == 3
    n, q = gram.shape[-1], params.ar_order + 1
    actuators = (n // q - zones) // (params.lags - params.delay)
    lay, F = _Layout(params, zones, actuators), zones
    b = torch.zeros(lay.nx, F, dtype=torch.float64)
    phi = torch.zeros(lay.p, F, dtype=torch.float64)
    var = torch.zeros(F, dtype=torch.float64)
    q = lay.p + 1
    grams = gram
    for i in range(F):
        gram, cnt = (grams[i], float(count[i])) if per_sensor else (grams, count)
        gxx_blocks = gram[: lay.ny0, : lay.ny0].reshape(q, lay.nx, q, lay.nx)
        gxy_blocks = gram[: lay.ny0, [lay.y(m, i) for m in range(q)]].reshape(q, lay.nx, q)
        for _ in range(params.gls_iterations):
            # B given φ: filtered inputs against the filtered flatness change
            c = torch.cat((torch.ones(1, dtype=torch.float64), -phi[:, i]))
            gxx = torch.einsum("j,m,jamb->ab", c, c, gxx_blocks)
            gxy = torch.einsum("j,m,jam->a", c, c, gxy_blocks)
            b[:, i] = _solve(gxx, gxy, params.ridge)
            if lay.p == 0:
                break
            # φ given B: the implied disturbance change w_j = Δy_i(r-j) - X_j b
            w = _sensor_forms(lay, b[:, i], i, n)
            gw = w @ gram @ w.T
            phi[:, i] = _solve(gw[1:, 1:], gw[1:, 0], params.ridge)
        v = _residual_vector(lay, b[:, i], phi[:, i], i, n)
        var[i] = (v @ gram @ v) / max(cnt, 1.0)
    return b, phi, var.clamp_min(1e-12)


def _disturbance_forms(lay: _Layout, b: torch.Tensor, n: int) -> torch.Tensor:
    """Coefficients over ``Z`` of the implied disturbance changes ``Δw(r - j) = Δy(r - j) -
    X_j b``, ``[(ar_order + 1) * zones, n]``: shift ``j`` major, sensor minor."""
    w = torch.stack([_sensor_forms(lay, b[:, i], i, n) for i in range(lay.f)], 1)
    return w.reshape((lay.p + 1) * lay.f, n)


def disturbance_model(
    gram: torch.Tensor, count: float, b, phi, var, params: OffsetFreeParams
) -> tuple[torch.Tensor, torch.Tensor]:
    """The disturbance autoregression ``Φ`` ``[P, zones, zones]`` (predicted sensor,
    predicting sensor) and the innovations' covariance ``Σ`` ``[zones, zones]`` of a member
    whose input response is ``b`` (``OffsetFreeParams.disturbance``): ``diagonal`` takes the
    per-sensor ``phi`` ``[P, zones]`` and ``var`` ``[zones]`` of :func:`gls`; ``vector``
    fits the vector autoregression of the implied disturbance change by least squares."""
    if params.disturbance == "diagonal":
        return torch.diag_embed(phi), torch.diag(var)
    lay = _Layout.of_response(params, b)
    F = lay.f
    w = _disturbance_forms(lay, b, len(gram))
    gw = w @ gram @ w.T
    now, past = slice(0, F), slice(F, None)
    if lay.p:
        coef = _solve(gw[past, past], gw[past, now], params.ridge)  # [P*4 predicting, 4]
    else:
        coef = torch.zeros(0, F, dtype=torch.float64)
    sigma = (gw[now, now] - gw[now, past] @ coef) / max(count, 1.0)
    sigma = 0.5 * (sigma + sigma.T)
    floor = 1e-12 * torch.eye(F, dtype=torch.float64)
    return coef.reshape(lay.p, F, F).transpose(1, 2).contiguous(), sigma + floor


def member_nll(gram: torch.Tensor, count: float, b, phi, sigma, params) -> float:
    """Mean one-step Gaussian NLL per value of a member (input response ``b``, disturbance
    autoregression ``phi`` ``[P, zones, zones]``, innovations' covariance ``sigma``
    ``[zones, zones]``) on rows whose Gram is ``gram``."""
    lay = _Layout.of_response(params, b)
    F = lay.f
    w = _disturbance_forms(lay, b, len(gram))
    residual = w[:F] - torch.einsum("jio,jon->in", phi, w[F:].reshape(lay.p, F, -1))
    moment = residual @ gram @ residual.T / max(count, 1.0)
    chol = torch.linalg.cholesky(sigma)
    mahal = torch.cholesky_solve(moment, chol).diagonal().sum()
    logdet = 2 * chol.diagonal().log().sum()
    return float(0.5 * (mahal + logdet + F * LOG_2PI)) / F


def fit_actuators(part, actual: bool, meta: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """The actuator model ``(gain, rate)`` from the logged setpoints and positions: the
    least-squares share of the gap closed per sample, and the largest logged move per sample
    (the model never moves an actuator faster than the log shows one moving)."""
    A = frame_sizes(meta)[1]
    if not actual:
        return torch.ones(A), torch.full((A,), math.inf)
    obs = part["observation"].double()
    nxt = part["next", "observation"].double()
    pos = obs[:, actual_slice(meta)]
    moved = nxt[:, actual_slice(meta)] - pos
    sp = absolute_setpoints(obs, part["action"].double(), meta)
    gap = sp - pos
    gain = (moved * gap).sum(0) / (gap * gap).sum(0).clamp_min(1e-30)
    return gain.clamp(0.0, 1.0).float(), moved.abs().max(0).values.float()


def train_half(train, coils: str):
    """The rows of the train coils in the half ``coils`` (``OffsetFreeParams.coils``)."""
    if coils == "all":
        return train
    coil = train["coil_id"].reshape(-1)
    ids = torch.unique(coil)
    keep = half_of(ids, coils)
    if int(keep.sum()) < 2:
        raise ValueError(
            f"model.offset_free.coils={coils} leaves {int(keep.sum())} of the {len(ids)} "
            "train coils to fit (at least 2 needed); use coils=all or more coils"
        )
    return train[torch.isin(coil, ids[keep])]


def fit_offset_free(
    train, val, meta: dict[str, Any], params: OffsetFreeParams
) -> tuple[OffsetFreeEnsemble, dict[str, Any]]:
    """Fit the ensemble on the ``train`` slice, elites on ``val`` (history-MDP slices)."""
    t0 = time.perf_counter()
    train = train_half(train, params.coils)
    frame = len(meta["mdp"]["frame"])
    F, A = frame_sizes(meta)
    D = disturbance_count(meta)
    actual = any(n.endswith(ACTUAL_SUFFIX) for n in meta["mdp"]["frame"])
    s_train, s_val = series(train, meta, actual), series(val, meta, actual)
    scale = s_train.du.std(0).clamp_min(1e-12)  # conditioning only
    s_train.du, s_val.du = s_train.du / scale, s_val.du / scale
    grams, counts = coil_grams(s_train, params)
    val_grams, val_counts = coil_grams(s_val, params)
    val_gram, val_count = val_grams.sum(0), float(val_counts.sum())
    cov = None  # a measuring roll's: each sensor on the coils that cover it
    if s_train.covered is not None:
        params = replace(params, disturbance="diagonal")
        cover = [coil_cover(x.covered, x.coil, fit_rows(x, params)) for x in (s_train, s_val)]
        cov = SensorCoverage((cover[0], grams, counts), (cover[1], val_grams, val_counts))
    gen = torch.Generator().manual_seed(params.seed)
    model = OffsetFreeEnsemble(params, actual, frame, F, A, D)
    nll, nl = [], params.lags - params.delay
    for e in range(params.ensemble_size):
        c = len(grams)
        pick = torch.randint(0, c, (c,), generator=gen) if params.bootstrap else torch.arange(c)
        weights = torch.bincount(pick, minlength=c).double()
        if cov is None:
            gram = (weights[:, None, None] * grams).sum(0)
            count = float((weights * counts).sum())
        else:
            gram, count = cov.member(weights)
        b, phi, var = gls(gram, count, params, F)
        phi, sigma = disturbance_model(gram, count, b, phi, var, params)
        nll.append(
            member_nll(val_gram, val_count, b, phi, sigma, params)
            if cov is None
            else cov.nll(_residual_vector, _Layout.of_response(params, b), b, phi, var)
        )
        unscaled = b.reshape(nl, A + D, F) / scale.reshape(1, A + D, 1)
        model.B[e] = unscaled.float()
        model.phi[e] = phi.float()
        model.noise_chol[e] = torch.linalg.cholesky(sigma).float()
    nll_t = torch.tensor(nll)
    model.elites.copy_(torch.argsort(nll_t)[: params.num_elites].sort().values)
    gain, rate = fit_actuators(train, actual, meta)
    model.gain.copy_(gain)
    model.rate.copy_(rate)
    log = {
        "seconds": time.perf_counter() - t0,
        "train_coils": len(grams),
        "coils": params.coils,
        "train_transitions": int(counts.sum()),
        "val_transitions": int(val_count),
        "val_nll_per_member": nll,
        "elites": model.elites.tolist(),
        "input": "actual positions" if actual else "setpoints in force",
        "disturbance": params.disturbance,  # diagonal where the strip leaves zones
    }
    return model.eval(), log
