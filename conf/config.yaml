# Root config of the flatness command-line tools. Groups mirror flatness/ modules.
defaults:
  - root_schema
  - data: synthetic
  - mdp: paper
  - model: pnn
  - algo: sql
  - _self_

seed: 0
# bounds.<signal>=[low,high] overrides a Table 1 range of flatness/schema.py, e.g.
#   bounds.rolling_force_kN=[7000,7600]   (null: Table 1)
paths:
  cache_dir: outputs/cache   # datasets and fitted models, keyed by the configs that make them

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
