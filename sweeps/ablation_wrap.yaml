# Ablation over joint wrapping: every joint continuous (all, the default) or joint 1 only
# (first, the earlier protocol), naive and integrated, 100 runs per cell.
# Run: jlearn -cn ablation_wrap
defaults:
  - config
  - _self_

sweep_name: ablation_wrap
experiment:
  runs: 100

hydra:
  sweeper:
    params:
      method: naive,integrated
      arm.wrap: first,all
