# Ablation over the reaching tolerance (dm; default 0.15). Run: jlearn -cn ablation_tol
defaults:
  - config
  - _self_

sweep_name: ablation_tol

hydra:
  sweeper:
    params:
      method: naive,integrated
      experiment.tol: 0.05,0.1,0.15,0.3
