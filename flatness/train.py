"""``flatness-train``: the main job (Hydra entry point).

    flatness-train                                    # SQL on the embedded default
    flatness-train algo=cql seed=3                    # a baseline, another seed
    flatness-train experiment=smoke                   # end to end in well under a minute
    flatness-train -m experiment=paper_fig3b hydra/launcher=local   # a sweep, in parallel
    flatness-train resume=true hydra.run.dir=outputs/2026-12-13/10-00-00   # continue a run

dataset (cached, :mod:`flatness.make_dataset`) → PNN evaluation model (cached,
:mod:`flatness.models.cache`) → training of the algorithm of ``conf/algo`` with
:class:`~flatness.objectives.Updater` → an evaluation in :class:`~flatness.envs.PNNEnv`
every ``train.eval_every`` updates (same initial states and noise each time: the paper's
reward curve) → the final comparison with the factory PI in PNNEnv and, when the data is
the simulated mill, on :class:`~flatness.plant.MillEnv`, the ground truth.

The run directory (Hydra's) gets ``config.yaml`` (resolved), ``metrics.csv`` (one row per
log or evaluation), ``logs/`` (the TorchRL logger of ``conf/logger``),
``checkpoints/last.pt`` (atomic; ``resume=true`` continues from it and reproduces the
uninterrupted run), ``policy.pt`` (:mod:`flatness.policy`), ``summary.json`` and
``status.json`` (running / complete / failed). In a sweep a failing job records its error
in its ``status.json`` and the others go on; the sweep directory's ``sweep_status.json``
says which jobs failed.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from flatness.config import TrainParams, hydra_command, register_configs
from flatness.data.dataset import load_dataset
from flatness.data.historian import DataError
from flatness.data.limits import operating_limits
from flatness.data.mdp import observation_names
from flatness.data.replay import IndexSampler, split_view
from flatness.data.store import replace_atomically, write_json_atomic
from flatness.envs import PNNEnv, initial_states
from flatness.evaluate import (
    EvalParams,
    closed_loop,
    compare_with_pi,
    flatness_stats,
    logged_disagreement,
    pi_return,
    trace_signals,
    trace_start,
)
from flatness.fit_model import evaluation_model, model_settings
from flatness.make_dataset import dataset_for_run
from flatness.models import physical_policy
from flatness.objectives import NonFiniteError, make_loss, make_updater, read_algo
from flatness.objectives.recipes import TrainSettings, network_settings
from flatness.plant import MillEnv
from flatness.plant.mill import MillParams
from flatness.plant.pi import PIParams
from flatness.policy import save_policy
from flatness.schema import ConfigError

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "none")
HALT_ENV = "FLATNESS_HALT_AFTER"  # tests: die like a killed job right after this update
# keys a resumed run may change: the flag itself, and where its outputs go
RESUMABLE_CHANGES = ("resume",)


@dataclass
class Settings:
    """Everything checked before any work starts."""

    train: TrainParams
    eval: EvalParams
    algo: dict[str, Any]
    algo_settings: TrainSettings  # gamma, tau, policy_delay, batch_size (checked)
    actor_kind: str  # "deterministic" or "tanh_normal" (the loss's recipe)
    device: torch.device


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ConfigError(f"device must be auto, cpu, cuda or cuda:<i>, got {name!r}") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={name}: CUDA is not available here; use device=cpu or auto")
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"device must be auto, cpu, cuda or cuda:<i>, got {name!r}")
    return device


def check_config(cfg: DictConfig) -> Settings:
    """Reject a bad config, naming the key, before the dataset or any model is built."""
    train = TrainParams.from_dict(OmegaConf.to_container(cfg.train, resolve=True), "train")
    evaluation = EvalParams.from_dict(OmegaConf.to_container(cfg.eval, resolve=True), "eval")
    model_settings(cfg)
    algo, recipe, algo_settings = read_algo(cfg.algo)
    # build the loss once on placeholder statistics: every loss option is checked now
    dim = len(observation_names(cfg.mdp.name))
    make_loss(algo, {"mean": [0.0] * dim, "std": [1.0] * dim})
    if cfg.logger.backend not in LOGGERS:
        raise ConfigError(f"logger.backend must be one of {LOGGERS}, got {cfg.logger.backend!r}")
    return Settings(train, evaluation, algo, algo_settings, recipe.actor,
                    resolve_device(cfg.device))  # fmt: skip


# ------------------------------------------------------------------------------ pieces
def make_logger(cfg: DictConfig, run_dir: Path):
    """The TorchRL logger of ``conf/logger`` writing under ``<run dir>/logs`` (or None)."""
    backend = cfg.logger.backend
    if backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    kwargs = dict(cfg.logger.kwargs or {})
    if backend == "mlflow" and "tracking_uri" in kwargs:  # a server; get_logger sets a file URI
        try:
            from torchrl.record.loggers.mlflow import MLFlowLogger

            return MLFlowLogger(exp_name=cfg.logger.project, **kwargs)
        except ImportError as err:
            raise ConfigError(f"logger=mlflow needs its package: pip install -e '.[mlflow]' ({err})"
                              ) from err  # fmt: skip
    extra = {"wandb": {"wandb_kwargs": {"project": cfg.logger.project, "dir": str(run_dir),
                                        **kwargs}},
             "mlflow": {"mlflow_kwargs": kwargs}}.get(backend, {})  # fmt: skip
    try:
        return get_logger(backend, logger_name=str(run_dir / "logs"),
                          experiment_name=cfg.logger.project, **extra)  # fmt: skip
    except ImportError as err:
        raise ConfigError(
            f"logger={backend} needs its package: pip install -e '.[{backend}]' ({err})"
        ) from err


def flat_config(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(flat_config(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: obj}


def check_resume(saved: dict[str, Any], current: dict[str, Any]) -> None:
    """A resumed run must have the config of the run it continues."""
    a, b = flat_config(saved), flat_config(current)
    changed = sorted(k for k in set(a) | set(b)
                     if a.get(k) != b.get(k) and k not in RESUMABLE_CHANGES)  # fmt: skip
    if changed:
        shown = ", ".join(f"{k} ({a.get(k)!r} -> {b.get(k)!r})" for k in changed[:8])
        raise ConfigError(
            f"resume=true: the config differs from the run's checkpoint in {shown}; resume "
            "with the run's own overrides (see its config.yaml) or start a new run"
        )


class Metrics:
    """``metrics.csv``: one row per loss log or evaluation, rewritten atomically."""

    def __init__(self, path: Path, rows: list[dict[str, Any]] | None = None) -> None:
        self.path, self.rows = path, list(rows or [])

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)

    def write(self) -> None:
        frame = pd.DataFrame(self.rows)
        replace_atomically(self.path, lambda tmp: frame.to_csv(tmp, index=False))


CHECKPOINT_FORMAT = "flatness-checkpoint-1"
PREVIOUS_CHECKPOINT = "previous.pt"


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` to ``path`` atomically, the one before it kept as ``previous.pt``.

    The file holds the serialised state and its SHA-256, so a truncated or altered file is
    recognised on load (:func:`load_checkpoint`) instead of resuming from bad numbers.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    payload = buffer.getvalue()
    blob = {"format": CHECKPOINT_FORMAT, "sha256": hashlib.sha256(payload).hexdigest(),
            "payload": torch.frombuffer(bytearray(payload), dtype=torch.uint8)}  # fmt: skip

    def write(tmp: Path) -> None:
        torch.save(blob, tmp)
        if path.exists():  # a kill from here to the rename leaves previous.pt to resume from
            os.replace(path, path.with_name(PREVIOUS_CHECKPOINT))

    replace_atomically(path, write)


def read_checkpoint(path: Path) -> dict[str, Any]:
    """One checkpoint file, checked against its hash (``weights_only``: nothing executes)."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError("not a flatness checkpoint")
    payload = blob["payload"].numpy().tobytes()
    if hashlib.sha256(payload).hexdigest() != blob["sha256"]:
        raise ValueError("its content does not match its SHA-256 (altered or damaged)")
    return torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """The newest readable checkpoint: ``path`` (``last.pt``), else ``previous.pt``.

    A damaged ``last.pt`` is reported on stderr, naming the file and what is wrong, and the
    run resumes from the one before; if neither can be read, a ConfigError names both.
    """
    problems = []
    for candidate in (path, path.with_name(PREVIOUS_CHECKPOINT)):
        if not candidate.is_file():
            problems.append(f"{candidate}: missing")
            continue
        try:
            state = read_checkpoint(candidate)
        except Exception as err:  # truncated zip, wrong hash, not a checkpoint, ...
            problems.append(f"{candidate}: {type(err).__name__}: {err}")
            continue
        if problems:
            print(f"flatness-train: warning: {problems[0]}; resuming from {candidate} "
                  f"(update {state['step']})", file=sys.stderr)  # fmt: skip
        return state
    raise ConfigError(
        "resume=true but no checkpoint of this run can be read ("
        + "; ".join(problems)
        + "); point hydra.run.dir at the run to continue, or start it afresh"
    )


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "replay": generator.get_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any], generator: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    generator.set_state(state["replay"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ---------------------------------------------------------------------------- training
def train(cfg: DictConfig, run_dir: Path, progress: bool = True) -> dict[str, Any]:
    """The whole job; returns the summary (also written to ``summary.json``)."""
    t_start = time.perf_counter()
    settings = check_config(cfg)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    ckpt_path = run_dir / "checkpoints" / "last.pt"
    checkpoint = None
    if cfg.resume:
        checkpoint = load_checkpoint(ckpt_path)
        check_resume(checkpoint["config"], resolved)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(resolved))

    # the validation summary (cached or not), validation_report.json and dataset.json
    path, meta, _ = dataset_for_run(cfg, run_dir, verbose=progress)
    n_train = meta["split_transitions"]["train"]
    batch_size = settings.algo_settings.batch_size
    if batch_size > n_train:
        raise ConfigError(
            f"algo.batch_size={batch_size} is larger than the {n_train} train transitions of "
            "the dataset; lower algo.batch_size or use more data (data.num_coils)"
        )
    model, model_metrics, model_info = evaluation_model(cfg, verbose=progress,
                                                        dataset=(path, meta))  # fmt: skip
    td, meta = load_dataset(path)
    obs_stats = meta["normalisation"]["observation"]
    action = meta["normalisation"]["action"]
    low, high = torch.tensor(action["low"]), torch.tensor(action["high"])
    device, tp, ep = settings.device, settings.train, settings.eval

    torch.manual_seed(cfg.seed)
    loss = make_loss(settings.algo, obs_stats).to(device)
    updater = make_updater(loss, settings.algo, on_nonfinite=tp.on_nonfinite)
    generator = torch.Generator().manual_seed(int(cfg.seed))
    rb = IndexSampler((td, meta), "train", batch_size, in_memory=tp.in_memory,
                      device=device, scale_actions=True, generator=generator)  # fmt: skip
    pool = initial_states(td, meta, ep.split, ep.start)
    networks = network_settings(settings.algo)

    def physical_actor():
        actor = loss.get_stateful_net("actor_network").to("cpu").eval()
        return actor, physical_policy(actor, low, high)

    def curve_env() -> PNNEnv:  # the learning curve's episodes, the same at every evaluation
        return PNNEnv(model, pool, (low, high), batch_size=ep.episodes, horizon=ep.horizon,
                      mode=ep.mode, seed=ep.seed)  # fmt: skip

    def evaluate_now(step: int) -> dict[str, Any]:
        _, policy = physical_actor()
        rollout = closed_loop(curve_env(), policy, ep.horizon)
        stats = flatness_stats(rollout)
        disagreement = float(rollout["next", "model_disagreement"].mean())
        row = {
            "step": step,
            "kind": "eval",
            "eval_return": stats["return"],
            "eval_mean_abs": stats["mean_abs_all"],
            "eval_disagreement": disagreement,
        }
        row.update({f"eval_mean_abs_{i + 1}": v for i, v in enumerate(stats["mean_abs"])})
        return row

    metrics = Metrics(run_dir / "metrics.csv")
    logger = make_logger(cfg, run_dir)
    start = 0
    if checkpoint is not None:
        loss.load_state_dict(checkpoint["loss"])
        updater.load_state_dict(checkpoint["updater"])
        set_rng_state(checkpoint["rng"], generator)
        metrics = Metrics(run_dir / "metrics.csv", checkpoint["metrics"])
        start = checkpoint["step"]
    else:
        metrics.add(evaluate_now(0))

    def log(row: dict[str, Any]) -> None:
        metrics.add(row)
        if logger is not None:
            for k, v in row.items():
                if k not in ("step", "kind") and isinstance(v, int | float):
                    logger.log_scalar(k, v, step=row["step"])

    halt = int(os.environ.get(HALT_ENV, "0") or 0)
    bar = tqdm(total=tp.steps, initial=start, desc=f"{cfg.algo.name} seed {cfg.seed}",
               unit="upd", file=sys.stderr, disable=not progress, mininterval=1.0)  # fmt: skip
    last_eval = metrics.rows[-1].get("eval_return") if metrics.rows else None
    sums: dict[str, torch.Tensor] = {}
    count = 0
    t_train = time.perf_counter()
    last_checkpoint = start
    for step in range(start + 1, tp.steps + 1):
        try:
            out = updater.update(rb.sample())
        except NonFiniteError as err:  # no checkpoint holds a non-finite value: the last is good
            bar.close()
            err.checkpoint = (ckpt_path, last_checkpoint)
            raise
        if "skipped" in out:
            out = {}
        else:
            count += 1
        for k, v in out.items():  # summed as tensors: no device sync per update
            if k.startswith("loss_") or k in ("q_data", "q_policy", "lmbd", "bc_loss"):
                sums[k] = sums[k] + v if k in sums else v
        if step % tp.log_every == 0:
            row = {"step": step, "kind": "train",
                   **{k: float(v) / count for k, v in sums.items()}}  # fmt: skip
            if updater.skipped:
                row["skipped_batches"] = updater.skipped
            log(row)
            sums, count = {}, 0
            bar.set_postfix(
                {k: f"{v:.3g}" for k, v in row.items() if k.startswith("loss_")}
                | ({"eval": f"{last_eval:.1f}"} if last_eval is not None else {})
            )
        if step % tp.eval_every == 0 or step == tp.steps:
            row = evaluate_now(step)
            last_eval = row["eval_return"]
            log(row)
        if step % tp.log_every == 0 or step % tp.eval_every == 0:
            metrics.write()
        if step % tp.checkpoint_every == 0 or step == tp.steps:
            save_checkpoint(ckpt_path, {
                "step": step, "config": resolved, "loss": loss.state_dict(),
                "updater": updater.state_dict(), "rng": rng_state(generator),
                "metrics": metrics.rows,
            })  # fmt: skip
            last_checkpoint = step
        bar.update(1)
        if halt and step == halt:
            bar.close()
            metrics.write()
            os._exit(75)  # a kill, as far as the run directory can tell
    bar.close()
    metrics.write()
    train_seconds = time.perf_counter() - t_train

    # final comparison with the factory PI, from the same states with the same noise
    actor, policy = physical_actor()
    is_synthetic = cfg.data.source == "synthetic"
    data = OmegaConf.to_container(cfg.data, resolve=True)
    pi_params = PIParams.from_dict(data["controller"], "data.controller") if is_synthetic else None
    pi_kwargs = {"pi_params": pi_params, "sample_period_s": meta["sample_period_s"],
                 "bounds": {e["name"]: (e["low"], e["high"])
                            for e in meta["schema"]["actions"]}}  # fmt: skip
    final: dict[str, Any] = {}
    traces: dict[str, Any] = {}
    curve_pi, trace_info = None, None
    if meta["mdp"]["action_kind"] == "increment":
        final["note"] = ("actions are increments: the PI (absolute setpoints) cannot run in "
                         "this env; no comparison with PI")  # fmt: skip
    else:
        final["pnn"], tr = compare_with_pi(
            lambda s: PNNEnv(model, pool, (low, high), batch_size=ep.final_episodes,
                             horizon=ep.horizon, mode=ep.mode, seed=s),
            policy, ep.horizon, pi_seed=ep.seed, env_seed=ep.seed, **pi_kwargs,
        )  # fmt: skip
        traces.update({f"pnn_{k}": v for k, v in tr.items()})
        # the learning curve's baseline: the PI on the curve's episodes
        curve_pi = pi_return(curve_env(), ep.horizon, pi_seed=ep.seed, **pi_kwargs)
        test = split_view(td, meta, ep.split)
        test = test[:: max(1, test.batch_size[0] // 2000)]
        final["pnn"]["disagreement_logged"] = logged_disagreement(
            lambda obs: PNNEnv(model, obs, (low, high), batch_size=len(obs), draw="in_order"),
            test["observation"].float(), test["action"].float(),
        )  # fmt: skip
        if is_synthetic and ep.plant:
            mill = MillParams.from_dict(data["mill"], "data.mill")
            final["plant"], tr = compare_with_pi(
                lambda s: MillEnv(ep.final_episodes, mill, coil_length=max(ep.horizon,
                                  data["coil_length"]), mdp=meta["mdp"]["name"], seed=s),
                policy, ep.horizon, pi_seed=ep.seed, env_seed=ep.seed, **pi_kwargs,
            )  # fmt: skip
            traces.update({f"plant_{k}": v for k, v in tr.items()})
        if not is_synthetic:
            final["pi"] = "the tool's generic factory PI (flatness.plant.pi defaults)"
    if traces:
        np.savez_compressed(run_dir / "eval_traces.npz",
                            **{k: v.numpy() for k, v in traces.items()})  # fmt: skip
        trace_info = trace_labels(split_view(td, meta, ep.split), meta, traces, ep.seed)
    save_policy(run_dir / "policy.pt", actor, settings.actor_kind, networks, obs_stats, low, high,
                {"algo": cfg.algo.name, "seed": cfg.seed, "steps": tp.steps,
                 "run_dir": str(run_dir), "mdp": meta["mdp"],
                 "dataset_hash": meta.get("content_hash"),
                 "limits": policy_limits(td, meta, cfg)},
                observation_names=meta["mdp"]["observation"])  # fmt: skip
    evals = [r for r in metrics.rows if r.get("kind") == "eval"]
    summary = {
        "algo": cfg.algo.name,
        "seed": cfg.seed,
        "steps": tp.steps,
        "skipped_batches": updater.skipped,
        "device": str(device),
        "seconds": {"total": time.perf_counter() - t_start, "training": train_seconds},
        "run_dir": str(run_dir),
        "dataset": str(path),
        "pnn": {"entry": str(model_info["entry"]), "fit": model_metrics["fit"],
                "one_step_rmse": model_metrics["quality"]["horizons"].get("1", {}).get("pnn")},
        "eval_curve": [{"step": r["step"], "return": r["eval_return"]} for r in evals],
        "final": final,
        "eval_setting": {"curve_episodes": ep.episodes, "final_episodes": ep.final_episodes,
                         "steps": ep.horizon, "mode": ep.mode, "split": ep.split,
                         "start": ep.start, "curve_pi_return": curve_pi},
        "traces": trace_info,
        "files": {name: str(run_dir / name) for name in
                  ("config.yaml", "metrics.csv", "policy.pt", "summary.json", "checkpoints",
                   "eval_traces.npz", "dataset.json", "validation_report.json")},
    }  # fmt: skip
    write_json_atomic(run_dir / "summary.json", summary)
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "close"):
        try:
            logger.experiment.close()
        except Exception:  # a logger that cannot close cleanly must not fail the run
            pass
    return summary


def trace_labels(test, meta: dict[str, Any], traces: dict[str, Any], env_seed: int
                 ) -> dict[str, Any]:  # fmt: skip
    """What the report needs to label the traced episode (index 0) in the mill's terms: the
    logged coil it starts from (``test``: the evaluation split), the sample period and the
    signals' tags, units and bounds."""
    info = {"file": "eval_traces.npz", "episode": 0,
            "pnn": {"start": trace_start(test, meta, traces["pnn_initial_observation"][0])},
            "sample_period_s": meta["sample_period_s"], "signals": trace_signals(meta)}  # fmt: skip
    if "plant_policy_flatness" in traces:
        info["plant"] = {"start": {"coil_id": None, "simulated": True, "env_seed": env_seed}}
    return info


def policy_limits(td, meta: dict[str, Any], cfg: DictConfig) -> dict[str, Any] | None:
    """The log's operating limits stored with the policy (absolute setpoints only)."""
    if meta["mdp"]["action_kind"] != "absolute":
        return None
    return operating_limits(td, meta, float(cfg.data.validation.flatness_limit))


def disagreement_reference(pnn: dict[str, Any]) -> float:
    """The disagreement the data itself shows: the larger 95th percentile of the PNN's
    disagreement at logged (observation, action) pairs and along the PI's rollouts."""
    return max(pnn["disagreement_logged"]["p95"], pnn["pi"].get("disagreement_p95", 0.0))


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The one-screen summary printed at the end."""
    lines = [f"flatness-train: {summary['algo']} seed {summary['seed']}, {summary['steps']} "
             f"updates in {summary['seconds']['total']:.0f} s on {summary['device']}"]  # fmt: skip
    curve, setting = summary["eval_curve"], summary.get("eval_setting") or {}
    if curve:
        size = (f", {setting['curve_episodes']} episodes × {setting['steps']} steps, the same "
                "starts each time" if setting else "")  # fmt: skip
        pi = setting.get("curve_pi_return")
        lines.append(
            f"  learning curve (return in the PNN{size}): {curve[0]['return']:.1f} at update "
            f"{curve[0]['step']} -> {curve[-1]['return']:.1f} at update {curve[-1]['step']}"
            + (f"; factory PI on these episodes {pi:.1f}" if pi is not None else "")
        )
    for where, label in (("pnn", "in the PNN model"), ("plant", "on the true plant (MillEnv)")):
        res = summary["final"].get(where)
        if not res:
            continue
        other = (f", not the curve's {setting['curve_episodes']}" if where == "pnn" and setting
                 and res["episodes"] != setting["curve_episodes"] else "")  # fmt: skip
        lines.append(
            f"  final comparison {label} ({res['episodes']} episodes × {res['steps']} steps"
            f"{other}): return {res['policy']['return']:.1f} vs factory PI "
            f"{res['pi']['return']:.1f}"
        )
        lines.append("    mean |flatness| per state  policy " + " ".join(
            f"{v:6.3f}" for v in res["policy"]["mean_abs"]) + "   PI " + " ".join(
            f"{v:6.3f}" for v in res["pi"]["mean_abs"]))  # fmt: skip
        lines.append("    change vs PI, mean / STD [%]     " + " ".join(
            f"{v:+6.1f}" for v in res["mean_abs_change_pct"]) + "   /  " + " ".join(
            f"{v:+6.1f}" for v in res["std_abs_change_pct"]))  # fmt: skip
        lines.append("    95 % interval of the mean change " + " ".join(
            f"[{a:+.1f},{b:+.1f}]" for a, b in res["ci95"]["mean_abs_change_pct"]))  # fmt: skip
        for phase, label in (("head", "head end (PI on presets)"), ("rest", "after")):
            if phase in res["phases"]:
                ph = res["phases"][phase]
                lines.append(f"    {label}, steps {ph['steps'][0]}-{ph['steps'][1]}: mean "
                             "change [%] " + " ".join(f"{v:+6.1f}" for v in
                                                      ph["mean_abs_change_pct"]))  # fmt: skip
    if "note" in summary["final"]:
        lines.append(f"  {summary['final']['note']}")
    pnn = summary["final"].get("pnn", {})
    if pnn.get("disagreement_logged") and "disagreement_mean" in pnn.get("policy", {}):
        ref, got = disagreement_reference(pnn), pnn["policy"]["disagreement_mean"]
        if got > ref:
            lines.append(
                f"  WARNING: the policy drives the PNN beyond the data: mean "
                f"disagreement {got:.3f} I > {ref:.3f} I (95th percentile at logged "
                "actions and along the PI's rollouts); trust its PNN scores less"
            )
    lines.append(f"  run dir {summary['run_dir']}: config.yaml, metrics.csv, policy.pt, "
                 "summary.json, eval_traces.npz, dataset.json, validation_report.json, "
                 "checkpoints/")  # fmt: skip
    return lines


def write_status(run_dir: Path, status: str, **extra: Any) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        overrides = list(HydraConfig.get().overrides.task)
    except ValueError:
        overrides = []
    write_json_atomic(run_dir / "status.json", {"status": status, "overrides": overrides,
                                                "time": time.time(), **extra})  # fmt: skip


def remove_fresh_run_dir(run_dir: Path) -> None:
    """Remove what Hydra put in a run directory it has just made (``.hydra/``, the job's
    log), and the directory itself if that leaves it empty; nothing else."""
    hydra_dir = run_dir / ".hydra"
    for f in list(hydra_dir.glob("*.yaml")) + list(run_dir.glob("*.log")):
        f.unlink(missing_ok=True)
    for d in (hydra_dir, run_dir):
        try:
            d.rmdir()  # only an empty directory goes
        except OSError:
            pass


class SweepStatus(Callback):
    """Hydra callback: at the end of a sweep, ``sweep_status.json`` lists every job's state."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep = Path(config.hydra.sweep.dir)
        jobs = []
        for status_file in sorted(sweep.glob("*/status.json")):
            entry = json.loads(status_file.read_text())
            jobs.append(
                {
                    "dir": str(status_file.parent),
                    "status": entry.get("status"),
                    "overrides": entry.get("overrides"),
                    "error": entry.get("error"),
                }
            )
        failed = [j for j in jobs if j["status"] != "complete"]
        write_json_atomic(sweep / "sweep_status.json",
                          {"jobs": jobs, "complete": len(jobs) - len(failed),
                           "failed": len(failed)})  # fmt: skip
        print(f"sweep {sweep}: {len(jobs) - len(failed)} of {len(jobs)} jobs complete")
        for j in failed:
            print(f"  FAILED {j['dir']} {' '.join(j['overrides'] or [])}: {j['error']}")


@hydra_command
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    if cfg.resume and not (run_dir / "config.yaml").is_file():
        # no run was ever started here (its config.yaml comes first, before any checkpoint):
        # Hydra has just made this directory; take it away again rather than leave a stray
        remove_fresh_run_dir(run_dir)
        print(f"flatness-train: config error: resume=true but {run_dir} holds no run to "
              "continue (no config.yaml, no checkpoints); point hydra.run.dir at the run "
              "directory, or start it afresh without resume=true", file=sys.stderr)  # fmt: skip
        if not multirun:
            sys.exit(2)
        return
    write_status(run_dir, "running")
    try:
        summary = train(cfg, run_dir)
    except (ConfigError, DataError) as err:
        kind = "config error" if isinstance(err, ConfigError) else "data error"
        write_status(run_dir, "failed", error=f"{kind}: {err}")
        print(f"flatness-train: {kind}: {err}", file=sys.stderr)
        if not multirun:
            sys.exit(2 if isinstance(err, ConfigError) else 3)
        return
    except NonFiniteError as err:
        path, step = getattr(err, "checkpoint", (None, 0))
        if step:
            where = f"the last good checkpoint, {path} (update {step}), is kept: resume=true "
            where += "continues from it"
        else:
            where = "no checkpoint was written before it"
        write_status(run_dir, "failed", error=f"numerical failure: {err}; {where}")
        print(f"flatness-train: numerical failure: {err}; {where}", file=sys.stderr)
        if not multirun:
            sys.exit(4)
        return
    except Exception as err:
        write_status(run_dir, "failed", error=f"{type(err).__name__}: {err}",
                     traceback=traceback.format_exc())  # fmt: skip
        if not multirun:
            raise
        print(f"flatness-train: job {run_dir} failed: {type(err).__name__}: {err}",
              file=sys.stderr)  # fmt: skip
        return
    write_status(run_dir, "complete")
    for line in summary_lines(summary):
        print(line)


register_configs()

if __name__ == "__main__":
    main()
