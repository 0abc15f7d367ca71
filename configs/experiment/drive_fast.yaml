# @package _global_
# The driving scenario's documented fast variant: PCA to 32 dimensions.
# Run: jlearn experiment=drive_fast
defaults:
  - drive
  - _self_

experiment:
  pca_dim: 32
sweep_name: fast
