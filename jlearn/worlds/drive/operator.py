"""The operator who hands control back and forth, as a pure state machine.

drive-design.md, "Learning and mode switching"; chapter section 4.2: the
teacher drives (*manual*) until the demonstration is over and the system
reports it is ready, then lets go (*autonomous*). Whenever the car leaves
its lane (|cross-track| over a fraction of the half lane width) the
operator takes over (*correction*, one intervention) and hands back after
a fixed correction interval (once the car is back in its lane). Mode
switches never stop the car.

One call of `step` is one frame: it sees the frame's observation and
returns the mode that commands this frame. Kernels for one car; callers
vmap.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

MANUAL = 0
AUTONOMOUS = 1
CORRECTION = 2
MODE_NAMES = ("manual", "autonomous", "correction")


@dataclass(frozen=True)
class OperatorConfig:
    """Operator and readiness defaults (drive-design.md).

    takeover_frac: take over when |cross-track| > takeover_frac * half lane.
    correction_s: length of a correction before control is handed back.
    w_cut: readiness needs a trustworthy RF activated above this.
    conf_max: readiness needs LWPR's confidence bound under this.
    """

    takeover_frac: float = 0.6
    correction_s: float = 3.0
    w_cut: float = 0.1
    conf_max: float = 0.5

    def __post_init__(self):
        if not (0.0 < self.takeover_frac <= 1.0):
            raise ValueError(f"OperatorConfig.takeover_frac must be in (0, 1], got {self.takeover_frac!r}")
        if not (self.correction_s > 0.0):
            raise ValueError(f"OperatorConfig.correction_s must be > 0, got {self.correction_s!r}")
        if not (0.0 < self.w_cut < 1.0):
            raise ValueError(f"OperatorConfig.w_cut must be in (0, 1), got {self.w_cut!r}")
        if not (self.conf_max > 0.0):
            raise ValueError(f"OperatorConfig.conf_max must be > 0, got {self.conf_max!r}")


class OperatorState(NamedTuple):
    """mode: MANUAL / AUTONOMOUS / CORRECTION of the last frame.
    left: correction frames still to run after the last one.
    interventions: takeovers so far.
    released: the demonstration is over (the teacher has let go once).
    """

    mode: jnp.ndarray
    left: jnp.ndarray
    interventions: jnp.ndarray
    released: jnp.ndarray


def init(released=False) -> OperatorState:
    """A fresh operator: manual, or autonomous for a phase without demonstration."""
    released = jnp.asarray(released, bool)
    return OperatorState(
        mode=jnp.where(released, AUTONOMOUS, MANUAL).astype(jnp.int32),
        left=jnp.zeros((), jnp.int32),
        interventions=jnp.zeros((), jnp.int32),
        released=released,
    )


def correction_frames(cfg: OperatorConfig, dt: float) -> int:
    """Frames of one correction: correction_s at the frame period dt."""
    return max(1, int(round(cfg.correction_s / dt)))


def ready(cfg: OperatorConfig, w_max, conf):
    """The system's readiness signal: LWPR predicts from a trustworthy RF
    activated above w_cut, with its confidence bound under conf_max."""
    return (w_max > cfg.w_cut) & (conf < cfg.conf_max)


def step(cfg: OperatorConfig, st: OperatorState, *, cross_track, half_lane, dt: float,
         demo_done, is_ready) -> OperatorState:
    """Advance one frame; the returned `mode` commands this frame.

    - not yet released: manual; released (-> autonomous) once the scripted
      demonstration is over and the system is ready.
    - autonomous: |cross_track| > takeover_frac * half_lane -> correction,
      one more intervention.
    - correction: after correction_s, hand back once the car is in its lane
      again (else the correction goes on). Readiness gates only the first
      release: a hand-back is the operator's decision (drive-design.md).
    """
    n_corr = correction_frames(cfg, dt)
    out = jnp.abs(cross_track) > cfg.takeover_frac * half_lane
    demo_done = jnp.asarray(demo_done, bool)
    is_ready = jnp.asarray(is_ready, bool)

    release_now = (~st.released) & demo_done & is_ready
    released = st.released | release_now

    in_auto = released & ((st.mode == AUTONOMOUS) | release_now)
    takeover = in_auto & out
    in_corr = released & (st.mode == CORRECTION) & ~release_now
    hand_back = in_corr & (st.left <= 0) & ~out

    mode = jnp.where(
        ~released, MANUAL,
        jnp.where(takeover, CORRECTION,
                  jnp.where(in_auto | hand_back, AUTONOMOUS, CORRECTION)))
    left = jnp.where(takeover, n_corr - 1,
                     jnp.where(in_corr & ~hand_back, jnp.maximum(st.left - 1, 0), 0))
    return OperatorState(
        mode=mode.astype(jnp.int32),
        left=left.astype(jnp.int32),
        interventions=(st.interventions + takeover.astype(jnp.int32)).astype(jnp.int32),
        released=released,
    )
