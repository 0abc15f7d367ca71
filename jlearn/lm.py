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
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

DAMPINGS = ("diag", "levenberg")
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


def init(q: jax.Array, r: jax.Array, lam0=1.0) -> LMState:
    """State at the starting point q with measured residual r (lam0 = 1.0: protocol)."""
    q = jnp.asarray(q)
    r = jnp.asarray(r)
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
    return q[None, :] + jnp.asarray(h, q.dtype) * jnp.eye(q.shape[0], dtype=q.dtype)


def fd_jacobian(x0: jax.Array, x_probes: jax.Array, h) -> jax.Array:
    """(m, n) forward-difference Jacobian: column j = (x(q + h e_j) - x(q)) / h.

    x0: (m,) measured at q; x_probes: (n, m) measured at fd_probes(q, h).
    """
    x0 = jnp.asarray(x0)
    x_probes = jnp.asarray(x_probes)
    return (x_probes - x0[None, :]).T / h


def broyden(J: jax.Array, dq: jax.Array, dx: jax.Array, eps: float = 1e-12) -> jax.Array:
    """Broyden's rank-1 update J + (dx - J dq) dq^T / (dq^T dq), so J' dq = dx.

    A step with |dq|^2 <= eps (no movement) leaves J unchanged.
    """
    J = jnp.asarray(J)
    dq = jnp.asarray(dq, J.dtype)
    dx = jnp.asarray(dx, J.dtype)
    nn = dq @ dq
    moved = nn > eps
    upd = jnp.outer(dx - J @ dq, dq) / jnp.where(moved, nn, 1.0)
    return jnp.where(moved, J + upd, J)


class _Loop(NamedTuple):
    state: LMState
    n_iter: jax.Array
    done: jax.Array


def solve(fun: Callable[[jax.Array], jax.Array], q0: jax.Array, lam0=1.0,
          damping: str = "diag", h=1e-6, max_iter: int = 100, tol=1e-10):
    """Minimise |fun(q)|^2 from q0: LM with forward-difference Jacobians.

    fun(q) -> residual r (m,), e.g. x_d - x(q). Each iteration estimates J =
    -dr/dq at the last accepted point (n evaluations), proposes a step and
    accepts or rejects it. Stops after max_iter trials, or when a step is
    small (|dq| <= tol (|q| + tol)) or the cost is 0. A lax.while_loop
    driver for users and tests; the reaching experiment uses the pieces.
    Returns (q, n_iter).
    """
    _check_damping(damping)
    q0 = jnp.asarray(q0)
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    state0 = init(q0, fun(q0), lam0)

    def cond(c: _Loop):
        return (c.n_iter < max_iter) & ~c.done

    def body(c: _Loop):
        s = c.state
        r_probes = jax.vmap(fun)(fd_probes(s.q, h))
        J = -fd_jacobian(s.r, r_probes, h)
        dq = step(J, s.r, s.lam, damping)
        q_trial = s.q + dq
        s_new, _ = accept(s, q_trial, fun(q_trial))
        small = jnp.linalg.norm(dq) <= tol * (jnp.linalg.norm(s.q) + tol)
        done = small | (s_new.cost <= 0) | ~jnp.all(jnp.isfinite(dq))
        return _Loop(s_new, c.n_iter + 1, done)

    out = lax.while_loop(cond, body, _Loop(state0, jnp.asarray(0), state0.cost <= 0))
    return out.state.q, out.n_iter
