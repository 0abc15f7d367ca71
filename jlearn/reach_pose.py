"""Reaching 6-DoF poses with a 7-DoF arm (or a user's MJCF arm): the chapter's KUKA claims
as experiments (docs/reach_pose.md).

`PoseConfig` is the pose task (jlearn.protocols.pose) of the reaching protocol
(jlearn.protocols.reach); `run` and `run_batch` run it through jlearn.runner.
"""

from __future__ import annotations

from collections.abc import Callable

from jlearn import runner
from jlearn.protocols.pose import (CHANGES, PoseConfig, PoseResult, make_targets, oracle,
                                   reference_orientation)
from jlearn.protocols.reach import Reach

__all__ = ["CHANGES", "PoseConfig", "PoseResult", "make_targets", "oracle",
           "reference_orientation", "run", "run_batch"]


def _check_cfg(cfg):
    if not isinstance(cfg, PoseConfig):
        raise ValueError(f"cfg={cfg!r}: must be a reach_pose.PoseConfig")


def run(cfg: PoseConfig, key, sigma, fused: bool = True) -> PoseResult:
    """One run: per-target arrays in visiting order (jlearn.runner.run)."""
    _check_cfg(cfg)
    return runner.run(Reach(cfg), key, sigma, fused)


def run_batch(cfg: PoseConfig, keys, sigmas, progress: Callable[[int, int], None] | None = None,
              chunk: int = runner.CHUNK_MOVES, lanes: str = "auto", shard="auto",
              devices=None, fused: bool = True) -> PoseResult:
    """Runs for every (sigma, key), leading axes (S, R), on the host (jlearn.runner.run_batch)."""
    _check_cfg(cfg)
    return runner.run_batch(Reach(cfg), keys, sigmas, progress, shard, devices, chunk, lanes,
                            fused)
