"""The car: kinematic bicycle at constant speed (drive-design.md, "World").

State is the rear-axle pose (x, y, yaw) in metres and radians (yaw counter-clockwise
from east, wrapped to (-pi, pi]). Steering command in [-1, 1] maps linearly to
+-max_steer_deg, -1 = full right as in the chapter's Fig. 10.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class CarConfig:
    """Static car parameters; validated before anything compiles."""

    wheelbase: float = 0.25  # m
    speed: float = 0.6  # m/s, constant
    max_steer_deg: float = 30.0  # front wheel angle at |steer| = 1
    dt: float = 1 / 30  # s, control and camera period

    def __post_init__(self):
        for name, lo in (("wheelbase", 0.0), ("speed", 0.0), ("dt", 0.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > lo):
                raise ValueError(f"CarConfig.{name} must be > {lo}, got {v!r}")
        if not (isinstance(self.max_steer_deg, (int, float)) and 0 < self.max_steer_deg < 90):
            raise ValueError(
                f"CarConfig.max_steer_deg must be in (0, 90) degrees, got {self.max_steer_deg!r}")

    @property
    def min_turn_radius(self) -> float:
        """Rear-axle turning radius at full lock: wheelbase / tan(max steer)."""
        return self.wheelbase / math.tan(math.radians(self.max_steer_deg))


class CarState(NamedTuple):
    x: jnp.ndarray
    y: jnp.ndarray
    yaw: jnp.ndarray


def init(x=0.0, y=0.0, yaw=0.0, dtype=None) -> CarState:
    """A car state from a pose (scalars or arrays of one shape)."""
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return CarState(f(x), f(y), f(yaw))


def from_pose(pose) -> CarState:
    """CarState from an array (..., 3) of (x, y, yaw)."""
    pose = jnp.asarray(pose)
    return CarState(pose[..., 0], pose[..., 1], pose[..., 2])


def pose(state: CarState) -> jnp.ndarray:
    """(x, y, yaw) as one array (..., 3)."""
    return jnp.stack([state.x, state.y, state.yaw], axis=-1)


def curvature(cfg: CarConfig, steer):
    """Path curvature of the rear axle for a command: tan(steer * max) / wheelbase (+ left)."""
    steer = jnp.clip(steer, -1.0, 1.0)
    return jnp.tan(steer * math.radians(cfg.max_steer_deg)) / cfg.wheelbase


def step(cfg: CarConfig, state: CarState, steer) -> CarState:
    """Advance one period with the (clipped) command held constant.

    Exact integration of the bicycle model x' = v cos(yaw), y' = v sin(yaw),
    yaw' = v tan(delta) / L over dt: an arc of length ds = v dt and turn
    dth = kappa ds, chord ds * sinc(dth / 2) along the mean heading yaw + dth / 2
    (no branch at kappa = 0).
    """
    kappa = curvature(cfg, steer)
    ds = cfg.speed * cfg.dt
    dth = kappa * ds
    chord = ds * jnp.sinc(dth / (2 * jnp.pi))  # jnp.sinc(x) = sin(pi x) / (pi x)
    mid = state.yaw + dth / 2
    yaw = state.yaw + dth
    yaw = jnp.arctan2(jnp.sin(yaw), jnp.cos(yaw))
    return CarState(state.x + chord * jnp.cos(mid), state.y + chord * jnp.sin(mid), yaw)
