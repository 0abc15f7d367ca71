experiment:
  name: drive
  seeds: 2
  seed: 0
  first_seed: 0
  layout: chapter
  px_per_m: 200.0
  texture_seed: 0
  car:
    wheelbase: 0.25
    speed: 0.6
    max_steer_deg: 30.0
    dt: 0.03333333333333333
  camera:
    height: 0.2
    pitch_deg: 20.0
    hfov_deg: 90.0
    size: 128
    supersample: 1
    sky: 190.0
    forward: 0.1
  teacher:
    lookahead: 0.5
    lag_s: 0.15
    noise_std: 0.05
    noise_tau_s: 0.5
    wheelbase: 0.25
    max_steer_deg: 30.0
    dt: 0.03333333333333333
  gist:
    image_size: 128
    n_scales: 4
    n_orientations: 8
    n_blocks: 8
    pad: 32
    fc_prefilter: 4.0
    channel_sigma: 12.0
    a: 0.35
    f0: 0.3
    scale_ratio: 1.85
    b: null
    prefilter_pad: 5
    normalize: true
    filter_chunk: 1
    vmap_sequential: false
    sample_steps:
    - 2
    - 2
    - 4
    - 4
  operator:
    takeover_frac: 0.6
    correction_s: 3.0
    w_cut: 0.1
    conf_max: 0.5
  pca_dim: 32
  pca_laps: 1.0
  w_ref: 0.02
  world:
    world: chapter
    max_grid: 6
    tiles:
    - 8
    - 36
    corners:
    - 4
    - 12
    straight_tiles:
    - 0
    - 4
    directions:
    - cw
    - ccw
    lane_width:
    - 0.4
    - 0.6
    tile_size: 1.0
    min_turn_radius: 0.43301270189221935
    looks:
    - indoor
    - outdoor
    - asphalt
    markers:
    - a
    - b
    - none
    level_jitter: 15.0
    noise_scale:
    - 0.7
    - 1.4
    marker_spacing:
    - 0.2
    - 0.5
    px_per_m: 200.0
    margin: 2.0
    gain:
    - 0.8
    - 1.2
    offset:
    - -20.0
    - 20.0
    gamma:
    - 0.8
    - 1.25
    d_height:
    - -0.02
    - 0.02
    d_pitch_deg:
    - -2.0
    - 2.0
    teacher_noise_std:
    - 0.03
    - 0.08
    start_s:
    - 0.0
    - 0.2
    start_lateral_std: 0.02
    start_yaw_std: 0.03
    max_corners: 32
    max_tries: 2000
  pred_cutoff: 0.001
  phases:
  - name: cw
    laps: 5.0
    direction: cw
    demo_corners: 6
    learn: true
    layout: null
    look: indoor
    markers: a
    place: auto
  - name: ccw
    laps: 4.0
    direction: ccw
    demo_corners: 3
    learn: true
    layout: null
    look: indoor
    markers: a
    place: auto
  - name: markers
    laps: 2.0
    direction: ccw
    demo_corners: 0
    learn: false
    layout: null
    look: indoor
    markers: b
    place: auto
  - name: road
    laps: 2.0
    direction: cw
    demo_corners: 0
    learn: false
    layout: notch
    look: indoor
    markers: a
    place: auto
  - name: recheck_cw
    laps: 1.0
    direction: cw
    demo_corners: 0
    learn: false
    layout: null
    look: indoor
    markers: a
    place: start
  - name: recheck_ccw
    laps: 1.0
    direction: ccw
    demo_corners: 0
    learn: false
    layout: null
    look: indoor
    markers: a
    place: auto
  laps_scale: 1.0
  start_s: 0.0
  jitter_s: 0.2
  jitter_lat: 0.02
  jitter_yaw: 0.03
  chunk: 150
arm:
  name: planar3
  limits: null
  wrap: all
  tip_site: null
method:
  name: integrated
  method: integrated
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
  max_rfs: 200
  norm_in: 1.0
  norm_out: 1.0
  init_D: 25.0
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
  max_proj: 8
  prune_rule: wider
mlp:
  hidden:
  - 64
  - 64
  activation: tanh
  optimizer: adam
  learning_rate: 0.003
  steps_per_sample: 4
  window: 1024
  batch: 32
  ensemble: 4
  norm_in: 1.0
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
sweep_name: scenario
out: outputs/drive/scenario
progress: false
lanes: auto
kernel: fused
resume: true
lock_timeout: -1.0
