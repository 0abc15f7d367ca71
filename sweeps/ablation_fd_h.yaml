# Ablation over the finite-difference step (rad; default 0.2). Run: jlearn -cn ablation_fd_h
defaults:
  - config
  - _self_

sweep_name: ablation_fd_h

hydra:
  sweeper:
    params:
      method: lm,naive,integrated
      method.fd_h: 0.05,0.1,0.2,0.4
