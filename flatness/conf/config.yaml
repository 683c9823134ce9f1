# Root config of the flatness command-line tools. Groups mirror flatness/ modules.
defaults:
  - root_schema
  - stand: paper      # flatness/conf/stand/<name>.yaml: the stand's signals and who owns them
  - data: synthetic
  - mdp: paper
  - model: pnn
  - algo: sql
  # the behaviour clone of the logged controller (a mill's own data: its baseline in the
  # learned model, beside the logged behaviour; eval.clone_steps updates)
  - algo@clone: bc
  - eval: default
  - logger: csv
  - _self_
  - experiment: null   # flatness/conf/experiment/<name>.yaml, e.g. experiment=paper_fig3b (a name not there: an error)
  # an experiment's settings for one data source: flatness/conf/experiment_data/<experiment>_<data>.yaml
  - optional experiment_data: ${experiment}_${data}

# Seeds training and evaluation. The dataset (data.seed) and the evaluation model
# (model.pnn.seed) have their own, so that a sweep over seeds shares one of each.
seed: 0
device: auto       # auto (cuda if available), cpu, cuda, cuda:<i>
resume: false      # continue the run in hydra.run.dir from its last checkpoint
report: true       # a run's report/report.md and figures at its end (a sweep: flatness-report)
train:
  steps: 30000           # gradient updates
  eval_every: 1000       # PNNEnv evaluation (the reward curve)
  checkpoint_every: 5000
  log_every: 100
  in_memory: true
# bounds.<signal>=[low,high] overrides a range of the stand's description by the signal's
# name, e.g. bounds.rolling_force_kN=[7000,7600] (or stand.actuators.rolling_force_kN.low=7000)
bounds: {}
paths:
  cache_dir: outputs/cache   # datasets and fitted models, keyed by the configs that make them

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  job_logging:
    loggers:
      matplotlib:   # its font cache's INFO lines say nothing about the run
        level: WARNING
  callbacks:
    sweep_status:
      _target_: flatness.cli.train.SweepStatus
