"""Experiments as pure protocols: one run as init / step / done / result, no I/O and no
batching choice (those are jlearn.runner's). `reach` is the reaching protocol's movement
state machine; `planar` and `pose` are its tasks."""
