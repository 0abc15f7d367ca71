# Ablation over LWPR's initial distance metric (normalised units; default 400).
# Run: jlearn -cn ablation_init_D
defaults:
  - config
  - _self_

sweep_name: ablation_init_D

hydra:
  sweeper:
    params:
      method: naive,integrated
      lwpr.init_D: 200,400,800
