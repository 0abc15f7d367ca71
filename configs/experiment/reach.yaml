# The reaching protocol (reach-protocol.md, "Protocol of one run"); runs are vmapped.
defaults:
  - reach_schema
  - _self_

name: reach
tol: 0.15
max_moves: 100
n_init: 15
init_center: [0.3, 0.9, 0.9]
init_halfwidth: 0.15
cluster_angles: [100.0, 190.0, 280.0, 10.0]
cluster_radius: [4.0, 6.0]
cluster_jitter: 10.0
disc_radius: 0.6
n_per_cluster: 50
runs: 10
seed: 0
first_run: 0
