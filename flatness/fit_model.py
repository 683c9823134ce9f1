"""``flatness-model``: fit (or find) the PNN evaluation model of a dataset and report it.

    flatness-model                                   # the embedded default dataset
    flatness-model model.pnn.hidden_sizes=[128,128]  # another architecture
    flatness-model data=historian data.path=FILE     # your mill's data

Builds or finds the dataset exactly as ``flatness-data`` does, then fits the PNN ensemble
(:mod:`flatness.models.pnn`) or finds it in ``<paths.cache_dir>/pnn/<hash>``, and prints
its quality on the test coils against the persistence and linear baselines
(:mod:`flatness.models.quality`). ``flatness-train`` uses the same cached model.
"""

from __future__ import annotations

import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from flatness.config import hydra_command, register_configs
from flatness.make_dataset import build, user_errors
from flatness.models.cache import QualitySettings, load_or_fit
from flatness.models.pnn import PNNEnsemble, PNNParams
from flatness.models.quality import quality_lines


def model_settings(cfg: DictConfig) -> tuple[PNNParams, QualitySettings]:
    """``cfg.model`` checked: the PNN parameters and the quality settings."""
    model = OmegaConf.to_container(cfg.model, resolve=True)
    params = PNNParams.from_dict(model.get("pnn"), "model.pnn")
    quality = QualitySettings.from_dict(model.get("quality"), "model.quality")
    return params, quality


def evaluation_model(
    cfg: DictConfig,
    verbose: bool = True,
    dataset: tuple[Path, dict[str, Any]] | None = None,
) -> tuple[PNNEnsemble, dict[str, Any], dict[str, Any]]:
    """Dataset and fitted PNN for ``cfg`` (built or found); returns (model, metrics, info).

    ``dataset``: ``(path, meta)`` as :func:`~flatness.make_dataset.build` returned them for
    ``cfg``, when the caller has built it already.
    """
    params, quality = model_settings(cfg)  # checked before any work
    path, meta, _ = build(cfg) if dataset is None else (*dataset, True)
    bar = tqdm(total=params.max_epochs, desc="fitting PNN", unit="epoch", file=sys.stderr,
               disable=not verbose)  # fmt: skip

    def progress(record: dict[str, Any]) -> None:
        bar.update(1)
        bar.set_postfix(val_nll=f"{min(record['val_nll']):.3f}")

    try:
        model, metrics, entry, cached = load_or_fit(path, params, quality, cfg.paths.cache_dir,
                                                    progress)  # fmt: skip
    finally:
        bar.close()
    return model, metrics, {"dataset": path, "meta": meta, "entry": entry, "cached": cached,
                            "params": asdict(params)}  # fmt: skip


@hydra_command
def main(cfg: DictConfig) -> None:
    with user_errors("flatness-model"):
        model, metrics, info = evaluation_model(cfg)
    fit = metrics["fit"]
    state = "cached" if info["cached"] else "fitted"
    print(f"PNN ({state}) {info['entry']}")
    print(f"  dataset {info['dataset']}")
    print(f"  {model.params.ensemble_size} members, elites {fit['elites']}, "
          f"{fit['epochs']} epochs in {fit['seconds']:.1f} s on {fit['train_transitions']} "
          f"train transitions")  # fmt: skip
    print("quality on the test coils (physical units; NLL per value):")
    for line in quality_lines(metrics["quality"]):
        print(line)


register_configs()

if __name__ == "__main__":
    main()
