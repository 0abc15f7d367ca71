# Narrower kernels (init_D 800): the protocol finds them worse.
defaults:
  - reach
  - _self_
init_D: 800.0
