# A Slurm cluster with Hydra's submitit launcher: one job per run.
#   flatness-train -m experiment=paper_fig3b hydra/launcher=slurm hydra.launcher.partition=cpu
# Set partition / account / qos for your cluster (hydra.launcher.<key>=...; see
# hydra-submitit-launcher's SlurmQueueConf). On one machine, hydra/launcher=submitit_local
# runs the same jobs as local processes.
defaults:
  - submitit_slurm

timeout_min: 120
cpus_per_task: 2
mem_gb: 8
nodes: 1
tasks_per_node: 1
partition: null
array_parallelism: 64
