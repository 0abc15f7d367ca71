"""The planar task of the reaching protocol: a 3-joint arm reaching tip positions.

Sections 3.1 and 4.1 of the chapter; every value and default in docs/reach-protocol.md.
A measurement is the tip's (x, y) plus Gaussian noise of std sigma per coordinate; a target
is reached when the measured error |x_d - x| <= tol. The learner (jlearn.learners.learner; LWPR, the
chapter's, or an online MLP) maps measured tip positions to joint angles. The movement state
machine is jlearn.protocols.reach's; runs go through jlearn.runner.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jlearn.learners import learner as learner_lib
from jlearn.learners import lwpr
from jlearn.learners import mlp
from jlearn.protocols import reach as protocol
from jlearn.worlds import arm as arm_lib

LEARNERS = ("lwpr", "mlp")
N_IN = 2  # the learner's input: the measured tip position (x, y)


@functools.lru_cache(maxsize=None)
def _load_arm(name: str, limits, wrap: str, precision: str, tip_site: str | None = None):
    """Arms are data (MJCF); loaded once per (name, limits, wrap, precision, tip_site), with
    the MJX model arrays in the run's float dtype."""
    with jax.enable_x64(precision == "float64"):
        return arm_lib.load(name, limits=limits, wrap=wrap, tip_site=tip_site)


def experiment_lwpr(n_out: int = 3) -> lwpr.LWPRConfig:
    """The experiment's LWPR settings (reach-protocol.md, "LWPR settings").

    Input: measured tip position (norm_in 15 dm, the reach diameter); output: the n_out
    wrapped joint angles (norm_out 1).
    """
    return lwpr.LWPRConfig(
        n_in=N_IN, n_out=n_out, max_rfs=128, init_D=400.0, init_alpha=50.0, w_gen=0.2,
        diag_only=True, meta=False, norm_in=15.0, norm_out=1.0, update_D=True)


def experiment_mlp(n_out: int = 3) -> mlp.MLPConfig:
    """The experiment's MLP settings (docs/learners.md, "The MLP in the reaching
    experiment").

    The same input and output as LWPR (norm_in 15 dm, norm_out 1) and the readiness width
    of a fresh LWPR RF (radius 0.05, init_D = 400), so that w_cut and cutoff keep their
    meaning. A narrower network and ensemble than the library's default (32 x 32 tanh, 2
    members; 4 Adam steps per movement on minibatches of 32 from a window of 1024): at
    about a quarter of the default's cost it still learns, which lets a 100-run comparison
    run on a CPU.
    """
    return mlp.MLPConfig(
        n_in=N_IN, n_out=n_out, hidden=(32, 32), activation="tanh", optimizer="adam",
        learning_rate=3e-3, steps_per_sample=4, window=1024, batch=32, ensemble=2,
        norm_in=15.0, norm_out=1.0, radius=0.05)


class ReachResult(NamedTuple):
    """Per target t = 0..T-1 in visiting order (leading (S, R) from run_batch)."""

    moves: jax.Array  # int32: movements used
    error: jax.Array  # final measured error |x_d - x_meas| (dm)
    true_error: jax.Array  # final noise-free error |x_d - fk(q)|
    reached: jax.Array  # bool: error <= tol
    n_updates: jax.Array  # int32: model updates so far (initial set included)
    n_rfs: jax.Array  # int32: learner.size after the target (LWPR: RFs over all outputs; MLP: stored samples)
    targets: jax.Array  # (T, 2) desired positions
    cluster: jax.Array  # int32 cluster of each target
    n_overflow: jax.Array  # per run: learner.overflow (LWPR: RFs wanted without a free slot; MLP: samples evicted)


@dataclasses.dataclass(frozen=True)
class ReachConfig(protocol.Task):
    """Static configuration of one reaching run (docs/reach-protocol.md).

    Every protocol value is a field with the document's default. Distances in dm, angles
    of joints in rad, cluster directions in degrees. `learner` picks the learnt model:
    "lwpr" (the chapter's) or "mlp" (an online network, docs/learners.md). `lwpr` and `mlp`
    are their configurations (an LWPRConfig / MLPConfig, or a mapping of its fields over
    the experiment's defaults); their n_in and n_out are set from the task (2 inputs, one
    output per joint of the arm). `w_cut` and `cutoff` are thresholds on the learner's
    readiness (eq. 7) for either learner.
    """

    method: str = "integrated"  # lm | naive | integrated
    jacobian: str = "hybrid"  # integrated only: hybrid | hybrid_once | model | broyden | true
    damping: str = "diag"  # eq. 5's diag(J^T J), or levenberg (lambda I)
    precision: str = "float64"  # float dtype of the whole run: float64 | float32
    tol: float = 0.15  # reached when the measured error <= tol
    max_moves: int = 100  # movement cap per target
    fd_h: float = 0.2  # forward-difference probe step (rad)
    lam0: float = 1.0  # initial LM damping of every target
    w_cut: float = 0.2  # activation the model must reach to predict (eq. 7)
    cutoff: float = 0.001  # LWPR prediction / Jacobian cutoff; readiness that has a Jacobian
    fd_lam_reset: bool = False  # hybrid variants: restart lambda at lam0 with each FD estimate
    ascent_steps: int = 8  # bounded ascent steps of eq. 6-7
    bisect_steps: int = 8  # bisection steps onto the w_cut level set
    # Initial training set (not counted): uniform in a box of joint space.
    n_init: int = 15
    init_center: tuple = (0.3, 0.9, 0.9)
    init_halfwidth: float = 0.15
    # Evaluation set: clusters visited interleaved.
    cluster_angles: tuple = (100.0, 190.0, 280.0, 10.0)  # degrees
    cluster_radius: tuple = (4.0, 6.0)  # range of the centre radius (dm)
    cluster_jitter: float = 10.0  # per-run jitter of a centre's angle (+- deg)
    disc_radius: float = 0.6  # points uniform in this disc around a centre
    n_per_cluster: int = 50
    # The learner (input: measured tip position; output: joint angles).
    learner: str = "lwpr"  # lwpr | mlp
    lwpr: lwpr.LWPRConfig = dataclasses.field(default_factory=experiment_lwpr)
    mlp: mlp.MLPConfig = dataclasses.field(default_factory=experiment_mlp)
    # The arm.
    arm: str = "planar3"
    limits: Any = None  # None: no joint clipped; else passed to arm.load
    wrap: str = "all"  # all: every joint continuous; first: joint 1 only (arm.load)
    tip_site: Any = None  # the site whose (x, y) is the tip (None: "tip" or "tool")

    N_IN = N_IN
    IN_NAME = "tip coordinates"

    def __post_init__(self):
        object.__setattr__(self, "cluster_radius", protocol.as_tuple(self.cluster_radius))
        if isinstance(self.limits, Sequence) and not isinstance(self.limits, str):
            object.__setattr__(self, "limits", protocol.as_tuple(self.limits))
        self._check_protocol(0, (("learner", LEARNERS),))
        for f in ("cluster_jitter", "disc_radius"):
            if not (protocol._number(getattr(self, f)) and getattr(self, f) >= 0):
                self._bad(f, "must be a finite number >= 0")
        if len(self.cluster_radius) != 2 or not (0 <= self.cluster_radius[0] <= self.cluster_radius[1]):
            self._bad("cluster_radius", "must be (min, max) with 0 <= min <= max")
        try:
            a = self.arm_model()
        except (ValueError, FileNotFoundError, KeyError) as e:
            raise ValueError(f"ReachConfig.arm={self.arm!r} / limits={self.limits!r}: {e}") from e
        n = a.n_joints
        if len(self.init_center) != n:
            self._bad("init_center", f"needs one angle per joint ({n})")
        reach = float(arm_lib.reach_radius(a))
        far = self.cluster_radius[1] + self.disc_radius
        if far > reach:
            self._bad("cluster_radius", f"with disc_radius={self.disc_radius} puts targets up "
                      f"to {far} dm from the base, outside the arm's reach of {reach} dm")
        self._nested("lwpr", lwpr.LWPRConfig, experiment_lwpr, n)
        self._nested("mlp", mlp.MLPConfig, experiment_mlp, n)

    def arm_model(self):
        """The simulated arm (cached), its model arrays in the run's dtype."""
        return _load_arm(self.arm, self.limits, self.wrap, self.precision, self.tip_site)

    def lwpr_config(self) -> lwpr.LWPRConfig:
        """The LWPR configuration of this experiment."""
        return self.lwpr

    def learner_config(self, execution: lwpr.Execution | None = None):
        """The static config of the learner interface (jlearn.learners.learner): LWPR with this
        experiment's cutoff, executing as `execution` (None: the library's default), or
        the MLP."""
        if self.learner == "mlp":
            return self.mlp
        return learner_lib.LWPRLearner(self.lwpr, self.cutoff, execution)

    # The task's part of the protocol (protocols.reach.Task).

    def constants(self):
        return ()

    def draw_targets(self, key, ctx):
        return make_targets(self, key)[0]

    def model_key(self, key):
        return jax.random.fold_in(key, 3)

    def measure(self, ctx, t, q, key_pre, key_run, is_pre, sigma):
        x_true = arm_lib.fk(self.arm_model(), q)
        noise = jnp.where(is_pre, jax.random.normal(key_pre, x_true.shape, x_true.dtype),
                          jax.random.normal(key_run, x_true.shape, x_true.dtype))
        return x_true + jnp.asarray(sigma, x_true.dtype) * noise, x_true, None

    def errors(self, x, x_d):
        r = x_d - x
        return (jnp.sqrt(jnp.sum(r * r)),)

    def within(self, errors):
        return errors[0] <= self.tol

    def true_jacobian(self, ctx, q, aux):
        return arm_lib.jacobian(self.arm_model(), q)

    def record(self, x, x_true, x_d, q, errors, ok, probes):
        return dict(error=errors[0], true_error=jnp.sqrt(jnp.sum((x_d - x_true) ** 2)),
                    reached=ok)

    def result(self, out, overflow, targets, ctx, key) -> ReachResult:
        cluster = jnp.tile(jnp.arange(self.n_clusters, dtype=jnp.int32), self.n_per_cluster)
        return ReachResult(
            moves=out["moves"], error=out["error"], true_error=out["true_error"],
            reached=out["reached"], n_updates=out["n_updates"], n_rfs=out["n_rfs"],
            targets=targets, cluster=cluster, n_overflow=overflow)


def make_targets(cfg: ReachConfig, key):
    """Targets in visiting order and their cluster (protocol step 2-3).

    Cluster c's centre: angle cluster_angles[c] + U(-jitter, jitter) deg, radius
    U(cluster_radius); points uniform in a disc of disc_radius. Visiting order interleaves
    clusters: t = i * C + c.
    """
    C, P = cfg.n_clusters, cfg.n_per_cluster
    k1, k2, k3, k4 = jax.random.split(key, 4)
    dt = cfg.dtype
    ang = jnp.deg2rad(jnp.asarray(cfg.cluster_angles, dt)
                      + cfg.cluster_jitter * jax.random.uniform(k1, (C,), dt, -1.0, 1.0))
    rad = jax.random.uniform(k2, (C,), dt, cfg.cluster_radius[0], cfg.cluster_radius[1])
    centres = rad[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    rho = cfg.disc_radius * jnp.sqrt(jax.random.uniform(k3, (C, P), dt))
    phi = 2 * jnp.pi * jax.random.uniform(k4, (C, P), dt)
    pts = centres[:, None, :] + rho[..., None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)
    targets = jnp.swapaxes(pts, 0, 1).reshape(P * C, 2)
    cluster = jnp.tile(jnp.arange(C, dtype=jnp.int32), P)
    return targets, cluster
