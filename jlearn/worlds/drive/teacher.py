"""The simulated human driver: pure pursuit on the lane centreline with lag and noise.

drive-design.md, "Learning and mode switching": look-ahead 0.5 m, a reaction lag
(a ring buffer of the commands decided, the one decided ``lag_s`` ago is executed) and
steering noise (Ornstein-Uhlenbeck, i.e. slowly wandering like a person's hand), so
demonstrations are imperfect. The teacher knows the track; it never sees the image.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jlearn.worlds.drive import track as _track
from jlearn.worlds.drive.car import CarState


@dataclasses.dataclass(frozen=True)
class TeacherConfig:
    """Static teacher parameters (wheelbase, lock and dt must match the car's)."""

    lookahead: float = 0.5  # m along the centreline ahead of the car's nearest point
    lag_s: float = 0.15  # s between deciding a command and executing it
    noise_std: float = 0.05  # stationary std of the steering noise, command units
    noise_tau_s: float = 0.5  # s, correlation time of the noise
    wheelbase: float = 0.25
    max_steer_deg: float = 30.0
    dt: float = 1 / 30

    def __post_init__(self):
        checks = (("lookahead", self.lookahead > 0 if _num(self.lookahead) else False),
                  ("lag_s", self.lag_s >= 0 if _num(self.lag_s) else False),
                  ("noise_std", self.noise_std >= 0 if _num(self.noise_std) else False),
                  ("noise_tau_s", self.noise_tau_s > 0 if _num(self.noise_tau_s) else False),
                  ("wheelbase", self.wheelbase > 0 if _num(self.wheelbase) else False),
                  ("max_steer_deg",
                   0 < self.max_steer_deg < 90 if _num(self.max_steer_deg) else False),
                  ("dt", self.dt > 0 if _num(self.dt) else False))
        for name, ok in checks:
            if not ok:
                raise ValueError(f"TeacherConfig.{name} is out of range: {getattr(self, name)!r}")

    @classmethod
    def for_car(cls, car_cfg, **kw) -> "TeacherConfig":
        """A teacher whose wheelbase, steering lock and period are the car's."""
        return cls(wheelbase=car_cfg.wheelbase, max_steer_deg=car_cfg.max_steer_deg,
                   dt=car_cfg.dt, **kw)

    @property
    def lag_frames(self) -> int:
        """The lag in whole periods."""
        return int(round(self.lag_s / self.dt))


def _num(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


class TeacherState(NamedTuple):
    buffer: jnp.ndarray  # (lag_frames + 1,) commands decided, oldest next to be executed
    head: jnp.ndarray  # () int32, slot written next
    noise: jnp.ndarray  # () current noise value


def init(cfg: TeacherConfig, dtype=None) -> TeacherState:
    """Empty pipeline (straight ahead), no noise yet."""
    n = cfg.lag_frames + 1
    return TeacherState(jnp.zeros(n, dtype), jnp.zeros((), jnp.int32), jnp.zeros((), dtype))


def pursuit(cfg: TeacherConfig, trk: _track.Track, car: CarState):
    """Noise- and lag-free pure-pursuit command in [-1, 1].

    Goal g = centreline point ``lookahead`` m of arclength ahead of the car's nearest
    point; with alpha its bearing from the heading and l its distance, curvature
    kappa = 2 sin(alpha) / l and wheel angle atan(wheelbase * kappa) (Coulter 1992).
    """
    xy = jnp.stack([car.x, car.y]).astype(trk.points.dtype)
    _, s, _ = _track.locate(trk, xy)
    goal, _ = _track.point_at(trk, s + cfg.lookahead)
    d = goal - xy
    alpha = jnp.arctan2(d[1], d[0]) - car.yaw
    dist = jnp.maximum(jnp.linalg.norm(d), 1e-6)
    kappa = 2 * jnp.sin(alpha) / dist
    delta = jnp.arctan(cfg.wheelbase * kappa)
    return jnp.clip(delta / math.radians(cfg.max_steer_deg), -1.0, 1.0)


def step(cfg: TeacherConfig, state: TeacherState, trk: _track.Track, car: CarState, key,
         noise_std=None):
    """Decide a command now, execute the one decided ``lag_frames`` ago, plus noise.

    Noise: n' = a n + sqrt(1 - a^2) std e, a = exp(-dt / tau), e ~ N(0, 1), with
    std = ``noise_std`` (traced, e.g. drawn per world) or ``cfg.noise_std`` if None.
    Returns (new state, steer in [-1, 1]).
    """
    std = cfg.noise_std if noise_std is None else jnp.asarray(noise_std, state.noise.dtype)
    n = state.buffer.shape[0]
    cmd = pursuit(cfg, trk, car).astype(state.buffer.dtype)
    buf = state.buffer.at[state.head].set(cmd)
    delayed = buf[(state.head + 1) % n]
    a = math.exp(-cfg.dt / cfg.noise_tau_s)
    e = jax.random.normal(key, (), state.noise.dtype)
    noise = a * state.noise + math.sqrt(1 - a * a) * std * e
    steer = jnp.clip(delayed + noise, -1.0, 1.0)
    return TeacherState(buf, (state.head + 1) % n, noise), steer
