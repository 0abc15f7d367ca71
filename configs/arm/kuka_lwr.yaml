# A 7-DoF arm with the KUKA LWR 4+ kinematic structure (jlearn/worlds/models/kuka_lwr.xml): metres,
# every joint clipped to its MJCF range, tool site 0.10 m beyond the flange. For the pose
# experiment (experiment=reach_pose).
defaults:
  - reach_pose_schema
  - _self_

name: kuka_lwr
