"""Arrays of small reaching runs through the public entry points, for comparing two versions.

`python tests/protocol_golden.py OUT.npz [planar|pose|all]` runs every method and Jacobian
variant of the planar and the pose task on tiny configs, one run (`run`) and batches
(`run_batch`, lanes "loop" and "vmap"; for the pose task only BATCHED_POSE, its programs
take minutes to compile), and saves every result array under
"<task>/<variant>/<entry>/<field>". Run once with each version's PYTHONPATH; `compare(a, b)`
lists the arrays that differ bit for bit. tests/data/protocol_golden.npz holds the planar
arrays that tests/test_protocol.py checks the protocol against.
"""

from __future__ import annotations

import sys

import jax
import numpy as np

VARIANTS = (("lm", "hybrid"), ("naive", "hybrid"), ("integrated", "hybrid"),
            ("integrated", "hybrid_once"), ("integrated", "model"), ("integrated", "broyden"),
            ("integrated", "true"))
PLANAR = dict(n_per_cluster=2, max_moves=30, lwpr=dict(max_rfs=32))
POSE = dict(cluster_angles=(-35.0, 35.0), n_per_cluster=2, max_moves=25, n_init=10,
            oracle_iterations=20, lwpr=dict(max_rfs=32))
SIGMAS = {"planar": (0.005, 0.06), "pose": (0.002, 0.008)}
BATCHED_POSE = ("lm-hybrid", "naive-hybrid", "integrated-hybrid")  # the pose configs also batched


def _configs(task):
    if task == "planar":
        from jlearn import reach

        yield from ((f"{m}-{j}", reach.ReachConfig(method=m, jacobian=j, **PLANAR))
                    for m, j in VARIANTS)
        yield "mlp-naive", reach.ReachConfig(method="naive", learner="mlp", n_per_cluster=1,
                                             max_moves=20)
        return
    from jlearn import reach_pose

    yield from ((f"{m}-{j}", reach_pose.PoseConfig(method=m, jacobian=j, **POSE))
                for m, j in VARIANTS)
    yield "naive-tool", reach_pose.PoseConfig(method="naive", change_at=2, change="tool",
                                              change_value=0.2, **POSE)
    yield "lm-singular", reach_pose.PoseConfig(method="lm", singular=True, **POSE)


def arrays(task: str) -> dict:
    """{name: array} of every config of `task` and every entry point."""
    if task == "planar":
        from jlearn import reach as mod
    else:
        from jlearn import reach_pose as mod
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    out = {}
    for name, cfg in _configs(task):
        entries = {"run": lambda: mod.run(cfg, keys[0], SIGMAS[task][1])}
        for lanes in ("loop", "vmap") if task == "planar" or name in BATCHED_POSE else ():
            entries[lanes] = (lambda lanes=lanes: mod.run_batch(cfg, keys, SIGMAS[task],
                                                                lanes=lanes))
        for entry, f in entries.items():
            r = f()
            for field, v in r._asdict().items():
                out[f"{task}/{name}/{entry}/{field}"] = np.asarray(v)
            print(task, name, entry, "mean moves", float(np.mean(r.moves)), flush=True)
    return out


def compare(a: dict, b: dict) -> list[str]:
    """Names whose arrays are missing from one side or differ bit for bit."""
    bad = sorted(set(a) ^ set(b))
    for k in sorted(set(a) & set(b)):
        x, y = np.asarray(a[k]), np.asarray(b[k])
        if x.shape != y.shape or x.dtype != y.dtype or x.tobytes() != y.tobytes():
            bad.append(k)
    return bad


if __name__ == "__main__":
    which = sys.argv[2] if len(sys.argv) > 2 else "all"
    tasks = ("planar", "pose") if which == "all" else (which,)
    got = {}
    for t in tasks:
        got.update(arrays(t))
    np.savez_compressed(sys.argv[1], **got)
