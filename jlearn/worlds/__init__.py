"""Worlds: what is simulated and sensed, with no learner in it. `arm` (MJCF arms with MJX,
the packaged models in models/), `pose` (rotation vectors), `drive` (the driving world:
track, camera, car, teacher, operator, worlds drawn per seed), `gist` and `pca` (the
driving camera's descriptor and its frozen basis)."""
