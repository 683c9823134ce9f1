"""The evaluation model: fit it on a stored dataset, measure it, cache it for every later
run (:func:`evaluation_model`, the stage driver of ``flatness-model`` and the main job).

``model=pnn`` (the paper's): the PNN ensemble (:mod:`flatness.models.pnn`), in
:class:`~flatness.envs.PNNEnv`. ``model=offset_free``: the offset-free dynamics ensemble
(:mod:`flatness.models.offset_free`, a history MDP's frames), in
:class:`~flatness.envs.offset_free_env.OffsetFreeEnv`, its quality report with the
identifiability figure.

The fitted model lives under ``<cache_dir>/<name>/<hash>``, ``<hash>`` covering the dataset's
content hash and the model and quality settings, written atomically
(:func:`flatness.cache.atomic_directory`): the jobs of a sweep that share a dataset
share one evaluation model, and none reads a half-written one. The entry holds
``model.pt`` (parameters, normalisation, elites, metrics), ``quality.json``
(:func:`flatness.models.quality.model_quality`) and ``fit.json`` (the fit log).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from flatness.cache import (
    atomic_directory,
    cache_entry,
    config_hash,
    exclusive,
    files_sha256,
    set_aside,
    write_json_atomic,
)
from flatness.data.dataset import load_dataset
from flatness.data.mdp import PREVIOUS_PREFIX
from flatness.data.replay import split_view
from flatness.envs.offset_free_env import open_loop
from flatness.models.identifiability import identifiability
from flatness.models.offset_free import OffsetFreeEnsemble, OffsetFreeParams, fit_offset_free
from flatness.models.pnn import PNNEnsemble, PNNParams, arrays, fit_pnn, observation_range
from flatness.models.quality import model_quality, quality_lines
from flatness.params import Params
from flatness.schema import ACTUAL_SUFFIX, ConfigError
from flatness.stand import Stand

MODELS = ("pnn", "offset_free")
CACHE_VERSION = 4  # bump when fitting or the quality report changes what a config produces


@dataclass
class QualitySettings(Params):
    """``model.quality``: the open-loop horizons of the quality report and its sampling."""

    horizons: list[int] = None  # type: ignore[assignment]
    particles: int = 32
    max_windows: int = 2000

    VARIABLE_LENGTH = ("horizons",)

    def __post_init__(self) -> None:
        if self.horizons is None:
            self.horizons = [1, 10, 50]

    def check_values(self, key: str) -> None:
        for name in ("particles", "max_windows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")
        if any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.horizons):
            raise self.error(key, "horizons", "must hold integers >= 1")


def schema_observation_range(meta: dict[str, Any]) -> tuple[list[float], list[float]]:
    """The stand's ranges (as stored with the dataset) of each observation entry."""
    stand = Stand.from_meta(meta)
    ranges = {z.name: (z.low, z.high) for z in stand.zones}
    for a in stand.actuators:
        ranges[a.name + ACTUAL_SUFFIX] = (a.low, a.high)
        ranges[PREVIOUS_PREFIX + a.name] = (a.low, a.high)  # history frames
    names = meta["mdp"]["observation"]
    return [ranges[n][0] for n in names], [ranges[n][1] for n in names]


def fit_on_dataset(
    td: TensorDictBase,
    meta: dict[str, Any],
    params: PNNParams,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[PNNEnsemble, dict[str, Any]]:
    """Fit on the train split with early stopping on the val split of a stored dataset."""
    train = arrays(split_view(td, meta, "train"))
    val = arrays(split_view(td, meta, "val"))
    if not len(val[0]):
        raise ConfigError(
            "the PNN needs validation coils for early stopping and elites; the dataset's val "
            "split is empty: set data.split.val > 0"
        )
    norm = meta["normalisation"]
    obs_stats = (
        torch.tensor(norm["observation"]["mean"]),
        torch.tensor(norm["observation"]["std"]),
    )
    action_stats = (torch.tensor(norm["action"]["mean"]), torch.tensor(norm["action"]["std"]))
    low, high = schema_observation_range(meta)
    return fit_pnn(
        train,
        val,
        params,
        observation_range(train[0], low, high),
        obs_stats,
        action_stats,
        progress,
    )


def load_or_fit(
    dataset: str | Path,
    params: PNNParams | OffsetFreeParams,
    quality: QualitySettings,
    cache_dir: str | Path,
    progress: Callable[[dict[str, Any]], None] | None = None,
    loaded: tuple[TensorDictBase, dict[str, Any]] | None = None,
) -> tuple[PNNEnsemble, dict[str, Any], Path, bool]:
    """The cached model of ``dataset`` with ``params``, fitting and measuring it if needed.

    ``loaded``: ``(td, meta)`` of ``dataset`` when the caller has opened it already.
    Returns ``(model, metrics, entry directory, cached)``; ``metrics`` holds ``"quality"``
    and ``"fit"``.
    """
    td, meta = load_dataset(dataset) if loaded is None else loaded
    key = config_hash(
        {
            "version": CACHE_VERSION,
            "dataset": meta["content_hash"],
            "model": asdict(params),
            "quality": asdict(quality),
        }
    )
    kind = OffsetFreeEnsemble if isinstance(params, OffsetFreeParams) else PNNEnsemble
    entry = cache_entry(cache_dir, "pnn" if kind is PNNEnsemble else "offset_free", key)
    if entry.is_dir() and (cached := _load_entry(entry, kind)) is not None:
        return (*_current(cached, td, meta), entry, True)
    with exclusive(entry):  # parallel jobs of a sweep: one fits, the others wait
        if entry.is_dir():
            if (cached := _load_entry(entry, kind, warn=False)) is not None:
                return (*_current(cached, td, meta), entry, True)
            set_aside(entry)  # damaged since it was written: refitted below
        return _fit_entry(entry, dataset, td, meta, params, quality, progress)


def _current(cached: tuple[Any, dict[str, Any]], td, meta: dict[str, Any]):
    """A cached entry's ``(model, metrics)`` with the offset-free model's identifiability
    measured again (a least-squares fit, cheap): the figure the verdict reads is always the
    one this version of the code defines, whenever the entry was written."""
    model, metrics = cached
    if isinstance(model, OffsetFreeEnsemble):
        ident = identifiability(model, split_view(td, meta, "train"), meta)
        metrics = {**metrics, "quality": {**metrics["quality"], "identifiability": ident}}
    return model, metrics


def _load_entry(entry: Path, kind: type = PNNEnsemble, warn: bool = True):
    """The entry's model if ``model.pt`` matches the SHA-256 recorded beside it, else None
    (reported on stderr; the caller refits)."""
    try:
        recorded = (entry / "model.pt.sha256").read_text().strip()
        if files_sha256({"model.pt": entry / "model.pt"}) == recorded:
            return kind.load(entry / "model.pt")
        problem = "model.pt does not match its recorded SHA-256"
    except Exception as err:  # missing files, unreadable model
        problem = f"{type(err).__name__}: {err}"
    if warn:
        print(
            f"flatness: warning: {entry.parent.name} cache entry {entry} is damaged "
            f"({problem}); refitting",
            file=sys.stderr,
        )
    return None


def _fit_entry(entry, dataset, td, meta, params, quality, progress):
    test = split_view(td, meta, "test")
    if not test.batch_size[0]:
        raise ConfigError("the dataset's test split is empty: set data.split.test > 0")
    train = split_view(td, meta, "train")
    if isinstance(params, OffsetFreeParams):
        model, log = fit_offset_free_on_dataset(td, meta, params)
        extra = {
            "rollout": lambda starts, k, n, seed: open_loop(model, test, meta, starts, k, n, seed),
            "key": "offset_free",
        }
    else:
        model, log = fit_on_dataset(td, meta, params, progress)
        extra = {}
    report = model_quality(
        model,
        train,
        test,
        meta["mdp"]["observation"],
        quality.horizons,
        quality.particles,
        quality.max_windows,
        params.seed,
        **extra,
    )
    if isinstance(params, OffsetFreeParams):
        report["identifiability"] = identifiability(model, train, meta)
    metrics = {"quality": report, "fit": {k: v for k, v in log.items() if k != "history"}}
    with atomic_directory(entry) as tmp:
        model.save(tmp / "model.pt", metrics)
        (tmp / "model.pt.sha256").write_text(files_sha256({"model.pt": tmp / "model.pt"}))
        write_json_atomic(tmp / "quality.json", report)
        write_json_atomic(tmp / "fit.json", log)
        (tmp / "source.json").write_text(json.dumps({"dataset": str(dataset)}, indent=1))
    return model, metrics, entry, False


def fit_offset_free_on_dataset(
    td: TensorDictBase, meta: dict[str, Any], params: OffsetFreeParams
) -> tuple[OffsetFreeEnsemble, dict[str, Any]]:
    """The offset-free ensemble on the train split, elites on the val split."""
    if meta["mdp"].get("name") != "history":
        raise ConfigError(
            f"model=offset_free needs mdp=history (its inputs are the setpoints in force and "
            f"the actual positions of the history frames); the dataset is mdp="
            f"{meta['mdp'].get('name')}: set mdp=history, or model=pnn"
        )
    val = split_view(td, meta, "val")
    if not val.batch_size[0]:
        raise ConfigError(
            "the offset-free model needs validation coils for its elites; the dataset's val "
            "split is empty: set data.split.val > 0"
        )
    try:
        return fit_offset_free(split_view(td, meta, "train"), val, meta, params)
    except ValueError as err:
        raise ConfigError(f"{err}; lower model.offset_free.lags, ar_order or skip_head") from None


@dataclass(frozen=True)
class ModelSettings:
    """``model.*`` checked: which model (``name``), its parameters and its quality report's
    settings."""

    pnn: PNNParams
    quality: QualitySettings
    name: str = "pnn"
    offset_free: OffsetFreeParams = None  # type: ignore[assignment]

    @property
    def params(self) -> PNNParams | OffsetFreeParams:
        """The chosen model's parameters."""
        return self.offset_free if self.name == "offset_free" else self.pnn


def read_model_config(model: Mapping[str, Any] | None) -> ModelSettings:
    """Check ``model.*`` (a plain mapping as in ``flatness/conf/model/pnn.yaml``)."""
    model = dict(model or {})
    name = model.get("name", "pnn")
    if name not in MODELS:
        raise ConfigError(f"model.name must be one of {MODELS}, got {name!r}")
    return ModelSettings(
        PNNParams.from_dict(model.get("pnn"), "model.pnn"),
        QualitySettings.from_dict(model.get("quality"), "model.quality"),
        name,
        OffsetFreeParams.from_dict(model.get("offset_free"), "model.offset_free"),
    )


def evaluation_model(
    dataset: str | Path,
    settings: ModelSettings,
    cache_dir: str | Path,
    verbose: bool = True,
    loaded: tuple[TensorDictBase, dict[str, Any]] | None = None,
) -> tuple[PNNEnsemble, dict[str, Any], dict[str, Any]]:
    """The evaluation model of a stored dataset (fitted, or found in the cache), with a
    progress bar on stderr; returns ``(model, metrics, info)``.

    ``info``: the dataset, the cache entry, whether it was cached and the parameters.
    ``loaded``: ``(td, meta)`` of ``dataset`` when the caller has opened it already.
    """
    bar = tqdm(
        total=settings.pnn.max_epochs,
        desc="fitting PNN",
        unit="epoch",
        file=sys.stderr,
        disable=not verbose or settings.name != "pnn",
    )

    def progress(record: dict[str, Any]) -> None:
        bar.update(1)
        bar.set_postfix(val_nll=f"{min(record['val_nll']):.3f}")

    try:
        model, metrics, entry, cached = load_or_fit(
            dataset, settings.params, settings.quality, cache_dir, progress, loaded
        )
    finally:
        bar.close()
    info = {
        "dataset": Path(dataset),
        "entry": entry,
        "cached": cached,
        "name": settings.name,
        "params": asdict(settings.params),
    }
    return model, metrics, info


def model_lines(model, metrics: dict[str, Any], info: dict[str, Any]) -> list[str]:
    """What ``flatness-model`` prints: the entry, the fit and the quality on the test coils
    (for the offset-free model, also its identifiability figure)."""
    fit = metrics["fit"]
    state = "cached" if info["cached"] else "fitted"
    if isinstance(model, OffsetFreeEnsemble):
        p = model.params
        lines = [
            f"offset-free dynamics ensemble ({state}) {info['entry']}",
            f"  dataset {info['dataset']}",
            f"  {p.ensemble_size} members, elites {fit['elites']}, input {fit['input']}, "
            f"lags {p.delay}..{p.lags - 1}, disturbance AR({p.ar_order}), fitted in "
            f"{fit['seconds']:.1f} s on {fit['train_transitions']} train transitions of "
            f"{fit['train_coils']} coils",
        ]
        lines += identifiability_lines(metrics["quality"].get("identifiability"))
    else:
        lines = [
            f"PNN ({state}) {info['entry']}",
            f"  dataset {info['dataset']}",
            f"  {model.params.ensemble_size} members, elites {fit['elites']}, {fit['epochs']} "
            f"epochs in {fit['seconds']:.1f} s on {fit['train_transitions']} train transitions",
        ]
    lines.append("quality on the test coils (physical units; NLL per value):")
    return lines + quality_lines(metrics["quality"])


def identifiability_lines(ident: dict[str, Any] | None) -> list[str]:
    """The identifiability figure as a table, with a warning per poorly determined gain."""
    if not ident:
        return []
    lines = [
        "identifiability (independent excitation: the share of each actuator's moves that the "
        "recent flatness and moves do not explain; the gain's spread over the bootstrap over "
        "coils; the excitation's flatness against the disturbance's, per sample):",
        f"  {'actuator':18s} {'indep. share':>12s} {'indep. sd':>10s} {'gain':>10s} "
        f"{'on':>11s} {'rel. sd':>8s} {'exc./dist.':>10s}",
    ]
    snr = ident.get("excitation_snr") or [math.nan] * len(ident["actuators"])
    for j, name in enumerate(ident["actuators"]):
        rel = ident["gain_rel_sd"][j]
        lines.append(
            f"  {name:18s} {ident['independent_share'][j]:12.3f} "
            f"{ident['independent_sd'][j]:10.4g} {ident['gain'][j]:10.4g} "
            f"{ident['gain_sensor'][j]:>11s} "
            + (f"{rel:8.3f}" if rel is not None else f"{'-':>8s}")
            + f" {snr[j]:10.3g}"
        )
    for j, name in enumerate(ident["actuators"]):
        rel = ident["gain_rel_sd"][j]
        if rel is None:
            lines.append(
                f"  WARNING: {name} never moves in the train coils: the log says nothing of "
                "its effect"
            )
        elif rel > 0.25:
            lines.append(
                f"  WARNING: the gain of {name} is poorly determined (members spread "
                f"{100 * rel:.0f} % of it): the log has too little "
                "independent excitation of it (dither, operator moves); rankings of "
                "controllers that use it differently are guesses"
            )
    return lines
