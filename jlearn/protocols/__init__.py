"""Experiments as protocols: one run's procedure, composed of learners, control and worlds.

`reach` is the reaching protocol's movement state machine, one run as init / step / done /
result, with no I/O and no batching choice (those are jlearn.runner's); `planar` and `pose`
are its tasks (docs/protocol.md). `drive` is the driving scenario (drive-design.md), which
still batches its seeds itself."""
