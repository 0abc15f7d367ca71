# 1000 runs per (method, noise level), meant for a GPU (JAX picks the platform).
# Run: jlearn -cn seeds_1000   (add hydra/launcher=slurm_gpu for a Slurm cluster)
defaults:
  - config
  - _self_

sweep_name: seeds_1000
experiment:
  runs: 1000
jax:
  platforms: null

hydra:
  sweeper:
    params:
      method: lm,naive,integrated,integrated_once,integrated_model
