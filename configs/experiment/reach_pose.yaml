# @package _global_
# Reaching 6-DoF poses with the 7-DoF arm (the chapter's KUKA claims, sections 3.1 and 4.1.2;
# jlearn/protocols/pose.py and docs/reach_pose.md). Every reach_pose.PoseConfig field is
# experiment.<field> (experiment.change_at=20 experiment.change=tool, experiment.singular=true,
# ...) with its default there; method.* and arm.* as for the planar arm; lwpr.* is the pose
# LWPR (6 inputs, 7 outputs). Noise levels in metres (position std; the rotation's std is
# sigma / rot_scale): sigma/6, sigma, 2 sigma with sigma = 0.004 m, 0.2 % of the diameter of
# the tool's workspace (about 2 m). Run: jlearn experiment=reach_pose arm=kuka_lwr
# A user's MJCF arm of hinge joints (6 or more): arm.name=PATH/TO/ARM.xml arm.tip_site=NAME;
# the fields left null (experiment.init_center, cluster_angles, tol, rot_scale,
# oracle_damping, and noise.levels) are derived from the arm, printed, and overridable
# (docs/reach_pose.md, "A user's arm").
defaults:
  - /experiment/reach_pose_schema@experiment
  - override /arm: kuka_lwr
  - override /lwpr: reach_pose_schema
  - _self_

sweep_name: pose

noise:
  levels: null  # derived from the arm: [0.0007, 0.004, 0.008] on kuka_lwr, x the workspace scale
  labels: [low, medium, high]

hydra:
  sweeper:
    params:
      method: lm,naive,integrated
