# LWPR beside the online MLP in the reaching experiment (issue 23): methods naive and
# integrated x learners lwpr and mlp, each job 3 noise levels x 100 runs, paired on the same
# keys (run i's key is the same in every job). Run: jlearn -cn learners_reach
defaults:
  - config
  - _self_

sweep_name: learners_reach
experiment:
  runs: 100

hydra:
  sweeper:
    params:
      method: naive,integrated
      learner: lwpr,mlp
