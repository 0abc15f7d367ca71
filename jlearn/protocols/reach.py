"""The reaching protocol: one movement state machine over tasks (docs/reach-protocol.md).

Sections 3.1 and 4.1 of the chapter. One step is one arm movement for every method: a small
state machine says whether the movement is a movement of the initial training set, the
initial guess of a target, a finite-difference probe of joint j, or a Levenberg-Marquardt
trial; the methods (lm, naive, integrated) and the integrated method's Jacobian variants
differ only in the rules of `jacobian_rules` and `_setup`. A task (`Task`: the planar arm,
jlearn.protocols.planar; 6-DoF poses, jlearn.protocols.pose) says what differs: the arm, how
a configuration is measured, the error and the reached test, the true Jacobian, the
targets, what a run records and returns (docs/protocol.md).

`Reach` exposes one run as init / step / done / result, pure and unbatched; how runs
advance (lockstep or a loop per run, threads, chunks, variant sharing, the learner's
execution) is the runner's (jlearn.runner). For the runner, a step is `move` followed by
`start` where `starting` holds (the next target's setup, with the integrated method's
ascent, is paid only where a target ended), and a `Reach` whose `traced_variant` is set
reads its variant from the state: the variants in SHARED then run one compiled program.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jlearn.control import lm
from jlearn.learners import learner as learner_lib
from jlearn.learners import lwpr
from jlearn.worlds import arm as arm_lib

METHODS = ("lm", "naive", "integrated")
JACOBIANS = ("hybrid", "hybrid_once", "model", "broyden", "true")
DAMPINGS = lm.DAMPINGS
PRECISIONS = ("float64", "float32")
# The variants that can share one compiled program: the variant is then a traced index
# (the state's `variant`) and each movement takes its branch (`branch`).
SHARED = ("naive", "hybrid", "hybrid_once", "model")

# Phases of the per-target state machine (n = number of joints): PRE (-1) a movement of
# the initial training set (not counted); INIT (0) the move to the initial guess q0;
# PROBE j (1..n) a forward-difference probe of joint j around the last accepted
# configuration; TRIAL (n + 1) an LM trial.
PRE = -1
INIT = 0


def as_tuple(v):
    """Hydra hands lists (ListConfig); a frozen, hashable config needs tuples of floats."""
    if isinstance(v, (str, bytes)):
        return v
    try:
        return tuple(float(e) for e in v)
    except TypeError:
        return v


def _nested_value(default, v):
    """A nested config's value as Hydra hands it: a sequence becomes a tuple, of ints where
    the default is a tuple of ints (layer widths), else of floats (scales)."""
    if isinstance(v, (str, bytes)) or not isinstance(v, Sequence):
        return v
    if isinstance(default, tuple) and default and all(isinstance(e, int) for e in default):
        return tuple(int(e) if float(e).is_integer() else e for e in v)
    return as_tuple(v)


def _number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


class Task:
    """What a task's config derives and checks of the protocol's fields (method, jacobian,
    damping, precision, tol, max_moves, fd_h, lam0, w_cut, cutoff, ascent_steps,
    bisect_steps, n_init, init_center, init_halfwidth, cluster_angles, n_per_cluster), and
    the methods the protocol calls, which each task defines:

    - arm_model(): the simulated arm (cached);
    - learner_config(execution): the learner (jlearn.learners.learner interface);
    - constants(): a pytree of the run's constants (the pose task's reference orientation);
    - draw_targets(key, ctx): (T, N_IN) desired measurements in visiting order;
    - measure(ctx, t, q, key_pre, key_run, is_pre, sigma) -> (x, x_true, aux): a movement's
      measurement (noise from key_pre in the initial set, else key_run), the noise-free
      one, and what true_jacobian reuses;
    - errors(x, x_d) -> tuple of scalars; within(errors): the reached test;
    - true_jacobian(ctx, q, aux): dx/dq of the arm (the `true` variant);
    - record(x, x_true, x_d, q, errors, ok, probes) -> {name: value} kept per target;
    - result(out, overflow, targets, ctx, key): the run's result from the records;
    - model_key(key): the learner's initial key.

    N_IN is the measurement's size and IN_NAME what it is (for error messages).
    """

    N_IN = 0
    IN_NAME = "inputs"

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

    def _bad(self, field, why):
        raise ValueError(f"{type(self).__name__}.{field}={getattr(self, field)!r}: {why}")

    def _check_choices(self, choices: tuple = ()):
        """The protocol's named choices checked; choices: more (field, allowed) pairs."""
        for f, allowed in (("method", METHODS), ("jacobian", JACOBIANS), ("damping", DAMPINGS),
                           ("precision", PRECISIONS), ("wrap", arm_lib.WRAPS)) + tuple(choices):
            if getattr(self, f) not in allowed:
                self._bad(f, f"expected one of {allowed}")

    def _check_protocol(self, n_init_min: int, choices: tuple = ()):
        """The protocol's fields checked (a clear error naming the value); choices: more
        (field, allowed) pairs of the task."""
        for f in ("init_center", "cluster_angles"):
            object.__setattr__(self, f, as_tuple(getattr(self, f)))
        self._check_choices(choices)
        for f in ("tol", "fd_h", "lam0"):
            if not (_number(getattr(self, f)) and getattr(self, f) > 0):
                self._bad(f, "must be a finite number > 0")
        for f in ("init_halfwidth", "cutoff"):
            if not (_number(getattr(self, f)) and getattr(self, f) >= 0):
                self._bad(f, "must be a finite number >= 0")
        if not (_number(self.w_cut) and 0 < self.w_cut < 1):
            self._bad("w_cut", "must lie in (0, 1)")
        if not self.cutoff < 1:
            self._bad("cutoff", "must lie in [0, 1)")
        for f, lo in (("max_moves", 1), ("n_per_cluster", 1), ("n_init", n_init_min),
                      ("ascent_steps", 0), ("bisect_steps", 0)):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                self._bad(f, f"must be an integer >= {lo}")
        if len(self.cluster_angles) < 1:
            self._bad("cluster_angles", "needs at least one cluster")

    def _nested(self, name, cls, defaults, n):
        """Field `name` as a `cls` with the task's n_in and n_out (a mapping: its fields
        over the experiment's defaults)."""
        lc, where = getattr(self, name), f"{type(self).__name__}.{name}"
        if isinstance(lc, Mapping):  # e.g. Hydra's group: fields over the experiment's defaults
            kw = dict(lc)
            for f, want in (("n_in", self.N_IN), ("n_out", n)):
                if f in kw and kw[f] != want:
                    raise ValueError(f"{where}.{f}={kw[f]!r}: the task has {want} "
                                     f"({self.IN_NAME if f == 'n_in' else 'joints'})")
            base = defaults(n)
            try:
                kw = {k: _nested_value(getattr(base, k, None), v) for k, v in kw.items()}
                lc = dataclasses.replace(base, **kw)
            except (TypeError, ValueError) as e:
                raise ValueError(f"{where}={getattr(self, name)!r}: {e}") from e
        elif not isinstance(lc, cls):
            raise ValueError(f"{where}={lc!r}: must be a {cls.__name__} or a mapping of its fields")
        if (lc.n_in, lc.n_out) != (self.N_IN, n):
            lc = dataclasses.replace(lc, n_in=self.N_IN, n_out=n)
        object.__setattr__(self, name, lc)


class State(NamedTuple):
    """One run's carry; one step = one movement."""

    t: jax.Array  # current target index (T when done)
    phase: jax.Array  # PRE (-1), INIT, PROBE j (1..n), TRIAL (n + 1)
    pre: jax.Array  # index of the next initial-set movement
    q_init: jax.Array  # (n_init, n) initial training configurations
    k_pre: jax.Array  # noise key of the initial set
    q0: jax.Array  # initial guess commanded in INIT
    lms: lm.LMState  # last accepted configuration, residual, damping
    J: jax.Array  # current estimate of dx/dq (N_IN, n)
    probes: jax.Array  # measurements of the probes (n, N_IN)
    fd_done: jax.Array  # hybrid: the target had a rejected trial (hybrid_once: its FD estimate made)
    variant: jax.Array  # index in SHARED (-1: none), read where traced_variant
    moves_t: jax.Array  # movements on the current target
    probes_t: jax.Array  # of which probes
    m: jax.Array  # counted movements of the run (indexes the noise)
    n_upd: jax.Array  # learner updates so far
    model: Any  # the learner's state (None for lm)
    sigma: jax.Array
    k_noise: jax.Array
    targets: jax.Array  # (T, N_IN)
    ctx: Any  # the task's constants
    out: dict  # per-target records {name: (T, ...)}
    overflow: jax.Array  # learner.overflow when the last target finished
    go: jax.Array  # the last movement ended a target (or the initial set): `start` pending
    q_go: jax.Array  # the last movement's commanded configuration
    x_go: jax.Array  # and its measurement


def _keys(key):
    """Fixed folds of the run key: common random numbers across methods and sigmas."""
    return jax.random.fold_in(key, 0), jax.random.fold_in(key, 1), jax.random.fold_in(key, 2)


def wrap_diff(a, dq):
    """Joint-space difference, continuous joints wrapped into [-pi, pi)."""
    return jnp.where(jnp.asarray(a.wraps), jnp.mod(dq + jnp.pi, 2 * jnp.pi) - jnp.pi, dq)


_UNROLL_ASCENT = True  # straight-line ascent: fewer tiny loops per movement


def ascend(cfg: Task, lcfg, model, x_d):
    """Initial-solution input x_t of the integrated method (eq. 6-7).

    Ascent in input space on the learner's log readiness f(x) (LWPR: min_d max_k log
    w_dk(x)) from x_d until f >= log w_cut. Each step is a gradient step whose length
    solves the linearised level equation f(x) + s |g|^2 = log w_cut + margin; on a Gaussian
    RF (concave quadratic f) this approaches the level set monotonically from outside.
    After at most ascent_steps steps, bisection between the last point below and the
    first point above the level set puts x_t on it (keeping f >= log w_cut). Returns x_d
    if it already qualifies, and the last point reached if no step crosses the level (or
    no RF is trustworthy).
    """
    L = jnp.log(jnp.asarray(cfg.w_cut, x_d.dtype))
    aim = L + 0.05
    f = functools.partial(learner_lib.log_readiness, lcfg, model)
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


def pinv_tall(G):
    """pinv of a tall (n, 2) matrix: (G^T G)^-1 G^T, closed-form 2x2 inverse.

    A (near) rank-deficient G is handled like pinv's cutoff: directions whose squared
    singular value is below 30 eps times the largest are dropped (eigen-decomposition of
    the 2x2 Gram matrix), so an all-zero G (no model there) gives J = 0.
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


def has_jacobian(lcfg, cutoff, model, x):
    """Whether the model has a Jacobian at x: readiness > cutoff (LWPR: every output has a
    trustworthy RF with w > cutoff, the RFs that its Jacobian sums over)."""
    return learner_lib.readiness(lcfg, model, x) > cutoff


def model_jacobian(lcfg, model, x):
    """J = pinv(G) for LM, with G = dq/dx of the learnt inverse at x (so J G = I on G's
    range); closed form for a 2-D input (`pinv_tall`)."""
    _, G = learner_lib.jacobian(lcfg, model, x)
    return pinv_tall(G) if G.shape[-1] == 2 else jnp.linalg.pinv(G)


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


def jacobian_rules(cfg: Task, s: State, mv: Movement, true_J, model_J, broyden) -> dict:
    """{variant: rule() -> (J, phase, fd_done, lms)}: which Jacobian LM uses next and the
    next phase after a movement (reach-protocol.md, "Jacobians"). s: the run's state (its
    J, fd_done, lms before the movement); true_J() the arm's Jacobian here; model_J() ->
    (J, has_J), the model's Jacobian and whether it has one here (some trustworthy RF of
    every output above the cutoff); broyden(J) the rank-1 update of J by this trial."""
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
    index in SHARED (lax.switch over the table's branches, each SHARED name mapped to one
    of them)."""
    if isinstance(v, str):
        return table[v](*args)
    names = list(dict.fromkeys(table[n] for n in SHARED))
    idx = jnp.asarray([names.index(table[n]) for n in SHARED], jnp.int32)[v]
    return jax.lax.switch(idx, names, *args)


@dataclasses.dataclass(frozen=True)
class Reach:
    """The protocol of one run of `task` (static, hashable). execution: how an LWPR learner
    executes (None: the library's default); traced_variant: the variant is the state's
    (an index in SHARED), so that the variants of `shared_config` run one program."""

    task: Any
    execution: lwpr.Execution | None = None
    traced_variant: bool = False

    def executing(self, execution: lwpr.Execution | None):
        """This protocol, its learner executing as `execution`."""
        return dataclasses.replace(self, execution=execution)

    def family(self):
        """(the protocol of the shared program, the traced variant index) for a variant in
        SHARED; (self, None) for one that compiles a program of its own."""
        i = self.task.variant_index()
        if i < 0:
            return self, None
        p = dataclasses.replace(self, task=self.task.shared_config(), traced_variant=True)
        return p, jnp.asarray(i, jnp.int32)

    @property
    def learns(self) -> bool:
        return self.task.learns

    @property
    def size(self) -> int:
        """Targets of a run (the unit of `progress`)."""
        return self.task.n_targets

    def scope(self):
        return self.task.precision_scope()

    def learner(self):
        return self.task.learner_config(self.execution)

    def _variant(self, s: State):
        return s.variant if self.traced_variant else self.task.variant

    def init(self, key, sigma, variant=None) -> State:
        """Draws of one run (PRNG key, noise sigma): the initial training set, whose
        movements are the first, uncounted steps (protocol step 1), and the targets.
        variant: the traced index in SHARED (None: the task's)."""
        cfg = self.task
        a = cfg.arm_model()
        n, dt = a.n_joints, cfg.dtype
        sigma = jnp.asarray(sigma, dt)
        k_init, k_targets, k_noise = _keys(key)
        ctx = cfg.constants()
        q_init = (jnp.asarray(cfg.init_center, dt) + cfg.init_halfwidth
                  * jax.random.uniform(jax.random.fold_in(k_init, 0), (cfg.n_init, n), dt, -1.0, 1.0))
        k_pre = jax.random.fold_in(k_init, 1)
        targets = cfg.draw_targets(k_targets, ctx)
        model = learner_lib.init(self.learner(), cfg.model_key(key)) if cfg.learns else None
        variant = jnp.asarray(cfg.variant_index() if variant is None else variant, jnp.int32)
        zq, zx = jnp.zeros((n,), dt), jnp.zeros((cfg.N_IN,), dt)
        phase, q0, lms = jnp.asarray(PRE, jnp.int32), zq, lm.init(zq, zx, cfg.lam0)
        if cfg.n_init == 0:  # no initial set: start at the box centre, measured once
            q_arm = arm_lib.wrap(a, jnp.asarray(cfg.init_center, dt))
            k0 = jax.random.fold_in(k_pre, 0)
            x_arm, _, _ = cfg.measure(ctx, 0, q_arm, k0, k0, jnp.asarray(True), sigma)
            v = variant if self.traced_variant else cfg.variant
            phase, q0, lms = self._setup(model, q_arm, x_arm, targets[0], v)
            q_init = jnp.zeros((1, n), dt)
        T = cfg.n_targets
        i0 = jnp.asarray(0, jnp.int32)
        probe = dict(x=zx, x_true=zx, x_d=zx, q=zq, ok=jnp.asarray(False), probes=i0,
                     errors=cfg.errors(zx, zx))
        rec = jax.eval_shape(lambda: cfg.record(**probe))
        out = {k: jnp.zeros((T,) + v.shape, v.dtype) for k, v in rec.items()}
        out.update(moves=jnp.zeros((T,), jnp.int32), n_updates=jnp.zeros((T,), jnp.int32),
                   n_rfs=jnp.zeros((T,), jnp.int32))
        return State(
            t=i0, phase=phase, pre=i0, q_init=q_init, k_pre=k_pre, q0=q0, lms=lms,
            J=jnp.zeros((cfg.N_IN, n), dt), probes=jnp.zeros((n, cfg.N_IN), dt),
            fd_done=jnp.asarray(False), variant=variant, moves_t=i0, probes_t=i0, m=i0,
            n_upd=i0, model=model, sigma=sigma, k_noise=k_noise, targets=targets, ctx=ctx,
            out=out, overflow=i0, go=jnp.asarray(False), q_go=zq, x_go=zx)

    def move(self, s: State) -> State:
        """One arm movement: command, measure, train, LM bookkeeping, the target's records;
        `go` set where a target ended (or the initial set) and `start` is due."""
        cfg = self.task
        a = cfg.arm_model()
        n = a.n_joints
        T = cfg.n_targets
        x_d = s.targets[jnp.minimum(s.t, T - 1)]
        is_pre = s.phase == PRE
        last_pre = is_pre & (s.pre >= cfg.n_init - 1)
        is_init = s.phase == INIT
        is_probe = (s.phase >= 1) & (s.phase <= n)
        is_trial = s.phase == n + 1
        j = jnp.clip(s.phase - 1, 0, n - 1)

        # The commanded configuration.
        q_probe = lm.fd_probes(s.lms.q, cfg.fd_h)[j]
        q_trial = lm.propose(s.lms, s.J, cfg.damping)
        q_pre = s.q_init[jnp.clip(s.pre, 0, s.q_init.shape[0] - 1)]
        q_raw = jnp.where(is_pre, q_pre, jnp.where(is_init, s.q0, jnp.where(is_probe, q_probe, q_trial)))
        q = arm_lib.wrap(a, q_raw)

        # Move and measure: noise of the initial set by its own index, else by the run's
        # movement count (common random numbers across methods).
        x, x_true, aux = cfg.measure(s.ctx, s.t, q, jax.random.fold_in(s.k_pre, s.pre),
                                     jax.random.fold_in(s.k_noise, s.m), is_pre, s.sigma)
        r = x_d - x
        errs = cfg.errors(x, x_d)
        ok = cfg.within(errs)

        # Every movement trains the model in the learning methods: (x_meas, q_cmd).
        lcfg = self.learner() if cfg.learns else None
        if cfg.learns:
            model, _ = learner_lib.update(lcfg, s.model, x, q)
            n_upd = s.n_upd + 1
        else:
            model, n_upd = s.model, s.n_upd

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
        J_probe = jnp.where(last_probe, lm.fd_jacobian(x_acc, probes, cfg.fd_h), s.J)
        after_probe = jnp.where(is_probe, nxt_probe, trial)  # a probe's successor; else a trial
        mv = Movement(is_init, is_trial, accepted, rejected, last_probe, J_probe, after_probe,
                      trial, lms)
        J, phase, fd_done, lms = branch(self._variant(s), jacobian_rules(
            cfg, s, mv, lambda: cfg.true_jacobian(s.ctx, q, aux),
            lambda: (model_jacobian(lcfg, model, x), has_jacobian(lcfg, cfg.cutoff, model, x)),
            lambda J: lm.broyden(J, wrap_diff(a, q - s.lms.q), x - x_acc)))
        phase = jnp.asarray(phase, jnp.int32)

        # Target bookkeeping. A finished run (t == T) records nothing more, so that
        # batched lanes can keep stepping without a select on the state.
        moves_t = jnp.where(is_pre, s.moves_t, s.moves_t + 1)
        probes_t = jnp.where(is_probe, s.probes_t + 1, s.probes_t)
        t = s.t
        done = (ok | (moves_t >= cfg.max_moves)) & (t < T) & ~is_pre
        tc = jnp.minimum(t, T - 1)
        if cfg.learns:
            n_rfs, n_over = learner_lib.size(lcfg, model), learner_lib.overflow(lcfg, model)
        else:
            n_rfs = n_over = jnp.asarray(0, jnp.int32)
        now = dict(cfg.record(x=x, x_true=x_true, x_d=x_d, q=q, errors=errs, ok=ok,
                              probes=probes_t), moves=moves_t, n_updates=n_upd, n_rfs=n_rfs)
        out = {k: buf.at[t].set(jnp.where(done, now[k], buf[tc]), mode="drop")
               for k, buf in s.out.items()}

        # The next target (target 0 after the initial set) starts from here.
        go = done | last_pre
        return s._replace(
            t=jnp.where(done, t + 1, t).astype(jnp.int32),
            phase=jnp.where(is_pre, PRE, phase).astype(jnp.int32),
            pre=jnp.where(is_pre, s.pre + 1, s.pre).astype(jnp.int32), lms=lms, J=J,
            probes=probes, fd_done=jnp.where(go, False, fd_done),
            moves_t=jnp.where(go, 0, moves_t).astype(jnp.int32),
            probes_t=jnp.where(go, 0, probes_t).astype(jnp.int32),
            m=jnp.where(is_pre, s.m, s.m + 1).astype(jnp.int32), n_upd=n_upd, model=model,
            out=out, overflow=jnp.where(done & (t == T - 1), n_over, s.overflow),
            go=go, q_go=q, x_go=x)

    def starting(self, s: State) -> jax.Array:
        """Whether `start` changes s (the last movement ended a target)."""
        return s.go

    def start(self, s: State) -> State:
        """The next target's setup from the last movement's configuration and measurement
        where it ended a target; elsewhere s as it is."""
        T = self.task.n_targets
        ph, q0, lms = self._setup(s.model, s.q_go, s.x_go, s.targets[jnp.minimum(s.t, T - 1)],
                                  self._variant(s))

        def sel(new, old):
            return jnp.where(s.go, new, old)

        return s._replace(phase=sel(ph, s.phase).astype(jnp.int32), q0=sel(q0, s.q0),
                          lms=jax.tree.map(sel, lms, s.lms))

    def step(self, s: State) -> State:
        """One movement, and the next target's setup where it ended one."""
        s = self.move(s)
        return jax.lax.cond(self.starting(s), self.start, lambda s: s, s)

    def done(self, s: State) -> jax.Array:
        return s.t >= self.task.n_targets

    def progress(self, s: State) -> jax.Array:
        """Targets done."""
        return s.t

    def result(self, s: State, key):
        """The run's result (the task's), from its records and its key."""
        return self.task.result(s.out, s.overflow, s.targets, s.ctx, key)

    def _setup(self, model, q_arm, x_arm, x_d, v):
        """Start a target from wherever the arm is: (phase, q0, LM state).

        lm, and naive where the model does not predict at x_d: LM from the current
        configuration and its last measurement (first movement: probe of joint 1; if that
        measurement is already within tolerance, the first movement re-commands the
        current configuration). naive where the model predicts (readiness > w_cut; LWPR:
        some trustworthy RF of every output has w > w_cut): q0 = model(x_d). integrated:
        q0 = model(x_t) with x_t from the ascent (eq. 6-7). v: a variant name, or a traced
        index in SHARED.
        """
        cfg = self.task
        a = cfg.arm_model()
        lms = lm.init(q_arm, x_d - x_arm, cfg.lam0)
        here = cfg.within(cfg.errors(x_arm, x_d))
        probe0 = jnp.where(here, INIT, 1).astype(jnp.int32)
        if isinstance(v, str) and v == "lm":
            return probe0, q_arm, lms
        lcfg = self.learner()

        def naive():
            predicts = jnp.exp(learner_lib.log_readiness(lcfg, model, x_d)) > cfg.w_cut
            q_pred = arm_lib.wrap(a, learner_lib.predict(lcfg, model, x_d)[0])
            phase = jnp.where(predicts, INIT, probe0).astype(jnp.int32)
            return phase, jnp.where(predicts, q_pred, q_arm), lms

        def integrated():
            x_t = ascend(cfg, lcfg, model, x_d)
            q0 = arm_lib.wrap(a, learner_lib.predict(lcfg, model, x_t)[0])
            return jnp.asarray(INIT, jnp.int32), q0, lms

        return branch(v, {n: integrated for n in JACOBIANS} | {"naive": naive})
