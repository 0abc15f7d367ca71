# Pose study (b), self-recalibration: at target 40 (of 80) the tool grows from 0.10 m to
# 0.15 m beyond the flange (experiment.change=tool; link4 etc. for a link length). lm, naive,
# integrated, medium noise x 10 runs. Run: jlearn -cn pose_recalibration
defaults:
  - config
  - override experiment: reach_pose
  - _self_

sweep_name: pose_recalibration
experiment:
  runs: 10
  n_per_cluster: 20
  change_at: 40
  change: tool
  change_value: 0.15
noise:
  levels: [0.004]
  labels: [medium]
