"""Learners: what learns online, behind one interface (docs/learners.md).

`lwpr` (LWPR: the rule, its engine, the fused kernels, save / load), `mlp` (an online MLP
ensemble), `learner` (the interface every protocol calls, dispatching on the config's
type), `pytrees` (the learners' state registration) and `datasets` (the LWPR demos' data).
Learners know nothing of worlds, protocols or the runner."""
