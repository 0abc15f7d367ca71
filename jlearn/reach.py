"""The reaching experiment: learning inverse kinematics by exploration.

Sections 3.1 and 4.1 of the chapter; protocol, methods and every default in
docs/reach-protocol.md. A run is a pure function of (static `ReachConfig`,
PRNG key, noise sigma). One loop iteration is one arm movement for every
method: a small state machine says whether the movement is the initial
guess, a finite-difference probe of joint j, or a Levenberg-Marquardt trial,
and the target index advances when the target is reached or its movement
cap is hit. `run_batch` runs seeds x noise levels as one batch (sigma
traced), its movement loop driven from the host in compiled chunks, and
spreads the run axis over all local devices when there are several. A run
computes in `ReachConfig.precision` (float64 by default) whatever the
caller's x64 flag. The learnt model is reached through the learner
interface only (jlearn.learner, docs/learners.md): `ReachConfig.learner`
picks LWPR (the chapter's) or an online MLP. Runs in their own loops (`run`,
lanes="loop") of the variants in `SHARED` go through one compiled program
whose variant is a traced index, so a sweep over them compiles it once.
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
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jlearn import arm as arm_lib
from jlearn import lanes as lanes_lib
from jlearn import learner as learner_lib
from jlearn import lm
from jlearn import lwpr
from jlearn import mlp
from jlearn import programs

METHODS = ("lm", "naive", "integrated")
LEARNERS = ("lwpr", "mlp")
JACOBIANS = ("hybrid", "hybrid_once", "model", "broyden", "true")
DAMPINGS = ("diag", "levenberg")
# The learning variants that share one compiled program where runs advance in their own
# loops (`run`, lanes="loop"): the variant is then a traced index (the state's `variant`)
# and each movement takes its branch, so the default sweep compiles the four of them once.
# Configs that differ only in method and jacobian then make the same program.
SHARED = ("naive", "hybrid", "hybrid_once", "model")

# Phases of the per-target state machine (n = number of joints):
# PRE (-1): a movement of the initial training set (not counted); INIT (0):
# move to the initial guess q0; PROBE j (1..n): forward-difference probe of
# joint j around the last accepted configuration; TRIAL (n+1).
_PRE = -1
_INIT = 0


def _as_tuple(v):
    """Hydra hands lists (ListConfig); a frozen, hashable config needs tuples."""
    if isinstance(v, (str, bytes)) or not isinstance(v, Sequence):
        try:
            return tuple(float(e) for e in v)  # e.g. numpy arrays
        except TypeError:
            return v
    return tuple(float(e) for e in v)


def _nested_value(default, v):
    """A nested config's value as Hydra hands it: a sequence becomes a tuple,
    of ints where the default is a tuple of ints (layer widths), else of
    floats (scales)."""
    if isinstance(v, (str, bytes)) or not isinstance(v, Sequence):
        return v
    if isinstance(default, tuple) and default and all(isinstance(e, int) for e in default):
        return tuple(int(e) if float(e).is_integer() else e for e in v)
    return _as_tuple(v)


PRECISIONS = ("float64", "float32")
WRAPS = arm_lib.WRAPS


@functools.lru_cache(maxsize=None)
def _load_arm(name: str, limits, wrap: str, precision: str):
    """Arms are data (MJCF); loaded once per (name, limits, wrap, precision),
    with the MJX model arrays in the run's float dtype."""
    with jax.enable_x64(precision == "float64"):
        return arm_lib.load(name, limits=limits, wrap=wrap)


def _n_joints(a) -> int:
    return int(a.n_joints) if hasattr(a, "n_joints") else int(arm_lib.n_joints(a))


N_IN = 2  # the learner's input: the measured tip position (x, y)


def experiment_lwpr(n_out: int = 3) -> lwpr.LWPRConfig:
    """The experiment's LWPR settings (reach-protocol.md, "LWPR settings").

    Input: measured tip position (norm_in 15 dm, the reach diameter); output:
    the n_out wrapped joint angles (norm_out 1).
    """
    return lwpr.LWPRConfig(
        n_in=N_IN, n_out=n_out, max_rfs=128, init_D=400.0, init_alpha=50.0, w_gen=0.2,
        diag_only=True, meta=False, norm_in=15.0, norm_out=1.0, update_D=True)


def experiment_mlp(n_out: int = 3) -> mlp.MLPConfig:
    """The experiment's MLP settings (docs/learners.md, "The MLP in the reaching
    experiment").

    The same input and output as LWPR (norm_in 15 dm, norm_out 1) and the
    readiness width of a fresh LWPR RF (radius 0.05, init_D = 400), so that
    w_cut and cutoff keep their meaning. A narrower network and ensemble
    than the library's default (32 x 32 tanh, 2 members; 4 Adam steps per
    movement on minibatches of 32 from a window of 1024): at about a quarter
    of the default's cost it still learns, which lets a 100-run comparison
    run on a CPU.
    """
    return mlp.MLPConfig(
        n_in=N_IN, n_out=n_out, hidden=(32, 32), activation="tanh", optimizer="adam",
        learning_rate=3e-3, steps_per_sample=4, window=1024, batch=32, ensemble=2,
        norm_in=15.0, norm_out=1.0, radius=0.05)


# Nested learner configs: field -> (class, the experiment's defaults of n_out).
_NESTED = {"lwpr": (lwpr.LWPRConfig, experiment_lwpr), "mlp": (mlp.MLPConfig, experiment_mlp)}


class ProtocolConfig:
    """What a reaching protocol's config derives from its fields (cluster_angles,
    n_per_cluster, method, precision); shared by ReachConfig and reach_pose.PoseConfig."""

    @property
    def n_clusters(self) -> int:
        return len(self.cluster_angles)

    @property
    def n_targets(self) -> int:
        return self.n_clusters * self.n_per_cluster

    @property
    def learns(self) -> bool:
        return self.method != "lm"

    @property
    def dtype(self):
        """The run's float dtype (`precision`)."""
        return jnp.dtype(self.precision)

    def precision_scope(self):
        """Context of the run's float dtype: JAX's x64 flag set from `precision` for
        tracing, compiling and running (the flag is part of jit's cache key)."""
        return jax.enable_x64(self.precision == "float64")

    @property
    def variant(self) -> str:
        """"lm", "naive" or the integrated method's jacobian kind."""
        return self.jacobian if self.method == "integrated" else self.method

    def variant_index(self) -> int:
        """The variant's index in SHARED, -1 for one that compiles a program of its own."""
        return SHARED.index(self.variant) if self.variant in SHARED else -1

    def shared_config(self):
        """The config the shared program is compiled for: this one with method and
        jacobian set to one value for every variant in SHARED (itself for the others)."""
        if self.variant_index() < 0:
            return self
        return dataclasses.replace(self, method="integrated", jacobian=SHARED[1])

    def program(self, mode: str):
        """(config, variant) that the programs of a run advancing in `mode` are compiled
        and called with: the shared config and the traced variant index for a SHARED
        variant in its own loop ("loop"), else this config and None (its own program)."""
        if mode == "loop" and self.variant_index() >= 0:
            return self.shared_config(), jnp.asarray(self.variant_index(), jnp.int32)
        return self, None


@dataclasses.dataclass(frozen=True)
class ReachConfig(ProtocolConfig):
    """Static configuration of one reaching run (docs/reach-protocol.md).

    Every protocol value is a field with the document's default. Distances
    in dm, angles of joints in rad, cluster directions in degrees.
    `learner` picks the learnt model: "lwpr" (the chapter's) or "mlp" (an
    online network, docs/learners.md). `lwpr` and `mlp` are their
    configurations (an LWPRConfig / MLPConfig, or a mapping of its fields
    over the experiment's defaults); their n_in and n_out are set from the
    task (2 inputs, one output per joint of the arm). `w_cut` and `cutoff`
    are thresholds on the learner's readiness (eq. 7) for either learner.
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

    def __post_init__(self):
        for f in ("init_center", "cluster_angles", "cluster_radius"):
            object.__setattr__(self, f, _as_tuple(getattr(self, f)))
        if isinstance(self.limits, Sequence) and not isinstance(self.limits, str):
            object.__setattr__(self, "limits", _as_tuple(self.limits))

        def bad(field, why):
            raise ValueError(f"ReachConfig.{field}={getattr(self, field)!r}: {why}")

        if self.method not in METHODS:
            bad("method", f"unknown method, expected one of {METHODS}")
        if self.jacobian not in JACOBIANS:
            bad("jacobian", f"unknown jacobian kind, expected one of {JACOBIANS}")
        if self.damping not in DAMPINGS:
            bad("damping", f"unknown damping, expected one of {DAMPINGS}")
        if self.precision not in PRECISIONS:
            bad("precision", f"unknown precision, expected one of {PRECISIONS}")
        if self.wrap not in WRAPS:
            bad("wrap", f"unknown joint wrapping, expected one of {WRAPS}")
        if self.learner not in LEARNERS:
            bad("learner", f"unknown learner, expected one of {LEARNERS}")
        for f in ("tol", "fd_h", "lam0"):
            v = getattr(self, f)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(f, "must be a finite number > 0")
        for f in ("init_halfwidth", "cluster_jitter", "disc_radius", "cutoff"):
            v = getattr(self, f)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                bad(f, "must be a finite number >= 0")
        if not (0 < self.w_cut < 1):
            bad("w_cut", "must lie in (0, 1)")
        if not self.cutoff < 1:
            bad("cutoff", "must lie in [0, 1)")
        for f, lo in (("max_moves", 1), ("n_per_cluster", 1), ("n_init", 0),
                      ("ascent_steps", 0), ("bisect_steps", 0)):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                bad(f, f"must be an integer >= {lo}")
        if len(self.cluster_angles) < 1:
            bad("cluster_angles", "needs at least one cluster")
        if len(self.cluster_radius) != 2 or not (0 <= self.cluster_radius[0] <= self.cluster_radius[1]):
            bad("cluster_radius", "must be (min, max) with 0 <= min <= max")
        try:
            a = _load_arm(self.arm, self.limits, self.wrap, self.precision)
        except (ValueError, FileNotFoundError, KeyError) as e:
            raise ValueError(f"ReachConfig.arm={self.arm!r} / limits={self.limits!r}: {e}") from e
        n = _n_joints(a)
        if len(self.init_center) != n:
            bad("init_center", f"needs one angle per joint ({n})")
        reach = float(arm_lib.reach_radius(a))
        far = self.cluster_radius[1] + self.disc_radius
        if far > reach:
            bad("cluster_radius", f"with disc_radius={self.disc_radius} puts targets up to {far} dm "
                f"from the base, outside the arm's reach of {reach} dm")
        for name, (cls, defaults) in _NESTED.items():
            object.__setattr__(self, name, self._nested(name, cls, defaults, n))

    def _nested(self, name, cls, defaults, n):
        """Field `name` as a `cls` with the task's n_in and n_out (a mapping:
        its fields over the experiment's defaults)."""
        lc = getattr(self, name)
        if isinstance(lc, Mapping):  # e.g. Hydra's group: fields over the experiment's defaults
            kw = dict(lc)
            for f, want in (("n_in", N_IN), ("n_out", n)):
                if f in kw and kw[f] != want:
                    raise ValueError(f"ReachConfig.{name}.{f}={kw[f]!r}: the task has {want} "
                                     f"({'tip coordinates' if f == 'n_in' else 'joints'})")
            base = defaults(n)
            try:
                kw = {k: _nested_value(getattr(base, k, None), v) for k, v in kw.items()}
                lc = dataclasses.replace(base, **kw)
            except (TypeError, ValueError) as e:
                raise ValueError(f"ReachConfig.{name}={getattr(self, name)!r}: {e}") from e
        elif not isinstance(lc, cls):
            raise ValueError(f"ReachConfig.{name}={lc!r}: must be a {cls.__name__} or a mapping "
                             "of its fields")
        if (lc.n_in, lc.n_out) != (N_IN, n):
            lc = dataclasses.replace(lc, n_in=N_IN, n_out=n)
        return lc

    def arm_model(self):
        """The simulated arm (cached), its model arrays in the run's dtype."""
        return _load_arm(self.arm, self.limits, self.wrap, self.precision)

    def lwpr_config(self) -> lwpr.LWPRConfig:
        """The LWPR configuration of this experiment."""
        return self.lwpr

    def learner_config(self, execution: lwpr.Execution | None = None):
        """The static config of the learner interface (jlearn.learner) that
        the protocol calls: LWPR with this experiment's cutoff, executing as
        `execution` (default: as one run in its own loop, `lanes.execution`),
        or the MLP."""
        if self.learner == "mlp":
            return self.mlp
        return learner_lib.LWPRLearner(self.lwpr, self.cutoff,
                                       lanes_lib.execution("loop") if execution is None else execution)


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


class _State(NamedTuple):
    """Loop carry of one run; one iteration = one movement."""

    t: jax.Array  # current target index (T when done)
    phase: jax.Array  # PRE (-1), INIT, PROBE j (1..n), TRIAL (n+1)
    pre: jax.Array  # index of the next initial-set movement
    q_init: jax.Array  # (n_init, n) initial training configurations
    k_pre: jax.Array  # noise key of the initial set
    q0: jax.Array  # initial guess commanded in INIT
    lms: lm.LMState  # last accepted configuration, residual, damping
    J: jax.Array  # current estimate of dx/dq (2, n)
    probes: jax.Array  # measured positions of the probes (n, 2)
    fd_done: jax.Array  # hybrid: the target had a rejected trial (hybrid_once: its FD estimate made)
    variant: jax.Array  # index in SHARED (-1: none), read by the shared program only
    moves_t: jax.Array  # movements on the current target
    m: jax.Array  # counted movements of the run (indexes the noise)
    n_upd: jax.Array
    model: Any  # the learner's state (None for lm)
    sigma: jax.Array
    k_noise: jax.Array
    targets: jax.Array
    out_moves: jax.Array
    out_error: jax.Array
    out_true: jax.Array
    out_reached: jax.Array
    out_upd: jax.Array
    out_rfs: jax.Array
    out_overflow: jax.Array  # learner.overflow when the last target finished


def _float():
    return jnp.result_type(float)


def make_targets(cfg: ReachConfig, key):
    """Targets in visiting order and their cluster (protocol step 2-3).

    Cluster c's centre: angle cluster_angles[c] + U(-jitter, jitter) deg,
    radius U(cluster_radius); points uniform in a disc of disc_radius.
    Visiting order interleaves clusters: t = i * C + c.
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


def _keys(key):
    """Fixed folds of the run key: common random numbers across methods and sigmas."""
    return jax.random.fold_in(key, 0), jax.random.fold_in(key, 1), jax.random.fold_in(key, 2)


def _wrap_diff(a, dq):
    """Joint-space difference, continuous joints wrapped into [-pi, pi)."""
    return jnp.where(jnp.asarray(a.wraps), jnp.mod(dq + jnp.pi, 2 * jnp.pi) - jnp.pi, dq)


def _min_max_logw(lcfg, model, x):
    """The learner's log readiness at x: for LWPR log of min_d max_k w_dk(x)
    over trustworthy RFs (eq. 7); -inf where the model has nothing."""
    return learner_lib.log_readiness(lcfg, model, x)


_UNROLL_ASCENT = True  # straight-line ascent: fewer tiny loops per movement


def ascend(cfg: ReachConfig, model, x_d):
    """Initial-solution input x_t of the integrated method (eq. 6-7).

    Ascent in input space on the learner's log readiness f(x) (LWPR:
    min_d max_k log w_dk(x)) from x_d until f >= log w_cut. Each step is a gradient step whose length solves the
    linearised level equation f(x) + s |g|^2 = log w_cut + margin; on a
    Gaussian RF (concave quadratic f) this approaches the level set
    monotonically from outside. After at most ascent_steps steps, bisection
    between the last point below and the first point above the level set
    puts x_t on it (keeping f >= log w_cut). Returns x_d if it already
    qualifies, and the last point reached if no step crosses the level
    (or no RF is trustworthy).
    """
    lcfg = cfg.learner_config()
    L = jnp.log(jnp.asarray(cfg.w_cut, x_d.dtype))
    aim = L + 0.05
    f = functools.partial(_min_max_logw, lcfg, model)
    vg = jax.value_and_grad(f)
    max_step = float(np.max(lcfg.norm_in))

    def step(_, c):
        x, lo, hi, found = c
        fx, g = vg(x)
        now = fx >= L
        hi = jnp.where(now & ~found, x, hi)
        found = found | now
        gg = jnp.sum(g * g)
        ok = jnp.isfinite(fx) & (gg > 0) & jnp.all(jnp.isfinite(g))
        s = jnp.where(ok, (aim - fx) / jnp.where(ok, gg, 1.0), 0.0)
        dx = s * jnp.where(ok, g, 0.0)
        n = jnp.sqrt(jnp.sum(dx * dx))
        dx = jnp.where(n > max_step, dx * (max_step / jnp.maximum(n, 1e-30)), dx)
        lo = jnp.where(found, lo, x)
        x = jnp.where(found, x, x + dx)
        return x, lo, hi, found

    x, lo, hi, found = jax.lax.fori_loop(0, cfg.ascent_steps, step, (x_d, x_d, x_d, jnp.array(False)),
                                         unroll=_UNROLL_ASCENT)
    # The last step's landing point has not been tested yet.
    last_ok = ~found & (f(x) >= L)
    hi = jnp.where(last_ok, x, hi)
    found = found | last_ok

    def bisect(_, c):
        lo, hi = c
        mid = 0.5 * (lo + hi)
        up = f(mid) >= L
        return jnp.where(up, lo, mid), jnp.where(up, mid, hi)

    lo, hi = jax.lax.fori_loop(0, cfg.bisect_steps, bisect, (lo, hi), unroll=_UNROLL_ASCENT)
    return jnp.where(found, hi, x)


def _pinv_tall(G):
    """pinv of a tall (n, 2) matrix: (G^T G)^-1 G^T, closed-form 2x2 inverse.

    A (near) rank-deficient G is handled like pinv's cutoff: directions whose
    squared singular value is below 30 eps times the largest are dropped
    (eigen-decomposition of the 2x2 Gram matrix), so an all-zero G (no model
    there) gives J = 0.
    """
    A = G.T @ G
    a, b, d = A[0, 0], A[0, 1], A[1, 1]
    tr = a + d
    disc = jnp.sqrt(jnp.maximum(0.25 * (a - d) ** 2 + b * b, 0.0))
    l1, l2 = 0.5 * tr + disc, 0.5 * tr - disc  # eigenvalues, l1 >= l2
    eps = jnp.finfo(G.dtype).eps * max(G.shape) * 10
    # Eigenvector of l1: (b, l1 - a) or (l1 - d, b), whichever is better conditioned.
    v = jnp.where(jnp.abs(a - l1) < jnp.abs(d - l1), jnp.stack([l1 - d, b]), jnp.stack([b, l1 - a]))
    nv = jnp.sqrt(jnp.sum(v * v))
    v = jnp.where(nv > 0, v / jnp.where(nv > 0, nv, 1.0), jnp.array([1.0, 0.0], G.dtype))
    u = jnp.stack([-v[1], v[0]])
    keep1 = l1 > 0
    keep2 = l2 > eps * l1
    inv1 = jnp.where(keep1, 1.0 / jnp.where(keep1, l1, 1.0), 0.0)
    inv2 = jnp.where(keep2 & keep1, 1.0 / jnp.where(keep2 & keep1, l2, 1.0), 0.0)
    Ainv = inv1 * jnp.outer(v, v) + inv2 * jnp.outer(u, u)
    return Ainv @ G.T


def _has_jacobian(lcfg, cutoff, model, x):
    """Whether the model has a Jacobian at x: readiness > cutoff (LWPR: every
    output has a trustworthy RF with w > cutoff, the RFs that its Jacobian
    sums over)."""
    return learner_lib.readiness(lcfg, model, x) > cutoff


def _model_J(lcfg, model, x):
    """Model Jacobian for LM: J = pinv(G) with G = dq/dx of the learnt IK (so J G = I)."""
    _, G = learner_lib.jacobian(lcfg, model, x)
    return _pinv_tall(G)


class Movement(NamedTuple):
    """What a movement's LM bookkeeping says, for `jacobian_rules`."""

    is_init: jax.Array  # the movement went to the target's initial guess
    is_trial: jax.Array  # an LM trial
    accepted: jax.Array  # an accepted trial
    rejected: jax.Array  # a rejected trial
    last_probe: jax.Array  # the last forward-difference probe (its estimate complete)
    J_probe: jax.Array  # the FD estimate once its probes are in, else the current J
    after_probe: jax.Array  # the next phase of a probe (next probe or a trial), else a trial
    trial: jax.Array  # the TRIAL phase
    lms: lm.LMState  # LM after this movement


def jacobian_rules(cfg: ProtocolConfig, s, mv: Movement, true_J, model_J, broyden) -> dict:
    """{variant: rule() -> (J, phase, fd_done, lms)}: which Jacobian LM uses next and the
    next phase after a movement (reach-protocol.md, "Jacobians"); shared by the planar
    and the pose protocols. s: the run's state (its J, fd_done, lms before the movement);
    true_J() the arm's Jacobian here; model_J() -> (J, has_J), the model's Jacobian and
    whether it has one here (some trustworthy RF of every output above the cutoff);
    broyden(J) the rank-1 update of J by this trial."""
    probe1 = jnp.asarray(1, jnp.int32)
    new_point = mv.is_init | mv.accepted

    def fd_only():  # lm, naive
        return mv.J_probe, jnp.where(new_point, probe1, mv.after_probe), s.fd_done, mv.lms

    def true():
        return jnp.where(new_point, true_J(), s.J), mv.trial, s.fd_done, mv.lms

    def with_model(jk):
        """The model's Jacobian where it has one; elsewhere an FD estimate instead."""

        def rule():
            J_new, has_J = model_J()
            if jk == "model":
                want = new_point  # a new Jacobian at the new accepted configuration
            elif jk == "broyden":
                want = mv.is_init  # seed; trials update it (rank 1)
            elif jk == "hybrid":  # model until the first rejection, then lm's rule
                want = new_point & ~s.fd_done
            else:  # hybrid_once: model until the first rejection, then one FD estimate kept
                want = mv.is_init | (mv.accepted & ~s.fd_done)
            J = jnp.where(want & has_J, J_new, mv.J_probe)
            if jk == "broyden":
                J = jnp.where(mv.is_trial, broyden(s.J), J)
            phase = jnp.where(want & ~has_J, probe1, mv.after_probe).astype(jnp.int32)
            fd_done, lms = s.fd_done, mv.lms
            if jk in ("hybrid", "hybrid_once"):
                switch = mv.rejected & ~s.fd_done
                fresh = mv.accepted & s.fd_done if jk == "hybrid" else jnp.asarray(False)
                phase = jnp.where(switch | fresh, probe1, phase)
                fd_done = s.fd_done | switch
                if cfg.fd_lam_reset:
                    lam0 = jnp.asarray(cfg.lam0, lms.lam.dtype)
                    lms = lms._replace(lam=jnp.where(mv.last_probe, lam0, lms.lam))
            return J, phase, fd_done, lms

        return rule

    return {"lm": fd_only, "naive": fd_only, "true": true,
            **{jk: with_model(jk) for jk in ("hybrid", "hybrid_once", "model", "broyden")}}


def branch(v, table: dict, *args):
    """table[name](*args) for the variant v: a name (one variant compiled) or a traced
    index in SHARED (lax.switch over the table's branches, each SHARED name mapped to
    one of them)."""
    if isinstance(v, str):
        return table[v](*args)
    names = list(dict.fromkeys(table[n] for n in SHARED))
    idx = jnp.asarray([names.index(table[n]) for n in SHARED], jnp.int32)[v]
    return jax.lax.switch(idx, names, *args)


def _setup(cfg: ReachConfig, a, model, q_arm, x_arm, x_d, v=None):
    """Start a target from wherever the arm is: (phase, q0, LM state).

    lm, and naive where the model does not predict at x_d: LM from the current
    configuration and its last measurement (first movement: probe of joint 1;
    if that measurement is already within tol, the first movement re-commands
    the current configuration). naive where the model predicts (readiness
    > w_cut; LWPR: some trustworthy RF of every output has w > w_cut): q0 =
    model(x_d). integrated: q0 = model(x_t) with x_t from the ascent (eq. 6-7).
    """
    v = cfg.variant if v is None else v
    lms = lm.init(q_arm, x_d - x_arm, cfg.lam0)
    here = jnp.sqrt(jnp.sum((x_d - x_arm) ** 2)) <= cfg.tol
    probe0 = jnp.where(here, _INIT, 1).astype(jnp.int32)
    if v == "lm":
        return probe0, q_arm, lms
    lcfg = cfg.learner_config()

    def naive():
        w = jnp.exp(_min_max_logw(lcfg, model, x_d))
        predicts = w > cfg.w_cut
        q_pred = arm_lib.wrap(a, learner_lib.predict(lcfg, model, x_d)[0])
        phase = jnp.where(predicts, _INIT, probe0).astype(jnp.int32)
        return phase, jnp.where(predicts, q_pred, q_arm), lms

    def integrated():
        x_t = ascend(cfg, model, x_d)
        q0 = arm_lib.wrap(a, learner_lib.predict(lcfg, model, x_t)[0])
        return jnp.asarray(_INIT, jnp.int32), q0, lms

    table = {n: integrated for n in JACOBIANS} | {"naive": naive}
    return branch(v, table)


def _init(cfg: ReachConfig, key, sigma, variant=None) -> _State:
    """Draws of one run: initial training set (its movements are the first,
    uncounted iterations of the loop, protocol step 1) and targets. variant: the
    traced index in SHARED that the shared program reads (None: cfg's own)."""
    a = cfg.arm_model()
    n = _n_joints(a)
    dt = cfg.dtype
    sigma = jnp.asarray(sigma, dt)
    k_init, k_targets, k_noise = _keys(key)
    q_init = (jnp.asarray(cfg.init_center, dt)
              + cfg.init_halfwidth * jax.random.uniform(jax.random.fold_in(k_init, 0), (cfg.n_init, n), dt, -1.0, 1.0))
    k_pre = jax.random.fold_in(k_init, 1)
    targets, _ = make_targets(cfg, k_targets)
    if cfg.learns:
        model = learner_lib.init(cfg.learner_config(), jax.random.fold_in(key, 3))
    else:
        model = None
    zq = jnp.zeros((n,), dt)
    phase, q0, lms = jnp.asarray(_PRE, jnp.int32), zq, lm.init(zq, jnp.zeros((2,), dt), cfg.lam0)
    if cfg.n_init == 0:  # no initial set: start at the box centre, measured once
        q_arm = arm_lib.wrap(a, jnp.asarray(cfg.init_center, dt))
        x_arm = arm_lib.measure(a, q_arm, jax.random.fold_in(k_pre, 0), sigma)
        phase, q0, lms = _setup(cfg, a, model, q_arm, x_arm, targets[0], variant)
    T = cfg.n_targets
    variant = jnp.asarray(cfg.variant_index() if variant is None else variant, jnp.int32)
    return _State(
        t=jnp.asarray(0, jnp.int32), phase=phase, pre=jnp.asarray(0, jnp.int32),
        q_init=q_init if cfg.n_init > 0 else jnp.zeros((1, n), dt), k_pre=k_pre,
        q0=q0, lms=lms,
        J=jnp.zeros((2, n), dt), probes=jnp.zeros((n, 2), dt),
        fd_done=jnp.asarray(False), variant=variant, moves_t=jnp.asarray(0, jnp.int32),
        m=jnp.asarray(0, jnp.int32), n_upd=jnp.asarray(0, jnp.int32), model=model, sigma=sigma,
        k_noise=k_noise, targets=targets,
        out_moves=jnp.zeros((T,), jnp.int32), out_error=jnp.zeros((T,), dt),
        out_true=jnp.zeros((T,), dt), out_reached=jnp.zeros((T,), bool),
        out_upd=jnp.zeros((T,), jnp.int32), out_rfs=jnp.zeros((T,), jnp.int32),
        out_overflow=jnp.asarray(0, jnp.int32))


def _step(cfg: ReachConfig, s: _State, shared: bool = False) -> _State:
    """One arm movement: command, measure, train, LM bookkeeping, maybe next target.

    The initial training set goes through the same step (phase PRE: no LM,
    not counted), so the program holds one copy of the kinematics, the model
    update and the target setup. The setup of the next target (`_start`, with
    the integrated method's ascent) runs only when a target is done. shared:
    the variant is the state's (`SHARED`), not cfg's.
    """
    return lanes_lib.move_then_start(*_parts(cfg, lanes_lib.execution("loop"), shared), s)


def _parts(cfg: ReachConfig, ex: lwpr.Execution, shared: bool = False):
    """The two halves of `_step` for one run, the learner executing as ex."""
    return (functools.partial(_move, cfg, ex=ex, shared=shared),
            functools.partial(_start, cfg, shared=shared))


def _start(cfg: ReachConfig, s: _State, go, q, x, shared: bool = False):
    """(phase, q0, lms) after a movement: the next target's setup from the
    commanded q and measured x where go, else as they are."""
    a = cfg.arm_model()
    T = cfg.n_targets
    ph_n, q0_n, lms_n = _setup(cfg, a, s.model, q, x, s.targets[jnp.minimum(s.t, T - 1)],
                               s.variant if shared else None)
    sel = lambda new, old: jnp.where(go, new, old)  # noqa: E731
    return (sel(ph_n, s.phase).astype(jnp.int32), sel(q0_n, s.q0),
            jax.tree.map(sel, lms_n, s.lms))


def _move(cfg: ReachConfig, s: _State, ex: lwpr.Execution | None = None, shared: bool = False):
    """The movement part of `_step`: returns (state, go, q, x) with go true
    where a target is done (or the initial set ends) and the next one needs
    `_start`; phase, q0 and lms are as if go were false. ex: how the
    learner's update executes (`ReachConfig.learner_config`); shared: the
    variant is the state's."""
    a = cfg.arm_model()
    n = _n_joints(a)
    T = cfg.n_targets
    x_d = s.targets[jnp.minimum(s.t, T - 1)]
    is_pre = s.phase == _PRE
    last_pre = is_pre & (s.pre >= cfg.n_init - 1)
    is_init = s.phase == _INIT
    is_probe = (s.phase >= 1) & (s.phase <= n)
    is_trial = s.phase == n + 1
    j = jnp.clip(s.phase - 1, 0, n - 1)

    # The commanded configuration.
    q_probe = lm.fd_probes(s.lms.q, cfg.fd_h)[j]
    q_trial = lm.propose(s.lms, s.J, cfg.damping)
    q_pre = s.q_init[jnp.clip(s.pre, 0, s.q_init.shape[0] - 1)]
    q_raw = jnp.where(is_pre, q_pre, jnp.where(is_init, s.q0, jnp.where(is_probe, q_probe, q_trial)))
    q = arm_lib.wrap(a, q_raw)

    # Move and measure (noise indexed by the run's movement count; the
    # initial set by its own index).
    x_true = arm_lib.fk(a, q)
    noise = jnp.where(is_pre, jax.random.normal(jax.random.fold_in(s.k_pre, s.pre), x_true.shape, x_true.dtype),
                      jax.random.normal(jax.random.fold_in(s.k_noise, s.m), x_true.shape, x_true.dtype))
    x = x_true + jnp.asarray(s.sigma, x_true.dtype) * noise
    r = x_d - x
    err = jnp.sqrt(jnp.sum(r * r))

    # Every movement trains the model in the learning methods: (x_meas, q_cmd).
    if cfg.learns:
        lcfg = cfg.learner_config(ex)
        model, _ = learner_lib.update(lcfg, s.model, x, q)
        n_upd = s.n_upd + 1
    else:
        lcfg, model, n_upd = None, s.model, s.n_upd

    # LM bookkeeping: INIT starts LM at q0, a TRIAL is accepted or rejected.
    x_acc = x_d - s.lms.r  # measurement at the last accepted configuration
    lms_acc, accepted = lm.accept(s.lms, q, r)
    lms = jax.tree.map(lambda i, t_, o: jnp.where(is_init, i, jnp.where(is_trial, t_, o)),
                       lm.init(q, r, cfg.lam0), lms_acc, s.lms)  # PRE: unchanged
    accepted = is_trial & accepted
    rejected = is_trial & ~accepted
    probes = s.probes.at[j].set(jnp.where(is_probe, x, s.probes[j]))
    last_probe = is_probe & (j == n - 1)

    # Jacobian estimate and next phase.
    trial = jnp.asarray(n + 1, jnp.int32)
    nxt_probe = jnp.where(last_probe, trial, s.phase + 1).astype(jnp.int32)
    J_fd = lm.fd_jacobian(x_acc, probes, cfg.fd_h)
    J_probe = jnp.where(last_probe, J_fd, s.J)  # the FD estimate once its probes are in
    after_probe = jnp.where(is_probe, nxt_probe, trial)  # a probe's successor; else a trial
    mv = Movement(is_init, is_trial, accepted, rejected, last_probe, J_probe, after_probe,
                  trial, lms)
    J, phase, fd_done, lms = branch(
        s.variant if shared else cfg.variant,
        jacobian_rules(cfg, s, mv, lambda: arm_lib.jacobian(a, q),
                       lambda: (_model_J(lcfg, model, x), _has_jacobian(lcfg, cfg.cutoff, model, x)),
                       lambda J: lm.broyden(J, _wrap_diff(a, q - s.lms.q), x - x_acc)))
    phase = jnp.asarray(phase, jnp.int32)

    # Target bookkeeping. A finished run (t == T) records nothing more, so
    # that batched lanes can keep stepping without a select on the state.
    moves_t = jnp.where(is_pre, s.moves_t, s.moves_t + 1)
    t = s.t
    done = ((err <= cfg.tol) | (moves_t >= cfg.max_moves)) & (t < T) & ~is_pre
    rec = lambda buf, v: buf.at[t].set(jnp.where(done, v, buf[jnp.minimum(t, T - 1)]), mode="drop")
    if cfg.learns:
        n_rfs = learner_lib.size(lcfg, model)
        n_over = learner_lib.overflow(lcfg, model)
    else:
        n_rfs = n_over = jnp.asarray(0, jnp.int32)
    out = dict(
        out_overflow=jnp.where(done & (t == T - 1), n_over, s.out_overflow),
        out_moves=rec(s.out_moves, moves_t), out_error=rec(s.out_error, err),
        out_true=rec(s.out_true, jnp.sqrt(jnp.sum((x_d - x_true) ** 2))),
        out_reached=rec(s.out_reached, err <= cfg.tol), out_upd=rec(s.out_upd, n_upd),
        out_rfs=rec(s.out_rfs, n_rfs))

    # The next target (target 0 after the initial set) starts from here.
    t_next = jnp.where(done, t + 1, t)
    go = done | last_pre
    phase = jnp.where(is_pre, _PRE, phase)
    s = s._replace(
        t=t_next.astype(jnp.int32),
        phase=phase.astype(jnp.int32),
        pre=jnp.where(is_pre, s.pre + 1, s.pre).astype(jnp.int32),
        lms=lms,
        J=J, probes=probes,
        fd_done=jnp.where(go, False, fd_done),
        moves_t=jnp.where(go, 0, moves_t).astype(jnp.int32),
        m=jnp.where(is_pre, s.m, s.m + 1).astype(jnp.int32), n_upd=n_upd, model=model, **out)
    return s, go, q, x


def _result(cfg: ReachConfig, s: _State) -> ReachResult:
    cluster = jnp.tile(jnp.arange(cfg.n_clusters, dtype=jnp.int32), cfg.n_per_cluster)
    return ReachResult(
        moves=s.out_moves, error=s.out_error, true_error=s.out_true, reached=s.out_reached,
        n_updates=s.out_upd, n_rfs=s.out_rfs, targets=s.targets, cluster=cluster,
        n_overflow=s.out_overflow)


def _check_sigma(sigma):
    """sigma must be >= 0; checked on concrete values before anything compiles."""
    try:
        v = np.asarray(sigma, dtype=float)
    except (TypeError, jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return  # traced: the caller's responsibility
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"sigma={sigma!r}: noise levels must be finite and >= 0")


@functools.partial(jax.jit, static_argnums=0)
def _run_jit(cfg: ReachConfig, key, sigma, variant=None) -> ReachResult:
    s = _init(cfg, key, sigma, variant)
    step = functools.partial(_step, cfg, shared=variant is not None)
    s = jax.lax.while_loop(lambda s: s.t < cfg.n_targets, step, s)
    return _result(cfg, s)


def run(cfg: ReachConfig, key, sigma) -> ReachResult:
    """One run of the protocol: per-target arrays in visiting order, in
    cfg.precision (traced, compiled and run under that precision)."""
    _check_sigma(sigma)
    with cfg.precision_scope():
        pcfg, variant = cfg.program("loop")
        return _run_jit(pcfg, key, sigma, variant)


CHUNK_MOVES = 256  # movements of every lane per compiled chunk of run_batch


@programs.jit(static_argnums=0)
def _batch_init(cfg: ReachConfig, keys, sigmas, variant=None) -> _State:
    """(S, R) lanes' initial states: vmap over sigmas of vmap over keys (variant: as
    in `_init`, the same for every lane)."""
    init = functools.partial(_init, cfg, variant=variant)
    return jax.vmap(jax.vmap(init, in_axes=(0, None)), in_axes=(None, 0))(keys, sigmas)


@programs.jit(static_argnums=(0, 3, 4))
def _advance(cfg: ReachConfig, k, s: _State, lanes: str = "vmap", shared: bool = False):
    """Up to k movements of every lane, fewer if all lanes finish first:
    (state, targets done by the slowest lane); k is traced. lanes: "vmap"
    (lockstep) or "loop" (each lane its own loop; jlearn.lanes). A finished lane
    records nothing more (see _move), so the result does not depend on how the
    loop is cut into chunks. shared: the program is the shared one, reading the
    variant from the state (`ProtocolConfig.program` gave a variant)."""
    T = cfg.n_targets
    s = lanes_lib.advance(lambda ex: _parts(cfg, ex, shared), lanes, lambda st: st.t < T, k, s)
    return s, jnp.min(s.t)


@programs.jit(static_argnums=0)
def _batch_result(cfg: ReachConfig, s: _State) -> ReachResult:
    return lanes_lib.over(functools.partial(_result, cfg))(s)


def place(keys, sigmas, shard="auto", devices=None):
    """(keys, sigmas, R) ready for the batched program.

    With several local devices and shard enabled: keys padded (repeating the
    last key) to a multiple of the device count and sharded over a 1-D mesh
    ("runs"), sigmas replicated. Otherwise the arrays as given (default
    device). R is the number of runs before padding. devices: the devices
    to shard over (default: all local devices).
    """
    if shard not in ("auto", True, False):
        raise ValueError(f"shard={shard!r}: expected 'auto', True or False")
    sigmas = jnp.asarray(sigmas, _float()).reshape(-1)
    keys = keys if isinstance(keys, jax.Array) else jnp.asarray(keys)
    R = keys.shape[0]
    devs = list(devices) if devices is not None else jax.local_devices()
    if shard and len(devs) > 1:
        pad = (-R) % len(devs)
        if pad:
            keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)], axis=0)
        mesh = Mesh(np.asarray(devs), ("runs",))
        keys = jax.device_put(keys, NamedSharding(mesh, PartitionSpec("runs")))
        sigmas = jax.device_put(sigmas, NamedSharding(mesh, PartitionSpec()))
    return keys, sigmas, R


def run_batch(cfg: ReachConfig, keys, sigmas, progress: Callable[[int, int], None] | None = None,
              shard="auto", devices=None, chunk: int = CHUNK_MOVES,
              lanes: str = "auto") -> ReachResult:
    """Runs for every (sigma, key): ReachResult with leading axes (S, R), on the host.

    The host drives the batched movement loop in compiled chunks of up to
    `chunk` movements of every lane while any lane has targets left; the
    programs (one set per (cfg, S, R); sigma and chunk traced, so new noise
    levels do not recompile) carry no host callbacks, so JAX's persistent
    compilation cache can keep them, and jlearn.programs keeps their executables
    for a later process to load untraced. Looped lanes on a CPU split into one
    group of runs per core, each driven from its own host thread (lanes.drive;
    the numbers do not depend on it). progress(targets_done_min,
    targets_total) is called between chunks when the slowest lane has moved
    on, and once at the end; results do not depend on progress or chunk.
    Everything runs in cfg.precision. With several local devices
    (shard="auto"; False disables) the run axis is split over a 1-D mesh: R
    is padded to a multiple of the device count, keys are sharded, sigmas
    replicated, and the results gathered and stripped. lanes: how the lanes
    advance, "vmap" (lockstep), "loop" (one loop per lane) or "auto" (loop for
    the learning methods on a single CPU device; jlearn.lanes).
    """
    lanes_lib.check(lanes)
    _check_sigma(sigmas)
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk={chunk!r}: must be an integer >= 1 (movements per compiled chunk)")
    T = cfg.n_targets
    with cfg.precision_scope():
        keys, sigmas, R = place(keys, sigmas, shard, devices)
        if devices is not None and len(devices) == 1:
            keys, sigmas = jax.device_put(keys, devices[0]), jax.device_put(sigmas, devices[0])
        n_dev = len(keys.sharding.device_set) if hasattr(keys, "sharding") else 1
        mode = lanes_lib.resolve(lanes, cfg.learns, n_dev)
        cfg, variant = cfg.program(mode)
        shared = variant is not None
    out = lanes_lib.drive(
        lambda ks, sg: _batch_init(cfg, ks, sg, variant),
        lambda k, s: _advance(cfg, k, s, mode, shared),
        lambda s, ks: _batch_result(cfg, s), keys, sigmas, T, chunk, progress,
        parts=lanes_lib.host_parts(mode, R, n_dev), scope=cfg.precision_scope)
    return ReachResult(*(np.asarray(v)[:, :R] for v in out))
