"""The planar reaching experiment (docs/reach-protocol.md): learning inverse kinematics by
exploration, sections 3.1 and 4.1 of the chapter.

`ReachConfig` is the planar task (jlearn.protocols.planar) of the reaching protocol
(jlearn.protocols.reach); `run` and `run_batch` run it through jlearn.runner. A run is a
pure function of (static ReachConfig, PRNG key, noise sigma), computed in
`ReachConfig.precision` (float64 by default) whatever the caller's x64 flag.
"""

from __future__ import annotations

from collections.abc import Callable

from jlearn import runner
from jlearn.protocols.planar import (LEARNERS, ReachConfig, ReachResult, experiment_lwpr,
                                     experiment_mlp, make_targets)
from jlearn.protocols.reach import DAMPINGS, JACOBIANS, METHODS, PRECISIONS, SHARED, Reach

__all__ = ["DAMPINGS", "JACOBIANS", "LEARNERS", "METHODS", "PRECISIONS", "SHARED",
           "ReachConfig", "ReachResult", "experiment_lwpr", "experiment_mlp", "make_targets",
           "run", "run_batch"]


def run(cfg: ReachConfig, key, sigma, fused: bool = True) -> ReachResult:
    """One run: per-target arrays in visiting order (jlearn.runner.run)."""
    return runner.run(Reach(cfg), key, sigma, fused)


def run_batch(cfg: ReachConfig, keys, sigmas, progress: Callable[[int, int], None] | None = None,
              shard="auto", devices=None, chunk: int = runner.CHUNK_MOVES,
              lanes: str = "auto", fused: bool = True) -> ReachResult:
    """Runs for every (sigma, key), leading axes (S, R), on the host (jlearn.runner.run_batch)."""
    return runner.run_batch(Reach(cfg), keys, sigmas, progress, shard, devices, chunk, lanes,
                            fused)
