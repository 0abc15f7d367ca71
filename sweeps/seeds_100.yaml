# The 100-run sweep: 5 methods x 3 noise levels x 100 runs (CPU; fixes the sign of
# the naive/integrated difference that 10 runs leave open). Run: jlearn -cn seeds_100
defaults:
  - config
  - _self_

sweep_name: seeds_100
experiment:
  runs: 100

hydra:
  sweeper:
    params:
      method: lm,naive,integrated,integrated_once,integrated_model
