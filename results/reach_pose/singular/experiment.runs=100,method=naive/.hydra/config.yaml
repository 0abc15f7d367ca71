experiment:
  name: reach_pose
  runs: 100
  seed: 0
  first_run: 0
  precision: float64
  rot_scale: null
  tol: null
  tol_angle: 0.05
  max_moves: 100
  cutoff: 0.001
  n_init: 30
  init_center: null
  init_halfwidth: 0.1
  cluster_angles: null
  cluster_jitter: 0.25
  cluster_halfwidth: 0.1
  n_per_cluster: 15
  singular: true
  singular_angle: 0.1
  change_at: -1
  change: none
  change_value: 0.15
  oracle_iterations: 100
  oracle_damping: null
arm:
  name: kuka_lwr
  limits: null
  wrap: all
  tip_site: null
method:
  name: naive
  method: naive
  jacobian: hybrid
  damping: diag
  fd_h: 0.2
  lam0: 1.0
  w_cut: 0.2
  fd_lam_reset: false
  ascent_steps: 8
  bisect_steps: 8
learner:
  name: lwpr
lwpr:
  max_rfs: 128
  norm_in: 2.0
  norm_out: 1.0
  init_D: 400.0
  init_alpha: 50.0
  diag_only: true
  update_D: true
  meta: false
  meta_rate: 250.0
  penalty: 1.0e-06
  w_gen: 0.2
  w_prune: 1.0
  init_lambda: 0.999
  final_lambda: 0.99999
  tau_lambda: 0.9999
  init_S2: 1.0e-10
  add_threshold: 0.5
  kernel: gaussian
  max_proj: null
  prune_rule: wider
mlp:
  hidden:
  - 32
  - 32
  activation: tanh
  optimizer: adam
  learning_rate: 0.003
  steps_per_sample: 4
  window: 1024
  batch: 32
  ensemble: 2
  norm_in: 15.0
  norm_out: 1.0
  radius: 0.05
  seed: 0
noise:
  levels:
  - 0.004
  labels:
  - medium
report:
  enabled: true
  last_n: 100
  n_boot: 10000
  plots: true
jax:
  platforms: cpu
  cache_dir: /tmp/jlearn-bench-mmkog41k/cache-0-9
  preallocate: null
  x64: false
  cpu_fusion_emitters: null
sweep_name: pose_singular
out: /work/wt/fused/results/reach_pose/singular
progress: false
lanes: auto
kernel: fused
resume: true
lock_timeout: -1.0
