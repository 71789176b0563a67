# hydra/launcher=aotorch_slurm: every job of a sweep as one Slurm job through submitit (.[launchers]), on a cluster
# whose nodes share this checkout, its Python environment and the runs/ folder. Set what your site needs here or on
# the command line (hydra.launcher.partition=gpu hydra.launcher.account=...). A job with sim.threads=null runs
# cpus_per_task torch threads.
#   python -m aotorch -m experiment=fig3 hydra/launcher=aotorch_slurm
#   python -m aotorch -m experiment=fig3 hydra/launcher=aotorch_slurm hydra.launcher.gpus_per_node=1 sim.device=cuda
defaults:
  - submitit_slurm

partition: null          # null: the cluster's default partition
account: null
timeout_min: 180         # per job; submitit signals the job signal_delay_s before the limit
cpus_per_task: 8
gpus_per_node: null      # 1 for sim.device=cuda
tasks_per_node: 1
nodes: 1
mem_gb: 16               # per job; 40 m runs need more (aotorch/memory.py estimates them before allocating)
array_parallelism: 64    # jobs of the array running at once
