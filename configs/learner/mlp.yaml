# The learnt model is an online MLP trained with optax (docs/learners.md), configured by the
# mlp node (mlp.hidden=[64,64], mlp.steps_per_sample=4, ...; defaults: the experiment's).
defaults:
  - reach_schema
  - _self_

name: mlp
