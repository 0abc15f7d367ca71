experiment:
  name: reach
  tol: 0.15
  max_moves: 100
  n_init: 15
  init_center:
  - 0.3
  - 0.9
  - 0.9
  init_halfwidth: 0.15
  cluster_angles:
  - 100.0
  - 190.0
  - 280.0
  - 10.0
  cluster_radius:
  - 4.0
  - 6.0
  cluster_jitter: 10.0
  disc_radius: 0.6
  n_per_cluster: 50
  runs: 100
  seed: 0
  first_run: 0
arm:
  name: planar3
  limits: null
method:
  name: integrated_model
  method: integrated
  jacobian: model
  damping: diag
  lam0: 1.0
  fd_h: 0.2
  w_cut: 0.2
  fd_lam_reset: false
  ascent_steps: 8
  bisect_steps: 8
noise:
  levels:
  - 0.005
  - 0.03
  - 0.06
  labels:
  - low
  - medium
  - high
lwpr:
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
report:
  enabled: true
  last_n: 100
  n_boot: 10000
  plots: true
jax:
  platforms: cpu
  cache_dir: ~/.cache/jlearn/jax
  preallocate: null
  x64: false
sweep_name: seeds_100
progress: false
resume: true
