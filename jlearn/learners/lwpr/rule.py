"""The LWPR rule: one RF and one sample, as docs/lwpr-algorithm.md states it.

Activation (step 2), the learning step (steps 3a-3f), the distance-metric
update with and without meta learning (step 3d), the new RF and the pruning
choice (step 4), prediction with confidence, local slopes and the Jacobian.
Each function is the rule for one RF; its arrays carry a leading axis of
RFs, each row independent of the others (which rows, how many at a time and
at which projection width is the engine's choice). Nothing here imports the
engine.

Choices where the doc leaves room or the reference is inconsistent:
- step 3f also ages a projection added in step 3e (as the C library does);
- the bisquare kernel is (1 - q/4)^2 for q < 4 (the C library; the doc's
  table says q < 2, which makes w discontinuous);
- the forgetting factors are stored as omega = 1 - lambda (see `forget`),
  algebraically identical and accurate in float32.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jlearn.learners.lwpr.config import LWPRConfig
from jlearn.learners.lwpr.small import HIGHEST, SMALL, diag, matvec, pick, rmax, rsum, unroll

# Fixed constants of the reference library (doc, "Fixed constants").
W_UPDATE = 0.001  # an RF takes part in an update only if w > this
TEMPLATE_FRAC = 0.1  # a new RF copies its neighbour if w_max > 0.1 w_gen


# --------------------------------------------------------------------------
# One RF
# --------------------------------------------------------------------------


class RFState(NamedTuple):
    """All RF slots; leading axes (n_out, max_rfs). Metric arrays are
    (.., N, N) for the full metric, (.., N) with diag_only; projection
    arrays (.., R, N) / (.., R) with R = max_proj. Names follow the doc."""

    active: jax.Array  # bool: slot holds an RF
    trustworthy: jax.Array  # bool: n_data_0 > 2N was reached
    n_reg: jax.Array  # int32: projections in use
    c: jax.Array  # centre (normalised input units)
    M: jax.Array  # Cholesky factor of D (upper triangular)
    D: jax.Array  # distance metric D = M^T M
    alpha: jax.Array  # learning rates of M
    b: jax.Array  # log(alpha) (meta)
    h: jax.Array  # IDBD memory trace (meta)
    x0: jax.Array  # weighted input mean
    var_x: jax.Array  # weighted input variance
    beta0: jax.Array  # weighted output mean
    U: jax.Array  # projection directions
    P: jax.Array  # input regression (deflation) vectors
    SXresYres: jax.Array
    SSXres: jax.Array
    SSs2: jax.Array
    SSYres: jax.Array
    beta: jax.Array  # PLS regression coefficients
    H: jax.Array
    rr: jax.Array  # the doc's r_r (distance-metric memory)
    sum_w: jax.Array
    sum_e_cv2: jax.Array
    n_data: jax.Array
    omega: jax.Array  # 1 - lambda_r (forgetting factors; see _forget)
    s: jax.Array  # projections of the last update (new U, P)
    sum_e2: jax.Array
    SSp: jax.Array



def fdtype():
    """Float dtype of the current precision mode (follows jax_enable_x64)."""
    return jnp.asarray(0.0).dtype


def metric_init(cfg: LWPRConfig, dt):
    """init M, D, alpha in the state layout (vectors with diag_only)."""
    M = cfg.init_M_matrix()
    D = cfg.init_D_matrix()
    A = cfg.init_alpha_matrix()
    if cfg.diag_only:
        M, D, A = np.diag(M).copy(), np.diag(D).copy(), np.diag(A).copy()
    return (jnp.asarray(M, dt), jnp.asarray(D, dt), jnp.asarray(A, dt))


def blank_rf(cfg: LWPRConfig, dt) -> RFState:
    """A fresh RF (doc, "A new RF") centred at 0, inactive, for one slot."""
    n, R = cfg.n_in, cfg.n_proj
    M, D, A = metric_init(cfg, dt)
    zN = jnp.zeros((n,), dt)
    zR = jnp.zeros((R,), dt)
    zRN = jnp.zeros((R, n), dt)
    eye = jnp.eye(R, n, dtype=dt)
    return RFState(
        active=jnp.asarray(False),
        trustworthy=jnp.asarray(False),
        n_reg=jnp.asarray(cfg.init_n_reg, jnp.int32),
        c=zN,
        M=M,
        D=D,
        alpha=A,
        b=jnp.log(A + 1e-10),
        h=jnp.zeros_like(A),
        x0=zN,
        var_x=zN,
        beta0=jnp.asarray(0.0, dt),
        U=eye,
        P=eye,
        SXresYres=zRN,
        SSXres=zRN,
        SSs2=jnp.full((R,), cfg.init_S2, dt),
        SSYres=zR,
        beta=zR,
        H=zR,
        rr=zR,
        sum_w=jnp.full((R,), 1e-10, dt),
        sum_e_cv2=zR,
        n_data=jnp.full((R,), 1e-10, dt),
        omega=jnp.full((R,), 1.0 - cfg.init_lambda, dt),
        s=zR,
        sum_e2=jnp.asarray(0.0, dt),
        SSp=jnp.asarray(0.0, dt),
    )



def quad(cfg, D, dx):
    """q = dx^T D dx per RF (doc, update step 2)."""
    if cfg.diag_only:
        return rsum(D * dx * dx)
    return rsum(matvec(D, dx) * dx)


def kernel(cfg, q):
    """w(q): gaussian exp(-q/2); bisquare (1-q/4)^2 where 1 - q/4 > 0, else 0.

    The bisquare support is q < 4, as the reference computes it
    (lwpr_aux.c: w = 1 - q/4, 0 if negative, then squared), so that w is
    continuous; the doc's table says "q < 2", which would make w jump from
    1/4 to 0."""
    if cfg.kernel == "gaussian":
        return jnp.exp(-0.5 * q)
    a = 1.0 - 0.25 * q
    return jnp.where(a > 0.0, a * a, 0.0)


def log_kernel(cfg, q):
    """log w(q) computed from q (finite far from the centre for gaussian)."""
    if cfg.kernel == "gaussian":
        return -0.5 * q
    a = 1.0 - 0.25 * q
    return jnp.where(a > 0.0, 2.0 * jnp.log(jnp.where(a > 0.0, a, 1.0)), -jnp.inf)


def kernel_derivs(cfg, w):
    """dw/dq and d2w/dq2 as functions of w (doc, "Distance-metric update")."""
    if cfg.kernel == "gaussian":
        return -0.5 * w, 0.25 * w
    return -0.5 * jnp.sqrt(w), jnp.where(w > 0.0, 0.125, 0.0)


def forget(x, omega):
    """lambda x, computed as x - omega x with omega = 1 - lambda stored.

    lambda approaches 0.99999, where a float32 lambda has ~0.5% error in
    1 - lambda and its schedule stalls below the float32 spacing; storing
    omega keeps the forgetting rate accurate in float32."""
    return x - omega * x


def _project(cfg, U, P, z, rmask):
    """Sequential PLS projection: s_r = U_r . z_r, z_{r+1} = z_r - P_r s_r.

    U, P: (K, R, N); z: (K, N); rmask (K, R). Returns s (K, R) (0 in unused
    columns) and xres (K, R, N), the z_r of each stage."""
    R = U.shape[-2]
    if R <= SMALL:
        s, xres, zr = [], [], z
        for r in range(R):
            sr = jnp.where(rmask[:, r], rsum(U[:, r] * zr), 0.0)
            s.append(sr)
            xres.append(zr)
            zr = zr - P[:, r] * sr[:, None]
        return jnp.stack(s, axis=-1), jnp.stack(xres, axis=-2)

    def step(zr, inp):
        u, p, m = inp
        sr = jnp.where(m, jnp.sum(u * zr, axis=-1), 0.0)
        return zr - p * sr[:, None], (sr, zr)

    _, (s, xres) = jax.lax.scan(
        step, z, (jnp.swapaxes(U, 0, 1), jnp.swapaxes(P, 0, 1), rmask.T),
        unroll=unroll(R),
    )
    return s.T, jnp.swapaxes(xres, 0, 1)


def n_eff(cfg, rf):
    """R' = R if n_data_R > 2N else R - 1 (doc, step 3b)."""
    nd_R = pick(rf.n_data, rf.n_reg - 1)
    return jnp.where(nd_R > 2 * cfg.n_in, rf.n_reg, rf.n_reg - 1)




def activation(cfg, rf, xn):
    """dx = xn - c, and w = kernel(q) of each RF (doc, step 2); w = 0 in
    inactive slots."""
    dx = xn[None, :] - rf.c
    return dx, jnp.where(rf.active, kernel(cfg, quad(cfg, rf.D, dx)), 0.0)


def participates(rf, w):
    """The RFs that learn a sample: active with w > 0.001 (doc, step 3)."""
    return rf.active & (w > W_UPDATE)


def new_rf(cfg, blank, near, w1, xn, yn):
    """The RF that step 4 adds at xn: a copy of the most active RF `near`'s
    metric, rates, beta0 and projection count if w1 > 0.1 w_gen and near is
    trustworthy, else the initial ones with beta0 = yn (doc, step 4)."""
    tmpl = (w1 > TEMPLATE_FRAC * cfg.w_gen) & near.trustworthy
    return blank._replace(
        active=jnp.asarray(True),
        c=xn,
        M=jnp.where(tmpl, near.M, blank.M),
        D=jnp.where(tmpl, near.D, blank.D),
        alpha=jnp.where(tmpl, near.alpha, blank.alpha),
        b=jnp.log(jnp.where(tmpl, near.alpha, blank.alpha) + 1e-10),
        beta0=jnp.where(tmpl, near.beta0, yn),
        n_reg=jnp.where(tmpl, near.n_reg, blank.n_reg),
    )


def needs_rf(cfg, w1):
    """Step 4: a sample whose largest activation is <= w_gen spawns an RF."""
    return w1 <= cfg.w_gen


def prunes(cfg, w2):
    """Step 4: one of the two most active RFs goes if w2 > w_prune (only
    when no RF was added)."""
    return w2 > cfg.w_prune


def trace_D(cfg, D):
    """trace(D) of one RF's metric."""
    return jnp.sum(D) if cfg.diag_only else jnp.trace(D)


def prune_first(cfg, D1, D2):
    """Whether pruning removes the most active RF (metric D1) rather than
    the second (D2) (doc, step 4): "wider" removes the smaller trace(D),
    "narrower" the larger."""
    t1, t2 = trace_D(cfg, D1), trace_D(cfg, D2)
    return t1 < t2 if cfg.prune_rule == "wider" else t1 > t2


def predicts(cfg, rf, w, cutoff):
    """The RFs that predict: trustworthy with w > cutoff (doc, "Prediction")."""
    return rf.active & rf.trustworthy & (w > cutoff)


def metric_update(cfg, rf, w, dx, s, SSs2, sum_w, sum_e_cv2, sum_e2, e, e_cv_star,
                   rmask):
    """Distance-metric update (doc, "Distance-metric update", step 3d) of
    each RF (leading axis).

    Returns (M, D, alpha, b, h, H, rr, ok0); the caller keeps the old values
    where ok0 (derivOk_0) or the RF's participation is false."""
    n = cfg.n_in
    g = cfg.penalty / n
    om0 = rf.omega[:, :1]
    nR = rf.n_reg
    derivok = rmask & (rf.n_data * om0 > 0.1)
    ok0 = derivok[:, 0]
    Ps = jnp.where(derivok, s / SSs2, 0.0)
    h_lev = w * rsum(Ps * s)
    W = sum_w[:, 0]
    nd_R = pick(rf.n_data, nR - 1)
    e_idx = jnp.where((nR > 1) & (nd_R <= 2 * n), nR - 2, nR - 1)
    E = pick(sum_e_cv2, e_idx)
    T = jnp.minimum(1.0, (sum_e2 / (E + 1e-10)) ** 4)
    Pse = e[:, None] * Ps
    ecs2 = e_cv_star * e_cv_star
    dJ1dw = (-E / W + ecs2 - rsum(2.0 * Pse * rf.H + 2.0 * Ps * Ps * rf.rr)) / W
    dwdq, d2wdq2 = kernel_derivs(cfg, w)
    M, D = rf.M, rf.D
    wW = w / W
    if cfg.diag_only:
        dx2 = dx * dx
        dqdM = 2.0 * M * dx2
        dJ2dM = 4.0 * g * D * M
        ex = lambda a: a[:, None]  # noqa: E731
        tri = None
    else:
        tri = jnp.triu(jnp.ones((n, n), dtype=bool))
        Mdx = matvec(M, dx)
        dqdM = jnp.where(tri, 2.0 * Mdx[:, :, None] * dx[:, None, :], 0.0)
        if n > SMALL:
            MD = jnp.einsum("kni,kim->knm", M, D, precision=HIGHEST)
        else:
            MD = rsum(M[:, :, :, None] * D[:, None, :, :], axis=2)
        dJ2dM = 4.0 * g * MD
        ex = lambda a: a[:, None, None]  # noqa: E731
    dwdM = ex(dwdq) * dqdM
    dJdM = ex(wW) * dJ2dM + dwdM * ex(dJ1dw)
    alpha, b, hm = rf.alpha, rf.b, rf.h
    Tx = ex(T)
    if cfg.meta:
        sPse = rsum(s * Pse, keepdims=True)
        d2J1dw2 = (
            2.0 * (e * e * h_lev / w - ecs2 / W)
            + E / (W * W)
            + rsum(4.0 * (Pse / W[:, None] + Ps * sPse) * rf.H)
        ) / W
        if cfg.diag_only:
            d2wdM2 = ex(d2wdq2) * dqdM * dqdM + 2.0 * ex(dwdq) * dx2
            d2J2dM2 = 4.0 * g * (D + 2.0 * M * M)
        else:
            d2wdM2 = ex(d2wdq2) * dqdM * dqdM + 2.0 * ex(dwdq) * (dx * dx)[:, None, :]
            Dmm = diag(D)
            rowsq = rsum(jnp.where(tri, M * M, 0.0))
            d2J2dM2 = 4.0 * g * (Dmm[:, None, :] + rowsq[:, :, None] + M * M)
        d2JdM2 = ex(wW) * d2J2dM2 + d2wdM2 * ex(dJ1dw) + dwdM * dwdM * ex(d2J1dw2)
        aux = jnp.clip(cfg.meta_rate * Tx * dJdM * hm, -0.1, 0.1)
        b = jnp.clip(b - aux, -10.0, 10.0)
        alpha = jnp.exp(b)
        hm = hm * jnp.maximum(0.0, 1.0 - alpha * d2JdM2 * Tx) - alpha * Tx * dJdM
    dM = alpha * Tx * dJdM
    if cfg.diag_only:
        maxM = rmax(jnp.abs(M))
        big = dM > 0.1 * ex(maxM)
        upd = ~big
    else:
        maxM = rmax(rmax(jnp.abs(jnp.where(tri, M, 0.0))))
        big = (dM > 0.1 * ex(maxM)) & tri
        upd = (~big) & tri
        # Entries below the diagonal are not parameters: keep them as they were.
        alpha = jnp.where(tri, alpha, rf.alpha)
        b = jnp.where(tri, b, rf.b)
        hm = jnp.where(tri, hm, rf.h)
    alpha = jnp.where(big, 0.5 * alpha, alpha)
    M = jnp.where(upd, M - dM, M)
    if cfg.diag_only:
        D = M * M
    else:
        if n > SMALL:
            D = jnp.einsum("kin,kim->knm", M, M, precision=HIGHEST)
        else:
            D = rsum(M[:, :, :, None] * M[:, :, None, :], axis=1)
    one_h = 1.0 - h_lev
    H = jnp.where(derivok, forget(rf.H, rf.omega) + (w / one_h * e_cv_star * T)[:, None] * s,
                  rf.H)
    rr = jnp.where(
        derivok, forget(rf.rr, rf.omega) + (w * w * ecs2 / one_h * T)[:, None] * s * s, rf.rr
    )
    return M, D, alpha, b, hm, H, rr, ok0


def learn(cfg: LWPRConfig, rf: RFState, blank: RFState, w, part, dx, xn, yn, keep=True):
    """Step 3 of the update (doc, steps 3a-3f): one sample (xn, yn) learned
    by each RF of `rf` (leading axis: any number of RFs, each independent)
    with activation w, offset dx = xn - c and participation mask part.

    The RFs' projection arrays may hold fewer columns than max_proj (any
    width above their n_reg); `blank` has the same width. RFs with part
    false come back unchanged (with keep false they come back changed: for
    a caller that discards them). Returns (rf, num, den, proj_overflow):
    num/den are sum w (yhat+beta0) and sum w over the trustworthy
    participating RFs (doc, step 3c)."""
    n, R = cfg.n_in, rf.U.shape[-2]
    K = w.shape[0]
    rs = jnp.arange(R)

    # Step 3a: weighted means with S = lambda_0 sum_w_0 (old values).
    S = forget(rf.sum_w[:, 0], rf.omega[:, 0])
    Sw = S + w
    x0 = (S[:, None] * rf.x0 + w[:, None] * xn) / Sw[:, None]
    var_x = (S[:, None] * rf.var_x + w[:, None] * jnp.square(xn - x0)) / Sw[:, None]
    beta0 = (S * rf.beta0 + w * yn) / Sw
    z = xn[None, :] - x0
    t = yn - beta0

    # Step 3b: incremental PLS.
    rmask = rs[None, :] < rf.n_reg[:, None]
    s_old, xres = _project(cfg, rf.U, rf.P, z, rmask)
    bs = jnp.where(rmask, rf.beta * s_old, 0.0)
    if R <= SMALL:
        acc, cols = 0.0, []
        for r in range(R):
            acc = acc + bs[:, r]
            cols.append(t - acc)
        e_cv = jnp.stack(cols, axis=-1)
    else:
        e_cv = t[:, None] - jnp.cumsum(bs, axis=-1)
    ytar = jnp.concatenate([t[:, None], e_cv[:, :-1]], axis=-1)
    om = rf.omega
    om3 = om[..., None]
    wc = w[:, None]
    sum_w = jnp.where(rmask, forget(rf.sum_w, om) + wc, rf.sum_w)
    # lambda_slow = 0.9 + 0.1 lambda = 1 - 0.1 omega
    SXY = forget(rf.SXresYres, 0.1 * om3) + (wc * ytar)[..., None] * xres
    nrm2 = rsum(SXY * SXY)
    okn = nrm2 > 1e-24
    U = jnp.where(okn[..., None], SXY * jax.lax.rsqrt(jnp.where(okn, nrm2, 1.0))[..., None],
                  rf.U)
    SSs2 = forget(rf.SSs2, om) + wc * s_old * s_old
    SSYres = forget(rf.SSYres, om) + wc * ytar * s_old
    SSXres = forget(rf.SSXres, om3) + (wc * s_old)[..., None] * xres
    beta = SSYres / SSs2
    P = SSXres / SSs2[..., None]
    m3 = rmask[..., None]
    SXY = jnp.where(m3, SXY, rf.SXresYres)
    U = jnp.where(m3, U, rf.U)
    SSXres = jnp.where(m3, SSXres, rf.SSXres)
    P = jnp.where(m3, P, rf.P)
    SSs2 = jnp.where(rmask, SSs2, rf.SSs2)
    SSYres = jnp.where(rmask, SSYres, rf.SSYres)
    beta = jnp.where(rmask, beta, rf.beta)
    om_R = pick(om, rf.n_reg - 1)
    SSp = forget(rf.SSp, om_R) + rsum(jnp.where(rmask, wc * wc * s_old * s_old / SSs2, 0.0))
    s_new, _ = _project(cfg, U, P, z, rmask)
    neff = n_eff(cfg, rf)  # uses the old n_data (before step f)
    yhat = rsum(jnp.where(rs[None, :] < neff[:, None], beta * s_new, 0.0))
    e = t - yhat
    e_cv_star = jnp.where(neff > 0, pick(e_cv, neff - 1), t)
    err_ok = rf.n_data[:, 0] * om[:, 0] > 0.1
    sum_e2 = jnp.where(err_ok, forget(rf.sum_e2, om_R) + w * e * e, rf.sum_e2)
    sum_e_cv2 = jnp.where(err_ok[:, None] & rmask, forget(rf.sum_e_cv2, om) + wc * e_cv * e_cv,
                          rf.sum_e_cv2)
    trust = rf.trustworthy | (rf.n_data[:, 0] > 2 * n)

    # Step 3c: contribution to the returned prediction.
    contrib = part & trust
    num = jnp.sum(jnp.where(contrib, w * (yhat + beta0), 0.0))
    den = jnp.sum(jnp.where(contrib, w, 0.0))

    # Step 3d: distance metric.
    M, D, alpha, b, hm, H, rr = rf.M, rf.D, rf.alpha, rf.b, rf.h, rf.H, rf.rr
    if cfg.update_D:
        Mn, Dn, An, bn, hn, Hn, rrn, ok0 = metric_update(
            cfg, rf, w, dx, s_new, SSs2, sum_w, sum_e_cv2, sum_e2, e, e_cv_star, rmask)
        sel = ok0.reshape((K,) + (1,) * (M.ndim - 1))
        M = jnp.where(sel, Mn, M)
        D = jnp.where(sel, Dn, D)
        alpha = jnp.where(sel, An, alpha)
        b = jnp.where(sel, bn, b)
        hm = jnp.where(sel, hn, hm)
        H = jnp.where(ok0[:, None], Hn, H)
        rr = jnp.where(ok0[:, None], rrn, rr)

    # Step 3e: projection adding (only if R < N; capped by max_proj).
    nR = rf.n_reg
    mse = sum_e_cv2 / sum_w + 1e-10
    mse_R = pick(mse, nR - 1)
    mse_R1 = pick(mse, jnp.maximum(nR - 2, 0))
    nd_R = pick(rf.n_data, nR - 1)
    want = (
        part & (nR < n) & (nR >= 2)
        & (mse_R < cfg.add_threshold * mse_R1)
        & (nd_R > 0.99 * rf.n_data[:, 0])
        & (nd_R * om_R > 0.5)
    )
    add = want & (nR < cfg.n_proj)
    proj_overflow = jnp.sum(want & ~add).astype(jnp.int32)
    newcol = add[:, None] & (rs[None, :] == nR[:, None])
    nc3 = newcol[..., None]
    eyeRN = blank.U
    U = jnp.where(nc3, eyeRN, U)
    P = jnp.where(nc3, eyeRN, P)
    SXY = jnp.where(nc3, 0.0, SXY)
    SSXres = jnp.where(nc3, 0.0, SSXres)
    SSs2 = jnp.where(newcol, cfg.init_S2, SSs2)
    sum_w = jnp.where(newcol, 1e-10, sum_w)
    om = jnp.where(newcol, 1.0 - cfg.init_lambda, om)
    n_data = jnp.where(newcol, 0.0, rf.n_data)
    SSYres = jnp.where(newcol, 0.0, SSYres)
    beta = jnp.where(newcol, 0.0, beta)
    H = jnp.where(newcol, 0.0, H)
    rr = jnp.where(newcol, 0.0, rr)
    sum_e_cv2 = jnp.where(newcol, 0.0, sum_e_cv2)
    s_keep = jnp.where(newcol, 0.0, s_new)
    SSp = jnp.where(add, 0.0, SSp)
    n_reg = nR + add.astype(nR.dtype)

    # Step 3f: data counts and forgetting schedule of every projection
    # (including one added in 3e).
    rmask2 = rs[None, :] < n_reg[:, None]
    n_data = jnp.where(rmask2, forget(n_data, om) + 1.0, n_data)
    # lambda <- tau lambda + final (1 - tau)  <=>  omega <- tau omega + (1 - final)(1 - tau)
    om = jnp.where(rmask2, cfg.tau_lambda * om + (1.0 - cfg.final_lambda) * (1.0 - cfg.tau_lambda),
                   om)

    new = RFState(
        active=rf.active, trustworthy=trust, n_reg=n_reg, c=rf.c, M=M, D=D, alpha=alpha,
        b=b, h=hm, x0=x0, var_x=var_x, beta0=beta0, U=U, P=P, SXresYres=SXY,
        SSXres=SSXres, SSs2=SSs2, SSYres=SSYres, beta=beta, H=H, rr=rr, sum_w=sum_w,
        sum_e_cv2=sum_e_cv2, n_data=n_data, omega=om, s=s_keep, sum_e2=sum_e2, SSp=SSp,
    )

    def keep_part(a_new, a_old):
        return jnp.where(part.reshape((K,) + (1,) * (a_new.ndim - 1)), a_new, a_old)

    if keep:
        new = jax.tree_util.tree_map(keep_part, new, rf)
    return new, num, den, proj_overflow


def _local(cfg, rf, xn, w, mask):
    """Per-RF local predictions (doc, "Prediction"): s, the projections of
    xn - x0 with U, P, R' (neff) and its column mask, and yhat_k."""
    R = rf.U.shape[-2]
    rs = jnp.arange(R)
    rmask = rs[None, :] < rf.n_reg[:, None]
    s, _ = _project(cfg, rf.U, rf.P, xn[None, :] - rf.x0, rmask)
    neff = n_eff(cfg, rf)
    emask = rs[None, :] < neff[:, None]
    yloc = rf.beta0 + rsum(jnp.where(emask, rf.beta * s, 0.0))
    return s, neff, emask, yloc


def predict_terms(cfg, rf, xn, w, mask):
    """Each RF's terms of the prediction (doc, "Prediction"): w, w yhat_k,
    w sigma2_k and w yhat_k^2, 0 outside mask; `predict_from_sums` takes
    their sums over the RFs."""
    s, neff, emask, yloc = _local(cfg, rf, xn, w, mask)
    idx = jnp.maximum(neff - 1, 0)
    lev = rsum(jnp.where(emask, s * s / rf.SSs2, 0.0))
    sig2 = pick(rf.sum_e_cv2, idx) / (pick(rf.sum_w, idx) - rf.SSp) * (1.0 + w * lev)
    return (jnp.where(mask, w, 0.0), jnp.where(mask, w * yloc, 0.0),
            jnp.where(mask, w * sig2, 0.0), jnp.where(mask, w * yloc * yloc, 0.0))


def predict_from_sums(sw, swy, swsig, swyy):
    """Prediction y and confidence conf from the sums of `predict_terms`; 0
    and 1e20 where no RF predicts."""
    any_ = sw > 0
    sw_safe = jnp.where(any_, sw, 1.0)
    y = jnp.where(any_, swy / sw_safe, 0.0)
    var = swsig + swyy - swy * y
    conf = jnp.where(any_, jnp.sqrt(jnp.abs(var)) / sw_safe, 1e20)
    return y, conf


def predict(cfg, rf, xn, w, mask):
    """Prediction y and confidence conf (normalised units) of one submodel
    from the RFs in mask (doc, "Prediction"); 0 and 1e20 if mask is empty."""
    return predict_from_sums(*(jnp.sum(t) for t in predict_terms(cfg, rf, xn, w, mask)))


def slope(cfg, rf, emask):
    """d yhat_k / d xn of each local model: sum_{r<=R'} beta_r G_r u_r, by the
    reverse recursion g_r = g_{r+1} + (beta_r - p_r . g_{r+1}) u_r."""
    beta = jnp.where(emask, rf.beta, 0.0)

    def step(g, inp):
        u, p, bt = inp
        a = bt - rsum(p * g)
        return g + a[:, None] * u, None

    g0 = jnp.zeros(rf.c.shape, rf.c.dtype)
    g, _ = jax.lax.scan(
        step, g0, (jnp.swapaxes(rf.U, 0, 1), jnp.swapaxes(rf.P, 0, 1), beta.T),
        reverse=True, unroll=unroll(rf.U.shape[-2]))
    return g


def jacobian_terms(cfg, rf, xn, dx, w, mask):
    """Each RF's terms of the Jacobian (doc, "Jacobian dy/dx"): w, w yhat_k,
    yhat_k dw_k/dx + w_k slope_k and dw_k/dx (the last two (K, N)), 0
    outside mask; `jacobian_from_sums` takes their sums over the RFs."""
    s, neff, emask, yloc = _local(cfg, rf, xn, w, mask)
    wm = jnp.where(mask, w, 0.0)
    dwdq, _ = kernel_derivs(cfg, w)
    Ddx = rf.D * dx if cfg.diag_only else matvec(rf.D, dx)
    dwdx = jnp.where(mask[:, None], 2.0 * dwdq[:, None] * Ddx, 0.0)
    slope_k = slope(cfg, rf, emask)
    num = (jnp.where(mask, yloc, 0.0)[:, None] * dwdx
           + wm[:, None] * jnp.where(mask[:, None], slope_k, 0.0))
    return wm, jnp.where(mask, w * yloc, 0.0), num, dwdx


def jacobian_from_sums(sw, swy, num, dwdx):
    """Prediction y and dy/dxn from the sums of `jacobian_terms`; 0 where no
    RF predicts."""
    any_ = sw > 0
    sw_safe = jnp.where(any_, sw, 1.0)
    y = jnp.where(any_, swy / sw_safe, 0.0)
    dy = jnp.where(any_, (num - y * dwdx) / sw_safe, 0.0)
    return y, dy


def jacobian(cfg, rf, xn, dx, w, mask):
    """Prediction y and dy/dxn (normalised units) of one submodel from the
    RFs in mask (doc, "Jacobian dy/dx"); 0 where mask is empty."""
    return jacobian_from_sums(*(jnp.sum(t, axis=0) for t in jacobian_terms(
        cfg, rf, xn, dx, w, mask)))
