# LWPR for inverse kinematics (reach-protocol.md, "LWPR settings for this experiment").
init_D: 400.0
init_alpha: 50.0
w_gen: 0.2
norm_in: 15.0
norm_out: 1.0
diag_only: true
meta: false
update_D: true
max_rfs: 128
cutoff: 0.001
