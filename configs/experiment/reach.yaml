# The reaching protocol (reach-protocol.md, "Protocol of one run"); a job's runs are batched
# in one program (lanes: jlearn.runner.lanes).
# Every value is a reach.ReachConfig field with its default there (experiment.tol=0.1,
# experiment.precision=float32, ...), plus runs, seed and first_run.
defaults:
  - reach_schema
  - _self_
