# The learnt model is LWPR (the chapter's), configured by the lwpr group (lwpr.init_D=800, ...).
defaults:
  - reach_schema
  - _self_

name: lwpr
