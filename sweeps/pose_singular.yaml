# Pose study (c), near-singular desired poses: every target has joint 6 in +-0.1 rad (the axes
# of joints 5 and 7 near parallel, Fig. 6); lm, naive, integrated beside the DLS oracle with
# the true Jacobian (recorded in every job). Medium noise x 10 runs, 4 clusters x 15 targets.
# Run: jlearn -cn pose_singular
defaults:
  - config
  - override experiment: reach_pose
  - _self_

sweep_name: pose_singular
experiment:
  runs: 10
  n_per_cluster: 15
  singular: true
noise:
  levels: [0.004]
  labels: [medium]
