experiment:
  name: reach
  runs: 100
  seed: 0
  first_run: 0
  precision: float64
  tol: 0.15
  max_moves: 100
  cutoff: 0.001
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
arm:
  name: planar3
  limits: null
  wrap: first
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
  norm_in: 15.0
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
  - 0.005
  - 0.03
  - 0.06
  labels:
  - low
  - medium
  - high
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
  cpu_fusion_emitters: null
sweep_name: ablation_wrap
out: results/reach/ablation_wrap
progress: false
lanes: auto
kernel: fused
resume: true
lock_timeout: -1.0
