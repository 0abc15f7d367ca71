# The chapter's reaching sweep (what `jlearn` with no arguments runs):
# 5 methods x 3 noise levels x 10 runs. Run: jlearn -cn paper_reach
defaults:
  - config
  - _self_

sweep_name: paper

hydra:
  sweeper:
    params:
      method: lm,naive,integrated,integrated_once,integrated_model
