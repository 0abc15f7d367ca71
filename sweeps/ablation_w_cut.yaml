# Ablation over w_cut, the activation that counts as "the model predicts here" (default 0.2).
# Run: jlearn -cn ablation_w_cut
defaults:
  - config
  - _self_

sweep_name: ablation_w_cut

hydra:
  sweeper:
    params:
      method: naive,integrated
      method.w_cut: 0.1,0.2,0.4
