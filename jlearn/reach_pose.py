"""Reaching 6-DoF poses with a 7-DoF arm: the chapter's KUKA claims as experiments.

Sections 3.1 and 4.1.2 of the chapter (Fig. 6): the learning system reaches the 6-DoF pose
of a tool directly, "increasing pose precision over time", "self-recalibration after
hardware changes", and desired poses near the wrist singularity (joints 5 and 7 near
parallel). The protocol is the planar one (docs/reach-protocol.md) carried over to poses;
the choices it adds are fields of `PoseConfig` and are read in docs/reach_pose.md:

- A measured pose is the 6-vector x = [p, rot_scale * log(ref_R^T R)] (jlearn.arm.pose):
  the tool position (m) and its rotation vector relative to ref_R, the tool orientation at
  `init_center`, scaled by rot_scale (m per rad) so that both halves share one unit.
- Noise: sigma (traced, m) on each position coordinate, and a random turn of the tool frame
  whose rotation vector has std sigma / rot_scale per axis (jlearn.arm.add_pose_noise):
  both halves of the measured 6-vector get the same spread in metres.
- Reached when the measured position error <= tol and the measured angle error (the angle
  of the rotation between measured and desired orientation) <= tol_angle.
- The learner (jlearn.learner interface; LWPR by default) learns measured pose (6) ->
  commanded joint angles (7). LM works on r = x_d - x (6-D), with J = dx/dq from forward
  differences (7 probe movements), from the model (J = pinv(G), G = dq/dx of the learnt
  inverse), or from the simulator (`jacobian: true`, a diagnostic). Methods lm, naive,
  integrated and the per-target state machine are the planar protocol's: one loop
  iteration is one arm movement; each movement trains the learner.
- Joints are clipped to their MJCF range (jlearn.arm.wrap).
- Targets: `n_clusters` clusters of reachable poses; cluster c's centre configuration is
  init_center with joint 1 turned by cluster_angles[c] (deg) and every other joint moved
  by U(-cluster_jitter, cluster_jitter) rad, its points that centre plus
  U(-cluster_halfwidth, cluster_halfwidth) per joint (clipped to the joint ranges); the
  desired pose is the pose of that configuration. `singular` sets joint 6 of every target
  to U(-singular_angle, singular_angle): joint 6's angle is the angle between the axes of
  joints 5 and 7 (jlearn.ik.near_singular_pose).
- Recalibration: from target `change_at` on, the arm's tool offset (`change: tool`) or a
  link length (`change: link4`, ...) is `change_value` metres.
- Oracle: damped least squares with the true Jacobian of the nominal arm (jlearn.ik.dls_ik,
  noise-free), visiting the same targets in order from its own last solution; it stands
  for a geometric solver shipped with the arm. Recorded beside every run.

A run is a pure function of (static PoseConfig, PRNG key, sigma); `run_batch` vmaps seeds x
noise levels into one compiled program driven from the host in chunks of movements.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jlearn import arm as arm_lib
from jlearn import ik, learner, lm, lwpr, reach
from jlearn import lanes as lanes_lib
from jlearn import pose as so3
from jlearn import programs

METHODS = ("lm", "naive", "integrated")
JACOBIANS = ("hybrid", "hybrid_once", "model", "broyden", "true")
DAMPINGS = lm.DAMPINGS
PRECISIONS = ("float64", "float32")
# What a hardware change alters: the tool offset, or the distance of a body from its parent
# (kuka_lwr: link2 = d1, link4 = d3, link6 = d5, flange = d7).
CHANGES = ("none", "tool", "link2", "link4", "link6", "flange")
N_IN = 6  # the measured pose
_PRE = -1  # a movement of the initial training set (not counted)
_INIT = 0  # the move to the initial guess; PROBE j = 1..n; TRIAL = n + 1


def _as_tuple(v):
    """Hydra hands lists (ListConfig); a frozen, hashable config needs tuples of floats."""
    if isinstance(v, (str, bytes)):
        return v
    try:
        return tuple(float(e) for e in v)
    except TypeError:
        return v


def experiment_lwpr(n_out: int = 7) -> lwpr.LWPRConfig:
    """The pose experiment's LWPR: input the measured pose (norm_in 2 m, about the
    diameter of the tool's workspace, for all six coordinates: the rotation half is in
    metres too), output the joint angles (norm_out 1). The planar kernel (init_D 400,
    init_alpha 50, w_gen 0.2, diag_only, no meta): a fresh RF has activation 0.2 at
    0.18 m, about twice a cluster's radius in pose space."""
    return lwpr.LWPRConfig(
        n_in=N_IN, n_out=n_out, max_rfs=128, init_D=400.0, init_alpha=50.0, w_gen=0.2,
        diag_only=True, meta=False, norm_in=2.0, norm_out=1.0, update_D=True)


@functools.lru_cache(maxsize=None)
def _load_arm(name: str, limits, wrap: str, precision: str, change: str = "none",
              value: float = 0.0):
    """The arm (nominal, or with one geometry change), its model in the run's dtype."""
    kw = {}
    if change == "tool":
        kw["tool_offset"] = float(value)
    elif change != "none":
        kw["link_lengths"] = {change: float(value)}
    with jax.enable_x64(precision == "float64"):
        return arm_lib.load(name, limits=limits, wrap=wrap, **kw)


@dataclasses.dataclass(frozen=True)
class PoseConfig(reach.ProtocolConfig):
    """Static configuration of one pose-reaching run (module docstring; the planar
    protocol's fields keep their meaning and default). Lengths in m, joint angles in rad,
    cluster_angles in degrees."""

    method: str = "integrated"  # lm | naive | integrated
    jacobian: str = "hybrid"  # integrated only: hybrid | hybrid_once | model | broyden | true
    damping: str = "diag"  # eq. 5's diag(J^T J), or levenberg (lambda I)
    precision: str = "float64"
    rot_scale: float = 0.5  # m per rad in the pose 6-vector (and the noise ratio)
    tol: float = 0.025  # m: position tolerance (3.1 sigma at the high noise level 0.008)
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
    init_center: tuple = (0.0, 0.7, 0.0, 1.3, 0.0, 1.0, 0.0)
    init_halfwidth: float = 0.1
    # Evaluation set: clusters visited interleaved.
    cluster_angles: tuple = (-90.0, -35.0, 35.0, 90.0)  # joint 1 of each centre (deg)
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
    oracle_damping: float = 0.05  # m
    lwpr: lwpr.LWPRConfig = dataclasses.field(default_factory=experiment_lwpr)
    arm: str = "kuka_lwr"
    limits: Any = None
    wrap: str = "all"

    def __post_init__(self):
        for f in ("init_center", "cluster_angles"):
            object.__setattr__(self, f, _as_tuple(getattr(self, f)))

        def bad(field, why):
            raise ValueError(f"PoseConfig.{field}={getattr(self, field)!r}: {why}")

        for f, allowed in (("method", METHODS), ("jacobian", JACOBIANS), ("damping", DAMPINGS),
                           ("precision", PRECISIONS), ("wrap", arm_lib.WRAPS),
                           ("change", CHANGES)):
            if getattr(self, f) not in allowed:
                bad(f, f"expected one of {allowed}")

        def number(v):
            return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)

        for f in ("rot_scale", "tol", "tol_angle", "fd_h", "lam0", "singular_angle",
                  "change_value", "oracle_damping"):
            if not (number(getattr(self, f)) and getattr(self, f) > 0):
                bad(f, "must be a finite number > 0")
        for f in ("init_halfwidth", "cluster_jitter", "cluster_halfwidth", "cutoff"):
            if not (number(getattr(self, f)) and getattr(self, f) >= 0):
                bad(f, "must be a finite number >= 0")
        if not (number(self.w_cut) and 0 < self.w_cut < 1):
            bad("w_cut", "must lie in (0, 1)")
        for f, lo in (("max_moves", 1), ("n_per_cluster", 1), ("n_init", 1), ("ascent_steps", 0),
                      ("bisect_steps", 0), ("oracle_iterations", 1), ("change_at", -1)):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                bad(f, f"must be an integer >= {lo}")
        if not isinstance(self.singular, bool):
            bad("singular", "must be true or false")
        if len(self.cluster_angles) < 1:
            bad("cluster_angles", "needs at least one cluster")
        if (self.change == "none") != (self.change_at == -1):
            bad("change_at", f"with change={self.change!r}: a change needs change_at >= 0, "
                "and change_at >= 0 needs a change (tool or a link)")
        if self.change_at >= self.n_targets:
            bad("change_at", f"must be below the number of targets ({self.n_targets})")
        try:
            a = self.arm_model()
            if self.change != "none":
                self.changed_arm()
        except (ValueError, FileNotFoundError, KeyError) as e:
            raise ValueError(f"PoseConfig.arm={self.arm!r} / change={self.change!r}: {e}") from e
        n = a.n_joints
        if n < 6:
            bad("arm", f"has {n} joints; reaching a 6-D pose needs at least 6")
        if len(self.init_center) != n:
            bad("init_center", f"needs one angle per joint ({n})")
        if not all(math.isfinite(lo) and math.isfinite(hi) or w
                   for w, lo, hi in zip(a.wraps, a.lower, a.upper)):
            bad("arm", "every joint must be limited or continuous (targets are drawn in the ranges)")
        lc = self.lwpr
        if isinstance(lc, Mapping):
            kw = dict(lc)
            for f, want in (("n_in", N_IN), ("n_out", n)):
                if f in kw and kw[f] != want:
                    raise ValueError(f"PoseConfig.lwpr.{f}={kw[f]!r}: the task has {want} "
                                     f"({'pose coordinates' if f == 'n_in' else 'joints'})")
            kw = {k: _as_tuple(v) if isinstance(v, Sequence) and not isinstance(v, str) else v
                  for k, v in kw.items()}
            try:
                lc = dataclasses.replace(experiment_lwpr(n), **kw)
            except (TypeError, ValueError) as e:
                raise ValueError(f"PoseConfig.lwpr={self.lwpr!r}: {e}") from e
        elif not isinstance(lc, lwpr.LWPRConfig):
            bad("lwpr", "must be an LWPRConfig or a mapping of its fields")
        if (lc.n_in, lc.n_out) != (N_IN, n):
            lc = dataclasses.replace(lc, n_in=N_IN, n_out=n)
        object.__setattr__(self, "lwpr", lc)

    def arm_model(self) -> arm_lib.Arm:
        """The nominal arm (cached)."""
        return _load_arm(self.arm, self.limits, self.wrap, self.precision)

    def changed_arm(self) -> arm_lib.Arm:
        """The arm after the hardware change (the nominal one without a change)."""
        if self.change == "none":
            return self.arm_model()
        return _load_arm(self.arm, self.limits, self.wrap, self.precision, self.change,
                         float(self.change_value))

    def learner_config(self, execution: lwpr.Execution | None = None) -> learner.LWPRLearner:
        """The learner of this experiment (jlearn.learner interface), executing as
        `execution` (default: as one run in its own loop, `lanes.execution`)."""
        return learner.LWPRLearner(self.lwpr, cutoff=self.cutoff,
                                   execution=lanes_lib.execution("loop") if execution is None else execution)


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


class _State(NamedTuple):
    """Loop carry of one run; one iteration = one movement."""

    t: jax.Array
    phase: jax.Array
    pre: jax.Array
    q_init: jax.Array
    k_pre: jax.Array
    q0: jax.Array
    lms: lm.LMState
    J: jax.Array  # (6, n) estimate of dx/dq
    probes: jax.Array  # (n, 6) measured poses of the probes
    fd_done: jax.Array
    variant: jax.Array  # index in reach.SHARED (-1: none), read by the shared program only
    moves_t: jax.Array
    probes_t: jax.Array
    m: jax.Array
    n_upd: jax.Array
    model: Any
    sigma: jax.Array
    k_noise: jax.Array
    targets: jax.Array
    ref_R: jax.Array
    out_moves: jax.Array
    out_probes: jax.Array
    out_pe: jax.Array
    out_ae: jax.Array
    out_tpe: jax.Array
    out_tae: jax.Array
    out_reached: jax.Array
    out_upd: jax.Array
    out_rfs: jax.Array
    out_q: jax.Array
    out_overflow: jax.Array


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


def _keys(key):
    """Fixed folds of the run key: common random numbers across methods and sigmas."""
    return jax.random.fold_in(key, 0), jax.random.fold_in(key, 1), jax.random.fold_in(key, 2)


def _site(cfg: PoseConfig, t, q):
    """(pos, rot, jac_pos, jac_rot) of the tool on the arm in place at target t: the
    changed arm from change_at on. Both arms are constants of the program."""
    k = arm_lib.kinematics(cfg.arm_model(), q)
    if cfg.change == "none":
        return k
    k2 = arm_lib.kinematics(cfg.changed_arm(), q)
    after = t >= cfg.change_at
    return jax.tree.map(lambda b, c: jnp.where(after, b, c), k2, k)


def _errors(cfg: PoseConfig, x, x_d):
    dp, ang = arm_lib.pose_error(x, x_d, cfg.rot_scale)
    return dp, ang


def _within(cfg: PoseConfig, dp, ang):
    return (dp <= cfg.tol) & (ang <= cfg.tol_angle)


def ascend(cfg: PoseConfig, model, x_d):
    """Initial-solution input x_t of the integrated method (eq. 6-7): the planar
    protocol's ascent on the learner's log readiness (`jlearn.reach.ascend`: level
    steps from x_d until log w_cut, then bisection onto the level set), in the 6-D
    chart of measured poses."""
    return reach.ascend(cfg, model, x_d)


def model_jacobian(cfg: PoseConfig, model, x):
    """(J = pinv(G) (6, n), has): G = dq/dx of the learnt inverse at x, so J G = I on
    G's range; has: the model has a Jacobian at x (readiness > cutoff, learners.md)."""
    lc = cfg.learner_config()
    _, G = learner.jacobian(lc, model, x)
    has = learner.readiness(lc, model, x) > cfg.cutoff
    return jnp.linalg.pinv(G), has


def _setup(cfg: PoseConfig, model, q_arm, x_arm, x_d, v=None):
    """Start a target from wherever the arm is: (phase, q0, LM state); the planar
    protocol's rule (lm and naive without a prediction: LM from here; naive: q0 =
    model(x_d) where readiness > w_cut; integrated: q0 = model(ascend(x_d))). v: the
    variant, cfg's (None) or a traced index in reach.SHARED."""
    v = cfg.variant if v is None else v
    a = cfg.arm_model()
    lms = lm.init(q_arm, x_d - x_arm, cfg.lam0)
    here = _within(cfg, *_errors(cfg, x_arm, x_d))
    probe0 = jnp.where(here, _INIT, 1).astype(jnp.int32)
    if v == "lm":
        return probe0, q_arm, lms
    lc = cfg.learner_config()

    def naive():
        predicts = learner.readiness(lc, model, x_d) > cfg.w_cut
        q_pred = arm_lib.wrap(a, learner.predict(lc, model, x_d)[0])
        phase = jnp.where(predicts, _INIT, probe0).astype(jnp.int32)
        return phase, jnp.where(predicts, q_pred, q_arm), lms

    def integrated():
        x_t = ascend(cfg, model, x_d)
        q0 = arm_lib.wrap(a, learner.predict(lc, model, x_t)[0])
        return jnp.asarray(_INIT, jnp.int32), q0, lms

    return reach.branch(v, {n: integrated for n in JACOBIANS} | {"naive": naive})


def _init(cfg: PoseConfig, key, sigma, variant=None) -> _State:
    """Draws of one run: the initial training set (its movements are the first, uncounted
    iterations of the loop) and the targets. variant: the traced index in reach.SHARED
    that the shared program reads (None: cfg's own)."""
    a = cfg.arm_model()
    n, dt = a.n_joints, cfg.dtype
    sigma = jnp.asarray(sigma, dt)
    k_init, k_targets, k_noise = _keys(key)
    ref_R = reference_orientation(cfg)
    q_init = (jnp.asarray(cfg.init_center, dt) + cfg.init_halfwidth
              * jax.random.uniform(jax.random.fold_in(k_init, 0), (cfg.n_init, n), dt, -1.0, 1.0))
    targets, _, _ = make_targets(cfg, k_targets, ref_R)
    model = learner.init(cfg.learner_config(), k_init) if cfg.learns else None
    T = cfg.n_targets
    zq = jnp.zeros((n,), dt)
    return _State(
        t=jnp.asarray(0, jnp.int32), phase=jnp.asarray(_PRE, jnp.int32),
        pre=jnp.asarray(0, jnp.int32), q_init=q_init, k_pre=jax.random.fold_in(k_init, 1),
        q0=zq, lms=lm.init(zq, jnp.zeros((N_IN,), dt), cfg.lam0),
        J=jnp.zeros((N_IN, n), dt), probes=jnp.zeros((n, N_IN), dt),
        fd_done=jnp.asarray(False),
        variant=jnp.asarray(cfg.variant_index() if variant is None else variant, jnp.int32),
        moves_t=jnp.asarray(0, jnp.int32),
        probes_t=jnp.asarray(0, jnp.int32), m=jnp.asarray(0, jnp.int32),
        n_upd=jnp.asarray(0, jnp.int32), model=model, sigma=sigma, k_noise=k_noise,
        targets=targets, ref_R=ref_R,
        out_moves=jnp.zeros((T,), jnp.int32), out_probes=jnp.zeros((T,), jnp.int32),
        out_pe=jnp.zeros((T,), dt), out_ae=jnp.zeros((T,), dt), out_tpe=jnp.zeros((T,), dt),
        out_tae=jnp.zeros((T,), dt), out_reached=jnp.zeros((T,), bool),
        out_upd=jnp.zeros((T,), jnp.int32), out_rfs=jnp.zeros((T,), jnp.int32),
        out_q=jnp.zeros((T, n), dt), out_overflow=jnp.asarray(0, jnp.int32))


def _move(cfg: PoseConfig, s: _State, ex: lwpr.Execution | None = None, shared: bool = False):
    """One arm movement: command, measure, train, LM bookkeeping. Returns (state, go, q,
    x) with go where a target is done (or the initial set ends) and the next one needs
    `_start`; phase, q0 and lms are as if go were false. ex: how the learner's update
    executes (`PoseConfig.learner_config`); shared: the variant is the state's."""
    a = cfg.arm_model()
    n = a.n_joints
    T = cfg.n_targets
    x_d = s.targets[jnp.minimum(s.t, T - 1)]
    is_pre = s.phase == _PRE
    last_pre = is_pre & (s.pre >= cfg.n_init - 1)
    is_init = s.phase == _INIT
    is_probe = (s.phase >= 1) & (s.phase <= n)
    is_trial = s.phase == n + 1
    j = jnp.clip(s.phase - 1, 0, n - 1)

    q_probe = lm.fd_probes(s.lms.q, cfg.fd_h)[j]
    q_trial = lm.propose(s.lms, s.J, cfg.damping)
    q_pre = s.q_init[jnp.clip(s.pre, 0, cfg.n_init - 1)]
    q_raw = jnp.where(is_pre, q_pre, jnp.where(is_init, s.q0, jnp.where(is_probe, q_probe, q_trial)))
    q = arm_lib.wrap(a, q_raw)

    # Move and measure: noise of the initial set by its own index, else by the run's
    # movement count (common random numbers across methods).
    k = _site(cfg, s.t, q)
    nkey = jnp.where(is_pre, jax.random.fold_in(s.k_pre, s.pre), jax.random.fold_in(s.k_noise, s.m))
    p_m, R_m = arm_lib.add_pose_noise(k.pos, k.rot, nkey, s.sigma, s.sigma / cfg.rot_scale)
    x = arm_lib.pose_of(p_m, R_m, s.ref_R, cfg.rot_scale)
    x_true = arm_lib.pose_of(k.pos, k.rot, s.ref_R, cfg.rot_scale)
    r = x_d - x
    dp, ang = _errors(cfg, x, x_d)
    ok = _within(cfg, dp, ang)

    lc = cfg.learner_config(ex)
    if cfg.learns:
        model, _ = learner.update(lc, s.model, x, q)
        n_upd = s.n_upd + 1
    else:
        model, n_upd = s.model, s.n_upd

    x_acc = x_d - s.lms.r
    lms_acc, accepted = lm.accept(s.lms, q, r)
    lms = jax.tree.map(lambda i, t_, o: jnp.where(is_init, i, jnp.where(is_trial, t_, o)),
                       lm.init(q, r, cfg.lam0), lms_acc, s.lms)
    accepted = is_trial & accepted
    rejected = is_trial & ~accepted
    probes = s.probes.at[j].set(jnp.where(is_probe, x, s.probes[j]))
    last_probe = is_probe & (j == n - 1)

    trial = jnp.asarray(n + 1, jnp.int32)
    nxt_probe = jnp.where(last_probe, trial, s.phase + 1).astype(jnp.int32)
    J_probe = jnp.where(last_probe, lm.fd_jacobian(x_acc, probes, cfg.fd_h), s.J)
    after_probe = jnp.where(is_probe, nxt_probe, trial)
    mv = reach.Movement(is_init, is_trial, accepted, rejected, last_probe, J_probe, after_probe,
                        trial, lms)
    J, phase, fd_done, lms = reach.branch(
        s.variant if shared else cfg.variant,
        reach.jacobian_rules(
            cfg, s, mv,
            # arm.pose_jacobian's rows from this movement's kinematics pass
            lambda: jnp.concatenate(
                [k.jac_pos, cfg.rot_scale * (_log_jac_ref(s.ref_R, k.rot) @ k.jac_rot)], axis=0),
            lambda: model_jacobian(cfg, model, x),
            lambda J: lm.broyden(J, q - s.lms.q, x - x_acc)))
    phase = jnp.asarray(phase, jnp.int32)

    # Target bookkeeping; a finished run (t == T) records nothing more.
    moves_t = jnp.where(is_pre, s.moves_t, s.moves_t + 1)
    probes_t = jnp.where(is_probe, s.probes_t + 1, s.probes_t)
    t = s.t
    done = (ok | (moves_t >= cfg.max_moves)) & (t < T) & ~is_pre
    tc = jnp.minimum(t, T - 1)

    def rec(buf, v):
        return buf.at[t].set(jnp.where(done, v, buf[tc]), mode="drop")

    tdp, tang = _errors(cfg, x_true, x_d)
    if cfg.learns:
        n_rfs = learner.size(lc, model)
        n_over = learner.overflow(lc, model)
    else:
        n_rfs = n_over = jnp.asarray(0, jnp.int32)
    out = dict(
        out_overflow=jnp.where(done & (t == T - 1), n_over, s.out_overflow),
        out_moves=rec(s.out_moves, moves_t), out_probes=rec(s.out_probes, probes_t),
        out_pe=rec(s.out_pe, dp), out_ae=rec(s.out_ae, ang), out_tpe=rec(s.out_tpe, tdp),
        out_tae=rec(s.out_tae, tang), out_reached=rec(s.out_reached, ok),
        out_upd=rec(s.out_upd, n_upd), out_rfs=rec(s.out_rfs, n_rfs), out_q=rec(s.out_q, q))

    go = done | last_pre
    phase = jnp.where(is_pre, _PRE, phase)
    s = s._replace(
        t=jnp.where(done, t + 1, t).astype(jnp.int32), phase=phase.astype(jnp.int32),
        pre=jnp.where(is_pre, s.pre + 1, s.pre).astype(jnp.int32), lms=lms, J=J,
        probes=probes, fd_done=jnp.where(go, False, fd_done),
        moves_t=jnp.where(go, 0, moves_t).astype(jnp.int32),
        probes_t=jnp.where(go, 0, probes_t).astype(jnp.int32),
        m=jnp.where(is_pre, s.m, s.m + 1).astype(jnp.int32), n_upd=n_upd, model=model, **out)
    return s, go, q, x


def _log_jac_ref(ref_R, rot):
    """d r / d w for r = log(ref_R^T rot) and a world-frame turn w (arm.pose_jacobian)."""
    return so3.log_jacobian(so3.log(ref_R.T @ rot)) @ ref_R.T


def _start(cfg: PoseConfig, s: _State, go, q, x, shared: bool = False):
    T = cfg.n_targets
    ph, q0, lms = _setup(cfg, s.model, q, x, s.targets[jnp.minimum(s.t, T - 1)],
                         s.variant if shared else None)

    def sel(new, old):
        return jnp.where(go, new, old)

    return sel(ph, s.phase).astype(jnp.int32), sel(q0, s.q0), jax.tree.map(sel, lms, s.lms)


def _parts(cfg: PoseConfig, ex: lwpr.Execution, shared: bool = False):
    """The two halves of `_step` for one run, the learner executing as ex (shared: the
    variant is the state's)."""
    return (functools.partial(_move, cfg, ex=ex, shared=shared),
            functools.partial(_start, cfg, shared=shared))


def _step(cfg: PoseConfig, s: _State, shared: bool = False) -> _State:
    return lanes_lib.move_then_start(*_parts(cfg, lanes_lib.execution("loop"), shared), s)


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
        ok0 = _within(cfg, *_errors(cfg, arm_lib.pose_of(k0.pos, k0.rot, ref_R, cfg.rot_scale), x_d))

        def body(c):
            q, i, _ = c
            r = ik.dls_ik(a, q, x_d, ref_R, cfg.rot_scale, damping=cfg.oracle_damping, iterations=1)
            return r.q, i + 1, _within(cfg, r.position_error, r.angle_error)

        qf, i, ok = jax.lax.while_loop(lambda c: (c[1] < cap) & ~c[2], body,
                                       (q, jnp.asarray(0, jnp.int32), ok0))
        kk = _site(cfg, t, qf)
        dp, ang = _errors(cfg, arm_lib.pose_of(kk.pos, kk.rot, ref_R, cfg.rot_scale), x_d)
        iters = jnp.where(ok, i, cap).astype(jnp.int32)
        return qf, (iters, _within(cfg, dp, ang), dp, ang)

    _, out = jax.lax.scan(one, q_start, (jnp.arange(T), targets))
    return out


def _result(cfg: PoseConfig, s: _State, key) -> PoseResult:
    _, k_targets, _ = _keys(key)
    targets, q_t, cluster = make_targets(cfg, k_targets, s.ref_R)
    q_start = arm_lib.wrap(cfg.arm_model(), jnp.asarray(cfg.init_center, cfg.dtype))
    oi, orch, ope, oae = oracle(cfg, targets, q_start, s.ref_R)
    return PoseResult(
        moves=s.out_moves, probes=s.out_probes, pos_error=s.out_pe, ang_error=s.out_ae,
        true_pos_error=s.out_tpe, true_ang_error=s.out_tae, reached=s.out_reached,
        n_updates=s.out_upd, n_rfs=s.out_rfs, q_final=s.out_q, targets=s.targets, q_targets=q_t,
        cluster=cluster, n_overflow=s.out_overflow, oracle_iters=oi, oracle_reached=orch,
        oracle_pos_error=ope, oracle_ang_error=oae)


def _check_sigma(sigma):
    try:
        v = np.asarray(sigma, dtype=float)
    except (TypeError, jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"sigma={sigma!r}: noise levels must be finite and >= 0")


def _check_cfg(cfg):
    if not isinstance(cfg, PoseConfig):
        raise ValueError(f"cfg={cfg!r}: must be a reach_pose.PoseConfig")


@functools.partial(jax.jit, static_argnums=0)
def _run_jit(cfg: PoseConfig, key, sigma, variant=None) -> PoseResult:
    s = _init(cfg, key, sigma, variant)
    step = functools.partial(_step, cfg, shared=variant is not None)
    s = jax.lax.while_loop(lambda s: s.t < cfg.n_targets, step, s)
    return _result(cfg, s, key)


def run(cfg: PoseConfig, key, sigma) -> PoseResult:
    """One run of the pose protocol: per-target arrays in visiting order, in cfg.precision."""
    _check_cfg(cfg)
    _check_sigma(sigma)
    with cfg.precision_scope():
        pcfg, variant = cfg.program("loop")
        return _run_jit(pcfg, key, sigma, variant)


CHUNK_MOVES = 256


@programs.jit(static_argnums=0)
def _batch_init(cfg: PoseConfig, keys, sigmas, variant=None) -> _State:
    init = functools.partial(_init, cfg, variant=variant)
    return jax.vmap(jax.vmap(init, in_axes=(0, None)), in_axes=(None, 0))(keys, sigmas)


@programs.jit(static_argnums=(0, 3, 4))
def _advance(cfg: PoseConfig, k, s: _State, lanes: str = "vmap", shared: bool = False):
    """Up to k movements of every lane (fewer if all finish first): (state, targets done
    by the slowest lane). lanes: "vmap" (lockstep) or "loop" (each lane its own loop;
    jlearn.lanes). A finished lane records nothing more, so the result does not depend
    on how the loop is cut into chunks. shared: the program is the shared one, reading the
    variant from the state (`ProtocolConfig.program` gave a variant)."""
    T = cfg.n_targets
    s = lanes_lib.advance(lambda ex: _parts(cfg, ex, shared), lanes, lambda st: st.t < T, k, s)
    return s, jnp.min(s.t)


@programs.jit(static_argnums=0)
def _batch_result(cfg: PoseConfig, s: _State, keys) -> PoseResult:
    S = s.t.shape[0]
    kk = jnp.broadcast_to(keys[None], (S,) + keys.shape)
    return lanes_lib.over(functools.partial(_result, cfg))(s, kk)


def run_batch(cfg: PoseConfig, keys, sigmas, progress: Callable[[int, int], None] | None = None,
              chunk: int = CHUNK_MOVES, lanes: str = "auto") -> PoseResult:
    """Runs for every (sigma, key): PoseResult with leading axes (S, R), on the host.

    The host drives the batched movement loop in compiled chunks of up to `chunk`
    movements of every lane (sigma and chunk traced: new noise levels do not recompile;
    executables kept by jlearn.programs; looped lanes on a CPU split over its cores,
    lanes.drive); progress(targets_done_min, targets_total) is called between chunks and
    at the end.
    lanes: "vmap" (lockstep), "loop" (one loop per lane) or "auto" (loop for the learning
    methods on a CPU; jlearn.lanes).
    """
    _check_cfg(cfg)
    lanes_lib.check(lanes)
    _check_sigma(sigmas)
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk={chunk!r}: must be an integer >= 1 (movements per compiled chunk)")
    T = cfg.n_targets
    with cfg.precision_scope():
        sigmas = jnp.asarray(sigmas, cfg.dtype).reshape(-1)
        keys = keys if isinstance(keys, jax.Array) else jnp.asarray(keys)
        mode = lanes_lib.resolve(lanes, cfg.learns)
        cfg, variant = cfg.program(mode)
        shared = variant is not None
    out = lanes_lib.drive(
        lambda ks, sg: _batch_init(cfg, ks, sg, variant),
        lambda k, s: _advance(cfg, k, s, mode, shared),
        lambda s, ks: _batch_result(cfg, s, ks), keys, sigmas, T, chunk, progress,
        parts=lanes_lib.host_parts(mode, keys.shape[0]), scope=cfg.precision_scope)
    return PoseResult(*(np.asarray(v) for v in out))
