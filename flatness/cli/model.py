"""``flatness-model``: fit (or find) the evaluation model of a dataset and report it.

    flatness-model                                   # the embedded default dataset, the PNN
    flatness-model model.pnn.hidden_sizes=[128,128]  # another architecture
    flatness-model mdp=history model=offset_free     # the offset-free ensemble
    flatness-model data=historian data.path=FILE     # your mill's data

Builds or finds the dataset exactly as ``flatness-data`` does, then fits the model
(``model=pnn``: :mod:`flatness.models.pnn`; ``model=offset_free``:
:mod:`flatness.models.offset_free`) or finds it in ``<paths.cache_dir>/<model>/<hash>``, and
prints its quality on the test coils against the persistence and linear baselines
(:mod:`flatness.models.quality`), for the offset-free model with its identifiability table.
``flatness-train`` uses the same cached model.
"""

from __future__ import annotations

from omegaconf import DictConfig

from flatness.cli.common import hydra_command, user_errors
from flatness.cli.compose import evaluation_model_of
from flatness.models.dynamics import model_lines


@hydra_command
def main(cfg: DictConfig) -> None:
    with user_errors("flatness-model"):
        model, metrics, info = evaluation_model_of(cfg)  # model.* checked before any work
    for line in model_lines(model, metrics, info):
        print(line)


if __name__ == "__main__":
    main()
