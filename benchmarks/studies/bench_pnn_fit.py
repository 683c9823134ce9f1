"""Is the PNN's early stop a fit or a bug? Its validation NLL per epoch beside what the data
allows, in the same units (the standardised one-step change of each observation, the
constant of the Gaussian included).

    python -m benchmarks.studies.bench_pnn_fit [--coils 100] [--epochs 30] [--mdp paper]

The dataset is the embedded mill (``--coils`` coils, ``mdp=--mdp``), built in a temporary
cache. Three references on the val coils, each a Gaussian with one variance per signal:
``N(0, 1)`` (the change's own train mean and STD: nothing learned), the least-squares linear
predictor of the change from the PNN's inputs (fitted on the train coils) and the PNN of
``flatness/conf/model/pnn.yaml`` fitted with ``--epochs`` epochs and no early stopping. The share of
the change's variance each one explains is ``1 - exp(2 (NLL - NLL_N(0,1)))``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tempfile

import torch

from flatness.cli.compose import build_and_load, compose_config
from flatness.cli.config import model_settings_of
from flatness.data.replay import split_view
from flatness.models.dynamics import fit_on_dataset
from flatness.models.pnn import _normalized, arrays


def gaussian_nll_of(residual: torch.Tensor, var: torch.Tensor) -> float:
    """Mean NLL of ``residual`` under ``N(0, var)`` per signal, the constant included."""
    return float((0.5 * (residual**2 / var + var.log() + math.log(2 * math.pi))).mean())


def explained(nll: float, reference: float) -> float:
    return 1.0 - math.exp(2.0 * (nll - reference))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coils", type=int, default=100)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--mdp", default="paper")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose_config(f"data.num_coils={args.coils}", f"mdp={args.mdp}", cache_dir=tmp)
        _, td, meta = build_and_load(cfg)
    params = dataclasses.replace(
        model_settings_of(cfg).pnn, max_epochs=args.epochs, patience=args.epochs
    )
    records: list[dict] = []
    model, log = fit_on_dataset(td, meta, params, progress=records.append)
    train = _normalized(model, arrays(split_view(td, meta, "train")))
    val = _normalized(model, arrays(split_view(td, meta, "val")))
    (x, y), (xv, yv) = train, val
    # nothing learned: the change's train mean and STD (the standardisation itself)
    ref = gaussian_nll_of(yv, torch.ones(yv.shape[1]))
    # linear least squares of the change on the PNN's inputs, its train residual variance
    ones = lambda a: torch.cat((a, torch.ones(len(a), 1)), 1)  # noqa: E731
    coef = torch.linalg.lstsq(ones(x).double(), y.double()).solution.float()
    var = (y - ones(x) @ coef).var(0)
    linear = gaussian_nll_of(yv - ones(xv) @ coef, var)
    print(
        f"mdp={args.mdp}, {log['train_transitions']:,} train / {log['val_transitions']:,} val "
        f"transitions, {params.ensemble_size} members {params.hidden_sizes}"
    )
    print(f"  N(0, 1) (nothing learned)     val NLL {ref:.4f}   explains   0.0 %")
    print(
        f"  linear least squares          val NLL {linear:.4f}   explains "
        f"{100 * explained(linear, ref):5.1f} %"
    )
    for r in records:
        best = min(r["val_nll"])
        mean = sum(r["val_nll"]) / len(r["val_nll"])
        print(
            f"  PNN epoch {r['epoch']:3d}  train loss {r['train_loss']:.4f}  val NLL best "
            f"{best:.4f} mean {mean:.4f}   explains {100 * explained(best, ref):5.1f} %"
        )


if __name__ == "__main__":
    main()
