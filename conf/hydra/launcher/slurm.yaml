# A sweep (-m) as one SLURM job array through submitit: pip install -e ".[slurm]".
# Composes only when hydra-submitit-launcher is installed (it provides submitit_slurm).
# One job per sweep row and seed, one GPU each; for DDP inside a job set
# hydra.launcher.tasks_per_node=N hydra.launcher.gpus_per_node=N trainer=ddp trainer.devices=N.
defaults:
  - submitit_slurm

submitit_folder: ${hydra.sweep.dir}/.submitit/%j
name: ${task_name}
timeout_min: 1440
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 64
partition: null
account: null
array_parallelism: 32
max_num_timeout: 0
