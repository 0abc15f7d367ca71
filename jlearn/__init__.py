"""jlearn: online perception-action learning experiments in JAX.

The package is its layers (docs/ has their picture): `codegen` (the code generation of the
fused kernels), `learners` (LWPR, the MLP, the learner interface), `worlds` (arms, the
driving world, Gist, PCA), `control` (Levenberg-Marquardt, the IK oracle), `protocols`
(the reaching protocol and its tasks, the driving scenario), `runner` (how runs advance:
lanes, kept programs), the experiments `reach` and `reach_pose` (a task joined to the
runner), and the outside (`app`, `report`, `results`).

The kernels and worlds a user reuses are names of this package, whichever layer holds
them: `from jlearn import lwpr` (or `jlearn.lwpr`) is jlearn.learners.lwpr, and so on for
every name in PUBLIC. A module inside one is imported from where it lives (`from
jlearn.learners.lwpr import fused`), as jlearn's own modules import every module.
"""

import importlib

__version__ = "0.1.0"

# A public name -> the module it is (imported on first use: `import jlearn` imports no JAX).
PUBLIC = {
    "lwpr": "jlearn.learners.lwpr",
    "learner": "jlearn.learners.learner",
    "mlp": "jlearn.learners.mlp",
    "lm": "jlearn.control.lm",
    "arm": "jlearn.worlds.arm",
    "gist": "jlearn.worlds.gist",
    "pca": "jlearn.worlds.pca",
}


def __getattr__(name: str):
    if name in PUBLIC:
        module = importlib.import_module(PUBLIC[name])
        globals()[name] = module
        return module
    raise AttributeError(f"module 'jlearn' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(PUBLIC))
