# Local processes, one job per core (joblib tuned for jlearn: each job is one compiled program).
defaults:
  - joblib
  - _self_
n_jobs: 2
