"""``flatness-data``: build a dataset (Hydra entry point).

    flatness-data                                   # embedded default: the simulated mill
    flatness-data data.num_coils=20 data.seed=3     # smaller, another seed
    flatness-data data=historian data.path=FILE     # a mill's CSV / Parquet export

The dataset lands in ``<paths.cache_dir>/dataset/<hash>`` (:mod:`flatness.data.build`); a
second run with the same inputs finds it and prints the summary and the validation report
of when it was built. The run directory gets ``validation_report.json`` and
``dataset.json``.
"""

from __future__ import annotations

from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from flatness.cli.common import hydra_command, user_errors
from flatness.cli.config import dataset_request_of
from flatness.data.build import dataset_for_run, dataset_lines
from flatness.data.validate import report_lines


@hydra_command
def main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    with user_errors("flatness-data"):
        path, meta, cached = dataset_for_run(dataset_request_of(cfg), cfg.paths.cache_dir, run_dir)
    for line in report_lines(meta["validation"], cached=cached) + dataset_lines(meta, path, cached):
        print(line)


if __name__ == "__main__":
    main()
