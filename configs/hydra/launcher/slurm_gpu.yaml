# A Slurm cluster, one GPU per job (e.g. sweeps/seeds_1000.yaml): submitit_slurm tuned for jlearn.
# Use with jax.platforms=null so that JAX picks the GPU.
defaults:
  - submitit_slurm
  - _self_
timeout_min: 120
nodes: 1
tasks_per_node: 1
cpus_per_task: 8
gpus_per_node: 1
mem_gb: 32
setup:
  - export XLA_PYTHON_CLIENT_PREALLOCATE=false
