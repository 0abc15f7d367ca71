"""Levenberg-Marquardt as a state transform (chapter sect. 2.5, eq. 5).

Convention: the residual is r = x_d - x(q) and the cost |r|^2; J = dx/dq
(so dr/dq = -J). One LM iteration is split so that the caller pays one
arm movement per evaluation:

    q_trial = propose(state, J)          # solve the damped system, eq. (5)
    r_trial = x_d - measure(q_trial)     # the caller moves the arm
    state, ok = accept(state, q_trial, r_trial)

A lower cost is accepted and lambda /= 10; otherwise the state keeps the
last accepted point and lambda *= 10 (reach-protocol.md, "LM details").
Branches are blended with jnp.where, so an inf/NaN trial is a rejection and
never reaches the state. Finite-difference Jacobians come from probe
configurations the caller measures (`fd_probes`, `fd_jacobian`); `broyden`
is the rank-1 secant update. Everything is for ONE problem; vmap to batch.
`solve` is a complete driver that reports why it stopped (`Solution.status`,
as scipy.optimize.least_squares does). Arguments are checked in Python:
shapes always, values (lam >= 0, h != 0, ...) where they are concrete, so a
traced value passes.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

DAMPINGS = ("diag", "levenberg")

# Solution.status, as scipy.optimize.least_squares reports it (0: the cap).
NON_FINITE = -1  # a residual or Jacobian at the last accepted point is not finite
MAX_ITER = 0  # max_iter trials done without convergence
SMALL_STEP = 1  # converged: |dq| <= tol (|q| + tol)
ZERO_COST = 2  # converged: the cost is 0
STATUS_MESSAGES = {
    NON_FINITE: "non-finite residuals or Jacobian",
    MAX_ITER: "iteration cap reached",
    SMALL_STEP: "converged: step below tol",
    ZERO_COST: "converged: zero cost",
}
LAM_MIN = 1e-12  # lambda is kept in [LAM_MIN, LAM_MAX] so that it stays finite
LAM_MAX = 1e12  # in float32 after long runs of rejections (no effect in between)


class LMState(NamedTuple):
    """Last accepted point q, its residual r, cost |r|^2 and damping lam."""

    q: jax.Array
    r: jax.Array
    cost: jax.Array
    lam: jax.Array


def _check_damping(damping: str) -> None:
    if damping not in DAMPINGS:
        raise ValueError(f"damping must be one of {DAMPINGS}, got {damping!r}")


def _concrete(v):
    """v as a NumPy array, or None where it is traced (not checkable)."""
    if isinstance(v, jax.core.Tracer):
        return None
    return np.asarray(v)


def _check_lam(fn: str, name: str, lam) -> None:
    if jnp.ndim(lam) != 0:
        raise ValueError(f"lm.{fn}: {name} must be a scalar, got shape {jnp.shape(lam)}")
    v = _concrete(lam)
    if v is not None and not (np.isfinite(v) and v >= 0):
        raise ValueError(f"lm.{fn}: {name}={float(v)!r} must be finite and >= 0")


def _check_h(fn: str, h) -> None:
    v = _concrete(h)
    if v is not None and not (np.all(np.isfinite(v)) and np.all(v != 0)):
        raise ValueError(f"lm.{fn}: h={h!r} must be finite and non-zero")


def _check_system(fn: str, J, r) -> None:
    sj, sr = jnp.shape(J), jnp.shape(r)
    if len(sj) != 2 or 0 in sj:
        raise ValueError(f"lm.{fn}: J has shape {sj}, expected (m, n) with m, n >= 1")
    if sr != (sj[0],):
        raise ValueError(f"lm.{fn}: r has shape {sr}, expected ({sj[0]},) (one residual "
                         f"per row of J {sj})")


def init(q: jax.Array, r: jax.Array, lam0=1.0) -> LMState:
    """State at the starting point q with measured residual r (lam0 = 1.0: protocol)."""
    q = jnp.asarray(q)
    r = jnp.asarray(r)
    if q.ndim != 1 or r.ndim != 1:
        raise ValueError(f"lm.init: q and r must be vectors, got shapes {q.shape} and {r.shape}")
    _check_lam("init", "lam0", lam0)
    return LMState(q=q, r=r, cost=jnp.sum(r * r), lam=jnp.asarray(lam0, r.dtype))


def step(J: jax.Array, r: jax.Array, lam, damping: str = "diag") -> jax.Array:
    """dq solving (J^T J + lam D) dq = J^T r, eq. (5).

    D = diag(J^T J) ("diag", the chapter's eq. 5) or I ("levenberg"). For
    "diag", a zero column of J gets a tiny diagonal (eps * max diagonal) so
    the system stays solvable and that joint does not move.
    """
    _check_damping(damping)
    J = jnp.asarray(J)
    r = jnp.asarray(r)
    _check_system("step", J, r)
    _check_lam("step", "lam", lam)
    A = J.T @ J
    g = J.T @ r
    if damping == "diag":
        diag = jnp.diagonal(A)
        floor = jnp.finfo(A.dtype).eps * jnp.maximum(jnp.max(diag), 1.0)
        d = jnp.maximum(diag, floor)
    else:
        d = jnp.ones(A.shape[0], A.dtype)
    return jnp.linalg.solve(A + lam * jnp.diag(d), g)


def propose(state: LMState, J: jax.Array, damping: str = "diag") -> jax.Array:
    """Trial configuration state.q + step(J, state.r, state.lam)."""
    nq = jnp.shape(state.q)
    if jnp.ndim(J) != 2 or jnp.shape(J)[1:] != nq:
        raise ValueError(f"lm.propose: J has shape {jnp.shape(J)}, expected (m, {nq[0]}) "
                         f"(one column per entry of state.q)")
    return state.q + step(J, state.r, state.lam, damping)


def accept(state: LMState, q_trial: jax.Array, r_trial: jax.Array):
    """(new state, accepted): move to the trial iff its cost is lower and finite.

    Accepted: q, r, cost <- the trial's, lam /= 10. Rejected: keep the last
    accepted point, lam *= 10. lam stays within [LAM_MIN, LAM_MAX].
    """
    q_trial = jnp.asarray(q_trial, state.q.dtype)
    r_trial = jnp.asarray(r_trial, state.r.dtype)
    cost = jnp.sum(r_trial * r_trial)
    ok = jnp.isfinite(cost) & jnp.all(jnp.isfinite(q_trial)) & (cost < state.cost)
    lam = jnp.clip(jnp.where(ok, state.lam / 10, state.lam * 10), LAM_MIN, LAM_MAX)
    new = LMState(
        q=jnp.where(ok, q_trial, state.q),
        r=jnp.where(ok, r_trial, state.r),
        cost=jnp.where(ok, cost, state.cost),
        lam=lam.astype(state.lam.dtype),
    )
    return new, ok


def fd_probes(q: jax.Array, h) -> jax.Array:
    """(n, n) probe configurations: row j is q + h e_j (forward differences)."""
    q = jnp.asarray(q)
    if q.ndim != 1:
        raise ValueError(f"lm.fd_probes: q has shape {q.shape}, expected (n,)")
    _check_h("fd_probes", h)
    return q[None, :] + jnp.asarray(h, q.dtype) * jnp.eye(q.shape[0], dtype=q.dtype)


def fd_jacobian(x0: jax.Array, x_probes: jax.Array, h) -> jax.Array:
    """(m, n) forward-difference Jacobian: column j = (x(q + h e_j) - x(q)) / h.

    x0: (m,) measured at q; x_probes: (n, m) measured at fd_probes(q, h).
    """
    x0 = jnp.asarray(x0)
    x_probes = jnp.asarray(x_probes)
    if x0.ndim != 1 or x_probes.ndim != 2 or x_probes.shape[1] != x0.shape[0]:
        raise ValueError(f"lm.fd_jacobian: x0 {x0.shape} and x_probes {x_probes.shape} "
                         f"must be (m,) and (n, m)")
    _check_h("fd_jacobian", h)
    return (x_probes - x0[None, :]).T / h


def broyden(J: jax.Array, dq: jax.Array, dx: jax.Array, eps: float = 1e-12) -> jax.Array:
    """Broyden's rank-1 update J + (dx - J dq) dq^T / (dq^T dq), so J' dq = dx.

    A step with |dq|^2 <= eps (no movement) leaves J unchanged.
    """
    J = jnp.asarray(J)
    dq = jnp.asarray(dq, J.dtype)
    dx = jnp.asarray(dx, J.dtype)
    if J.ndim != 2 or dq.shape != J.shape[1:] or dx.shape != J.shape[:1]:
        raise ValueError(f"lm.broyden: J {J.shape}, dq {dq.shape}, dx {dx.shape} must be "
                         f"(m, n), (n,), (m,)")
    nn = dq @ dq
    moved = nn > eps
    upd = jnp.outer(dx - J @ dq, dq) / jnp.where(moved, nn, 1.0)
    return jnp.where(moved, J + upd, J)


class Solution(NamedTuple):
    """What `solve` returns: the last accepted point q, its residual r and
    cost |r|^2, the number of trials n_iter and why it stopped (status: one
    of NON_FINITE, MAX_ITER, SMALL_STEP, ZERO_COST; see STATUS_MESSAGES)."""

    q: jax.Array
    r: jax.Array
    cost: jax.Array
    n_iter: jax.Array
    status: jax.Array

    @property
    def converged(self) -> jax.Array:
        return self.status > 0


class _Loop(NamedTuple):
    state: LMState
    n_iter: jax.Array
    status: jax.Array  # MAX_ITER while running


def solve(fun: Callable[[jax.Array], jax.Array], q0: jax.Array, lam0=1.0,
          damping: str = "diag", h=1e-6, max_iter: int = 100, tol=1e-10) -> Solution:
    """Minimise |fun(q)|^2 from q0: LM with forward-difference Jacobians.

    fun(q) -> residual r (m,), e.g. x_d - x(q). Each iteration estimates J =
    -dr/dq at the last accepted point (n evaluations), proposes a step and
    accepts or rejects it (a trial with a non-finite residual is rejected).
    Stops when a step is small (|dq| <= tol (|q| + tol); SMALL_STEP), the
    cost is 0 (ZERO_COST), the residual at q0 or a Jacobian or step is not
    finite (NON_FINITE), or after max_iter trials (MAX_ITER). A
    lax.while_loop driver for users and tests; the reaching experiment uses
    the pieces.
    """
    _check_damping(damping)
    if (isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer))
            or not 1 <= max_iter <= 2**31 - 1):
        raise ValueError(f"lm.solve: max_iter={max_iter!r} must be an int in [1, 2**31 - 1] "
                         "(the trial counter is int32)")
    _check_lam("solve", "lam0", lam0)
    _check_h("solve", h)
    t = _concrete(tol)
    if t is not None and not (np.isfinite(t) and t >= 0):
        raise ValueError(f"lm.solve: tol={tol!r} must be finite and >= 0")
    q0 = jnp.asarray(q0)
    if q0.ndim != 1 or q0.shape[0] < 1:
        raise ValueError(f"lm.solve: q0 has shape {q0.shape}, expected (n,) with n >= 1")
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    r0 = jnp.asarray(fun(q0))
    if r0.ndim != 1 or r0.shape[0] < 1:
        raise ValueError(f"lm.solve: fun(q0) has shape {r0.shape}, expected (m,) with m >= 1")
    state0 = init(q0, r0, lam0)
    status0 = jnp.where(~jnp.all(jnp.isfinite(r0)), NON_FINITE,
                        jnp.where(state0.cost <= 0, ZERO_COST, MAX_ITER))

    def cond(c: _Loop):
        return (c.n_iter < max_iter) & (c.status == MAX_ITER)

    def body(c: _Loop):
        s = c.state
        r_probes = jax.vmap(fun)(fd_probes(s.q, h))
        J = -fd_jacobian(s.r, r_probes, h)
        dq = step(J, s.r, s.lam, damping)
        finite = jnp.all(jnp.isfinite(J)) & jnp.all(jnp.isfinite(dq))
        q_trial = s.q + jnp.where(finite, dq, 0.0)
        s_new, _ = accept(s, q_trial, fun(q_trial))
        s_new = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), s_new, s)
        small = jnp.linalg.norm(dq) <= tol * (jnp.linalg.norm(s.q) + tol)
        status = jnp.where(~finite, NON_FINITE,
                           jnp.where(s_new.cost <= 0, ZERO_COST,
                                     jnp.where(small, SMALL_STEP, MAX_ITER)))
        return _Loop(s_new, c.n_iter + 1, status)

    out = lax.while_loop(cond, body, _Loop(state0, jnp.asarray(0), jnp.asarray(status0)))
    s = out.state
    return Solution(s.q, s.r, s.cost, out.n_iter, out.status)
