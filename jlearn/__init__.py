"""jlearn: online perception-action learning experiments in JAX.

Kernels (`lwpr`, `lm`, `gist`) are pure state transforms; worlds (`arm`,
`drive`) simulate; protocols (`reach`, `drive.scenario`) compose them; the
Hydra app (`app`) and `report` turn runs into tables and plots.
"""

__version__ = "0.1.0"
