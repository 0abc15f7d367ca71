# Pose study (a), precision over time (the chapter's KUKA claim, section 4.1.2): lm, naive,
# integrated reaching 6-DoF poses with the 7-DoF arm, 3 noise levels x 10 runs per job,
# 4 clusters x 15 targets. Run: jlearn -cn pose_precision
# (experiment.runs=100: the 100-run study; docs/reach_pose.md)
defaults:
  - config
  - override experiment: reach_pose
  - _self_

sweep_name: pose_precision
experiment:
  runs: 10
  n_per_cluster: 15
