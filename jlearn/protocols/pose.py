"""The pose task of the reaching protocol: a 7-DoF arm reaching 6-DoF poses (the chapter's KUKA claims).

Sections 3.1 and 4.1.2 of the chapter (Fig. 6): the learning system reaches the 6-DoF pose
of a tool directly, "increasing pose precision over time", "self-recalibration after
hardware changes", and desired poses near the wrist singularity (joints 5 and 7 near
parallel). The protocol is the planar one (docs/reach-protocol.md) carried over to poses;
the choices it adds are fields of `PoseConfig` and are read in docs/reach_pose.md:

- A measured pose is the 6-vector x = [p, rot_scale * log(ref_R^T R)] (jlearn.worlds.arm.pose):
  the tool position (m) and its rotation vector relative to ref_R, the tool orientation at
  `init_center`, scaled by rot_scale (m per rad) so that both halves share one unit.
- Noise: sigma (traced, m) on each position coordinate, and a random turn of the tool frame
  whose rotation vector has std sigma / rot_scale per axis (jlearn.worlds.arm.add_pose_noise):
  both halves of the measured 6-vector get the same spread in metres.
- Reached when the measured position error <= tol and the measured angle error (the angle
  of the rotation between measured and desired orientation) <= tol_angle.
- The learner (jlearn.learners.learner interface; LWPR by default) learns measured pose (6) ->
  commanded joint angles (7). LM works on r = x_d - x (6-D), with J = dx/dq from forward
  differences (7 probe movements), from the model (J = pinv(G), G = dq/dx of the learnt
  inverse), or from the simulator (`jacobian: true`, a diagnostic). Methods lm, naive,
  integrated and the per-target state machine are the planar protocol's: one loop
  iteration is one arm movement; each movement trains the learner.
- Joints are clipped to their MJCF range (jlearn.worlds.arm.wrap).
- Targets: `n_clusters` clusters of reachable poses; cluster c's centre configuration is
  init_center with joint 1 turned by cluster_angles[c] (deg) and every other joint moved
  by U(-cluster_jitter, cluster_jitter) rad, its points that centre plus
  U(-cluster_halfwidth, cluster_halfwidth) per joint (clipped to the joint ranges); the
  desired pose is the pose of that configuration. `singular` sets joint 6 of every target
  to U(-singular_angle, singular_angle): joint 6's angle is the angle between the axes of
  joints 5 and 7 (jlearn.control.ik.near_singular_pose).
- Recalibration: from target `change_at` on, the arm's tool offset (`change: tool`) or a
  link length (`change: link4`, ...) is `change_value` metres.
- Oracle: damped least squares with the true Jacobian of the nominal arm (jlearn.control.ik.dls_ik,
  noise-free), visiting the same targets in order from its own last solution; it stands
  for a geometric solver shipped with the arm. Recorded beside every run.

The movement state machine is jlearn.protocols.reach's; runs go through jlearn.runner.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jlearn.control import ik
from jlearn.learners import learner, lwpr
from jlearn.protocols import reach as protocol
from jlearn.worlds import arm as arm_lib
from jlearn.worlds import pose as so3

# What a hardware change alters: the tool offset, or the distance of a body from its parent
# (kuka_lwr: link2 = d1, link4 = d3, link6 = d5, flange = d7).
CHANGES = ("none", "tool", "link2", "link4", "link6", "flange")
N_IN = 6  # the measured pose


# The pose study's values on kuka_lwr. A config field left None is derived from its arm:
# lengths are these times the workspace scale (the arm's reach over kuka_lwr's; 1 on
# kuka_lwr), the initial region is centred on the arm's `home` keyframe (else the middle of
# its joint ranges), and the clusters' joint-1 turns shrink to fit joint 1's range.
KUKA = "kuka_lwr"
SCALED = {"rot_scale": 0.5, "tol": 0.025, "oracle_damping": 0.05}
NOISE = (0.0007, 0.004, 0.008)  # noise levels (m): sigma/6, sigma, 2 sigma, sigma 0.2 % of 2 m
CLUSTER_ANGLES = (-90.0, -35.0, 35.0, 90.0)


@functools.lru_cache(maxsize=None)
def _load_arm(name: str, limits, wrap: str, precision: str, change: str = "none",
              value: float = 0.0, tip_site: str | None = None):
    """The arm (nominal, or with one geometry change), its model in the run's dtype."""
    kw = {"tip_site": tip_site}
    if change == "tool":
        kw["tool_offset"] = float(value)
    elif change != "none":
        kw["link_lengths"] = {change: float(value)}
    with jax.enable_x64(precision == "float64"):
        return arm_lib.load(name, limits=limits, wrap=wrap, **kw)


def experiment_lwpr(n_out: int = 7) -> lwpr.LWPRConfig:
    """The pose experiment's LWPR: input the measured pose (norm_in 2 m, about the
    diameter of the tool's workspace, for all six coordinates: the rotation half is in
    metres too), output the joint angles (norm_out 1). The planar kernel (init_D 400,
    init_alpha 50, w_gen 0.2, diag_only, no meta): a fresh RF has activation 0.2 at
    0.18 m, about twice a cluster's radius in pose space."""
    return lwpr.LWPRConfig(
        n_in=N_IN, n_out=n_out, max_rfs=128, init_D=400.0, init_alpha=50.0, w_gen=0.2,
        diag_only=True, meta=False, norm_in=2.0, norm_out=1.0, update_D=True)


class PoseResult(NamedTuple):
    """Per target t = 0..T-1 in visiting order (leading (S, R) from run_batch)."""

    moves: jax.Array  # int32: movements used (probes included)
    probes: jax.Array  # int32: of which forward-difference probes
    pos_error: jax.Array  # final measured position error (m)
    ang_error: jax.Array  # final measured angle error (rad)
    true_pos_error: jax.Array  # final noise-free errors of the commanded configuration
    true_ang_error: jax.Array
    reached: jax.Array  # bool: measured errors within tol and tol_angle
    n_updates: jax.Array  # int32: learner updates so far (initial set included)
    n_rfs: jax.Array  # int32: learner size after the target
    q_final: jax.Array  # (T, n) configuration the target ended at
    targets: jax.Array  # (T, 6) desired poses
    q_targets: jax.Array  # (T, n) configurations the desired poses were drawn from
    cluster: jax.Array  # int32
    n_overflow: jax.Array  # per run
    oracle_iters: jax.Array  # int32: DLS iterations until within tolerance (cap if never)
    oracle_reached: jax.Array  # bool: the oracle's final configuration is within tolerance
    oracle_pos_error: jax.Array  # its true errors on the (possibly changed) arm
    oracle_ang_error: jax.Array


@dataclasses.dataclass(frozen=True)
class PoseConfig(protocol.Task):
    """Static configuration of one pose-reaching run (module docstring; the planar
    protocol's fields keep their meaning and default). Lengths in m, joint angles in rad,
    cluster_angles in degrees."""

    method: str = "integrated"  # lm | naive | integrated
    jacobian: str = "hybrid"  # integrated only: hybrid | hybrid_once | model | broyden | true
    damping: str = "diag"  # eq. 5's diag(J^T J), or levenberg (lambda I)
    precision: str = "float64"
    rot_scale: Any = None  # m per rad in the pose 6-vector (and the noise ratio); 0.5 on kuka_lwr
    tol: Any = None  # m: position tolerance (3.1 sigma at the high noise level); 0.025 on kuka_lwr
    tol_angle: float = 0.05  # rad: angle tolerance (tol / rot_scale)
    max_moves: int = 100  # movement cap per target
    fd_h: float = 0.2  # forward-difference probe step (rad)
    lam0: float = 1.0
    w_cut: float = 0.2  # readiness the model must reach to predict (eq. 7)
    cutoff: float = 0.001  # LWPR prediction / Jacobian cutoff
    fd_lam_reset: bool = False
    ascent_steps: int = 8
    bisect_steps: int = 8
    # Initial training set (not counted): uniform in a box of joint space.
    n_init: int = 30
    init_center: Any = None  # None: the arm's home keyframe (kuka_lwr: 0, 0.7, 0, 1.3, 0, 1, 0)
    init_halfwidth: float = 0.1
    # Evaluation set: clusters visited interleaved.
    cluster_angles: Any = None  # joint 1 of each centre (deg); kuka_lwr: -90, -35, 35, 90
    cluster_jitter: float = 0.25  # other joints of a centre: +- rad
    cluster_halfwidth: float = 0.1  # points: +- rad per joint around the centre
    n_per_cluster: int = 25
    singular: bool = False  # targets with joint 6 in +-singular_angle
    singular_angle: float = 0.1
    # Recalibration: from target change_at on, `change` is change_value (m).
    change_at: int = -1  # -1: no change
    change: str = "none"  # none | tool | link2 | link4 | link6 | flange
    change_value: float = 0.15
    # Oracle (DLS IK with the nominal arm's true Jacobian).
    oracle_iterations: int = 100
    oracle_damping: Any = None  # m; 0.05 on kuka_lwr
    lwpr: lwpr.LWPRConfig = dataclasses.field(default_factory=experiment_lwpr)
    arm: str = KUKA  # a packaged model or the path of an MJCF arm of hinge joints
    limits: Any = None
    wrap: str = "all"
    tip_site: Any = None  # the site whose pose is reached (None: "tip" or "tool")

    N_IN = N_IN
    IN_NAME = "pose coordinates"

    def __post_init__(self):
        self._check_choices((("change", CHANGES),))
        try:
            a = self.arm_model()
        except (ValueError, FileNotFoundError, KeyError) as e:
            raise ValueError(f"PoseConfig.arm={self.arm!r} / tip_site={self.tip_site!r}: {e}") from e
        self._derive(a)
        self._check_protocol(1, (("change", CHANGES),))
        for f in ("rot_scale", "tol_angle", "singular_angle", "change_value", "oracle_damping"):
            if not (protocol._number(getattr(self, f)) and getattr(self, f) > 0):
                self._bad(f, "must be a finite number > 0")
        for f in ("cluster_jitter", "cluster_halfwidth"):
            if not (protocol._number(getattr(self, f)) and getattr(self, f) >= 0):
                self._bad(f, "must be a finite number >= 0")
        for f, lo in (("oracle_iterations", 1), ("change_at", -1)):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                self._bad(f, f"must be an integer >= {lo}")
        if not isinstance(self.singular, bool):
            self._bad("singular", "must be true or false")
        if (self.change == "none") != (self.change_at == -1):
            self._bad("change_at", f"with change={self.change!r}: a change needs change_at >= 0, "
                      "and change_at >= 0 needs a change (tool or a link)")
        if self.change_at >= self.n_targets:
            self._bad("change_at", f"must be below the number of targets ({self.n_targets})")
        try:
            if self.change != "none":
                self.changed_arm()
        except (ValueError, FileNotFoundError, KeyError) as e:
            raise ValueError(f"PoseConfig.arm={self.arm!r} / change={self.change!r}: {e}") from e
        n = a.n_joints
        if n < 6:
            self._bad("arm", f"has {n} joints; reaching a 6-D pose needs at least 6")
        if len(self.init_center) != n:
            self._bad("init_center", f"needs one angle per joint ({n})")
        if not all(math.isfinite(lo) and math.isfinite(hi) or w
                   for w, lo, hi in zip(a.wraps, a.lower, a.upper)):
            self._bad("arm", "every joint must be limited or continuous (targets are drawn in the ranges)")
        self._nested("lwpr", lwpr.LWPRConfig, experiment_lwpr, n)

    def arm_model(self) -> arm_lib.Arm:
        """The nominal arm (cached)."""
        return _load_arm(self.arm, self.limits, self.wrap, self.precision, tip_site=self.tip_site)

    def changed_arm(self) -> arm_lib.Arm:
        """The arm after the hardware change (the nominal one without a change)."""
        if self.change == "none":
            return self.arm_model()
        return _load_arm(self.arm, self.limits, self.wrap, self.precision, self.change,
                         float(self.change_value), self.tip_site)

    def workspace_scale(self) -> float:
        """The arm's reach over kuka_lwr's (1 on kuka_lwr): what its lengths are scaled by."""
        kuka = _load_arm(KUKA, None, "all", self.precision)
        return arm_lib.reach_radius(self.arm_model()) / arm_lib.reach_radius(kuka)

    def noise_levels(self) -> tuple:
        """The study's noise levels (m) on this arm: NOISE x the workspace scale."""
        s = self.workspace_scale()
        return tuple(v * s for v in NOISE)

    def derived(self) -> dict:
        """{field: (value, how it was derived)} of the fields that were None (a config
        built with every value given has none)."""
        return dict(self.__dict__.get("_derived", {}))

    def _derive(self, a: arm_lib.Arm):
        """Fill the fields left None from the arm (module constants say how)."""
        out = {}

        def put(f, v, how):
            object.__setattr__(self, f, v)
            out[f] = (v, how)

        if self.init_center is None:
            home = arm_lib.keyframe(a, "home")
            if home is not None and len(home) == a.n_joints:
                put("init_center", home, "the MJCF's home keyframe")
            else:
                mid = tuple(0.0 if w else 0.5 * (lo + hi) for w, lo, hi in zip(a.wraps, a.lower, a.upper))
                put("init_center", mid, "the middle of the joint ranges")
        s = self.workspace_scale()
        for f, v in SCALED.items():
            if getattr(self, f) is None:
                put(f, v * s, f"{v} x the workspace scale {s:.4g}")
        if self.cluster_angles is None:
            c0 = protocol.as_tuple(self.init_center)[0]
            room = math.inf if a.wraps[0] else min(a.upper[0] - c0, c0 - a.lower[0])
            f = min(1.0, (room - self.cluster_halfwidth) / math.radians(max(map(abs, CLUSTER_ANGLES))))
            angles = CLUSTER_ANGLES if f >= 1 else tuple(v * max(f, 0.0) for v in CLUSTER_ANGLES)
            put("cluster_angles", angles, "kuka_lwr's turns of joint 1, within its range"
                if f < 1 else "kuka_lwr's turns of joint 1")
        object.__setattr__(self, "_derived", out)

    def learner_config(self, execution: lwpr.Execution | None = None) -> learner.LWPRLearner:
        """The learner of this experiment (jlearn.learners.learner interface), executing as
        `execution` (None: the library's default)."""
        return learner.LWPRLearner(self.lwpr, cutoff=self.cutoff, execution=execution)

    # The task's part of the protocol (protocols.reach.Task).

    def constants(self):
        return reference_orientation(self)

    def draw_targets(self, key, ref_R):
        return make_targets(self, key, ref_R)[0]

    def model_key(self, key):
        return jax.random.fold_in(key, 0)

    def measure(self, ref_R, t, q, key_pre, key_run, is_pre, sigma):
        k = _site(self, t, q)
        p_m, R_m = arm_lib.add_pose_noise(k.pos, k.rot, jnp.where(is_pre, key_pre, key_run),
                                          sigma, sigma / self.rot_scale)
        return (arm_lib.pose_of(p_m, R_m, ref_R, self.rot_scale),
                arm_lib.pose_of(k.pos, k.rot, ref_R, self.rot_scale), k)

    def errors(self, x, x_d):
        return arm_lib.pose_error(x, x_d, self.rot_scale)

    def within(self, errors):
        dp, ang = errors
        return (dp <= self.tol) & (ang <= self.tol_angle)

    def true_jacobian(self, ref_R, q, k):
        """arm.pose_jacobian's rows from this movement's kinematics pass."""
        return jnp.concatenate([k.jac_pos, self.rot_scale * (_log_jac_ref(ref_R, k.rot) @ k.jac_rot)],
                               axis=0)

    def record(self, x, x_true, x_d, q, errors, ok, probes):
        tdp, tang = self.errors(x_true, x_d)
        return dict(probes=probes, pos_error=errors[0], ang_error=errors[1],
                    true_pos_error=tdp, true_ang_error=tang, reached=ok, q_final=q)

    def result(self, out, overflow, targets, ref_R, key) -> PoseResult:
        _, q_t, cluster = make_targets(self, jax.random.fold_in(key, 1), ref_R)
        q_start = arm_lib.wrap(self.arm_model(), jnp.asarray(self.init_center, self.dtype))
        oi, orch, ope, oae = oracle(self, targets, q_start, ref_R)
        return PoseResult(
            **{f: out[f] for f in PoseResult._fields if f in out}, targets=targets,
            q_targets=q_t, cluster=cluster, n_overflow=overflow, oracle_iters=oi,
            oracle_reached=orch, oracle_pos_error=ope, oracle_ang_error=oae)


def _ranges(a: arm_lib.Arm, dt):
    lo = jnp.where(jnp.asarray(a.wraps), -jnp.pi, jnp.asarray(a.lower, dt))
    hi = jnp.where(jnp.asarray(a.wraps), jnp.pi, jnp.asarray(a.upper, dt))
    return lo, hi


def reference_orientation(cfg: PoseConfig) -> jax.Array:
    """ref_R: the nominal tool orientation at init_center."""
    a = cfg.arm_model()
    q = arm_lib.wrap(a, jnp.asarray(cfg.init_center, cfg.dtype))
    return arm_lib.orientation(a, q)


def make_targets(cfg: PoseConfig, key, ref_R):
    """(desired poses (T, 6), their configurations (T, n), cluster (T,)) in visiting order
    (t = i * C + c: clusters interleaved), drawn in joint space (module docstring) and
    posed by the nominal arm."""
    a = cfg.arm_model()
    n, dt = a.n_joints, cfg.dtype
    C, P = cfg.n_clusters, cfg.n_per_cluster
    k1, k2, k3 = jax.random.split(key, 3)
    lo, hi = _ranges(a, dt)
    centre = jnp.asarray(cfg.init_center, dt)
    jit_ = cfg.cluster_jitter * jax.random.uniform(k1, (C, n), dt, -1.0, 1.0)
    turn = jnp.deg2rad(jnp.asarray(cfg.cluster_angles, dt))
    centres = centre[None, :] + jit_.at[:, 0].set(turn)
    pts = centres[:, None, :] + cfg.cluster_halfwidth * jax.random.uniform(k2, (C, P, n), dt, -1, 1)
    if cfg.singular:
        s = cfg.singular_angle * jax.random.uniform(k3, (C, P), dt, -1.0, 1.0)
        pts = pts.at[:, :, 5].set(s)
    q = jnp.clip(pts, lo, hi)
    q = jnp.swapaxes(q, 0, 1).reshape(P * C, n)
    x = jax.vmap(lambda qq: arm_lib.pose(a, qq, ref_R, cfg.rot_scale))(q)
    cluster = jnp.tile(jnp.arange(C, dtype=jnp.int32), P)
    return x, q, cluster


def _site(cfg: PoseConfig, t, q):
    """(pos, rot, jac_pos, jac_rot) of the tool on the arm in place at target t: the
    changed arm from change_at on. Both arms are constants of the program."""
    k = arm_lib.kinematics(cfg.arm_model(), q)
    if cfg.change == "none":
        return k
    k2 = arm_lib.kinematics(cfg.changed_arm(), q)
    after = t >= cfg.change_at
    return jax.tree.map(lambda b, c: jnp.where(after, b, c), k2, k)


def _log_jac_ref(ref_R, rot):
    """d r / d w for r = log(ref_R^T rot) and a world-frame turn w (arm.pose_jacobian)."""
    return so3.log_jacobian(so3.log(ref_R.T @ rot)) @ ref_R.T


def oracle(cfg: PoseConfig, targets, q_start, ref_R):
    """DLS IK with the nominal arm's true Jacobian over the targets in order, each from
    the previous solution, until within tolerance on its own (nominal, noise-free) model or
    oracle_iterations iterations: (iterations (the cap if never within), reached on the
    arm in place, its true position and angle errors there)."""
    a = cfg.arm_model()
    T = cfg.n_targets
    cap = cfg.oracle_iterations

    def one(q, tx):
        t, x_d = tx
        k0 = arm_lib.kinematics(a, q)
        ok0 = cfg.within(cfg.errors(arm_lib.pose_of(k0.pos, k0.rot, ref_R, cfg.rot_scale), x_d))

        def body(c):
            q, i, _ = c
            r = ik.dls_ik(a, q, x_d, ref_R, cfg.rot_scale, damping=cfg.oracle_damping, iterations=1)
            return r.q, i + 1, cfg.within((r.position_error, r.angle_error))

        qf, i, ok = jax.lax.while_loop(lambda c: (c[1] < cap) & ~c[2], body,
                                       (q, jnp.asarray(0, jnp.int32), ok0))
        kk = _site(cfg, t, qf)
        dp, ang = cfg.errors(arm_lib.pose_of(kk.pos, kk.rot, ref_R, cfg.rot_scale), x_d)
        iters = jnp.where(ok, i, cap).astype(jnp.int32)
        return qf, (iters, cfg.within((dp, ang)), dp, ang)

    _, out = jax.lax.scan(one, q_start, (jnp.arange(T), targets))
    return out


