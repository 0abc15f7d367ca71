# Wider kernels (init_D 200): the protocol finds them worse.
defaults:
  - reach
  - _self_
init_D: 200.0
