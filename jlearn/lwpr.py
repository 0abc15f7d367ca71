"""Locally Weighted Projection Regression as pure, jittable state transforms.

Implements ``docs/lwpr-algorithm.md`` (Vijayakumar, D'Souza & Schaal 2005, as
the C/MATLAB library 1.2.x computes it): one submodel per output dimension,
incremental PLS with projection adding, distance-metric adaptation (diagonal
or full, optionally with incremental delta-bar-delta meta learning), RF
creation from neighbour templates, pruning, the forgetting schedule,
prediction with cutoff and confidence, and the analytic Jacobian.

Layout: fixed capacity. Every submodel holds ``max_rfs`` RF slots with an
``active`` mask and ``max_proj`` projection columns with a per-RF count
``n_reg``; every array of the state has the leading axes ``(n_out, max_rfs)``.
With ``diag_only`` the metric arrays (M, D, alpha, b, h) are N-vectors
(the reference only reads and writes their diagonals then). Masked slots and
columns are excluded with ``jnp.where`` and contribute exactly nothing.
An update gathers the slots whose RFs take part in it (``learn_chunk`` at a
time, the first round sized to them) and learns in those only; under vmap
on the CPU the batch's models gather theirs together (`_pool`, ``batch_pool``),
so a batch learns about as many slots as take part in all its models; ``fit``
carries the slots packed into two arrays (`_pack`). Update, predict and Jacobian compute only as many
projection columns as the RFs use (`_width_switch`: a few compiled widths,
one branch taken per call), so spare ``max_proj`` capacity costs nothing.

All functions handle ONE model; batch with ``jax.vmap`` over states.

Choices where the doc leaves room or the reference is inconsistent:
- pruning removes the RF with the larger trace(D) (the doc's rule;
  ``prune_rule="wider"`` removes the other one, as the C library's code
  does, which its own 25-D demo runs);
- step 3f also ages a projection added in step 3e (as the C library does);
- the bisquare kernel is (1 - q/4)^2 for q < 4 (the C library; the doc's
  table says q < 2, which makes w discontinuous);
- the forgetting factors are stored as omega = 1 - lambda (see `_forget`),
  algebraically identical and accurate in float32;
- a sample with a non-finite entry is skipped as a whole (all outputs).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "LWPRConfig",
    "LWPRState",
    "RFState",
    "init",
    "update",
    "predict",
    "jacobian",
    "activations",
    "log_activations",
    "num_rfs",
    "fit",
    "save",
    "load",
]

# Fixed constants of the reference library (doc, "Fixed constants").
W_UPDATE = 0.001  # an RF takes part in an update only if w > this
TEMPLATE_FRAC = 0.1  # a new RF copies its neighbour if w_max > 0.1 w_gen
KERNELS = ("gaussian", "bisquare")
PRUNE_RULES = ("narrower", "wider")  # the RF that pruning removes
BATCH_POOLS = ("auto", "joined", "separate")  # how a vmapped batch gathers its RFs


# --------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------


def _to_tuple(v):
    """Scalar -> float, vector -> tuple, matrix -> tuple of tuples (hashable)."""
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0:
        return float(a)
    if a.ndim == 1:
        return tuple(float(e) for e in a)
    if a.ndim == 2:
        return tuple(tuple(float(e) for e in row) for row in a)
    raise ValueError(f"expected a scalar, vector or matrix, got shape {a.shape}")


@dataclasses.dataclass(frozen=True)
class LWPRConfig:
    """Static LWPR configuration (hashable; pass as a static jit argument).

    Every parameter of the algorithm doc with the reference's defaults, plus
    ``n_out``, ``max_rfs`` (RF slots per output), ``max_proj`` (projection
    slots; None -> n_in, the reference's behaviour), ``kernel`` and
    ``learn_chunk``: the participating RFs of a sample are gathered and
    learned this many slots at a time (as many rounds as needed, so the
    result is the same), instead of computing every one of the ``max_rfs``
    slots; 0 computes every slot. ``batch_pool``: under vmap, "joined" makes
    the B models share the rounds (B * learn_chunk slots a round, from any
    of them), "separate" gives each model its own rounds (as many, and the
    first as large, as the batch's busiest model needs), and "auto" (the
    default) takes "joined" on the CPU and "separate" on other backends:
    on a GPU the joined pool's gathers and scatters over the whole batch
    cost more than they save (2.3x slower than separate rounds on an H200 at
    B = 32768; results/bench/lwpr_throughput_gpu.md). ``chunk_buckets``: how many sizes the
    first round is compiled for (learn_chunk halved chunk_buckets - 1 times:
    8 and 16 by default); it takes the smallest that holds the participating
    RFs (1: always learn_chunk). ``proj_buckets``: how many projection
    widths (from the smallest useful one up to max_proj, geometric) the
    kernels are compiled for; each call computes only the smallest width
    that covers the projections in use (1: always all max_proj columns;
    more buckets, closer fit, longer compile). ``prune_rule``: which of the
    two most active RFs pruning removes: "narrower" (the larger trace(D);
    the doc, the reference's documentation and MATLAB code) or "wider" (the
    smaller trace(D); the reference's C code).
    ``init_D``/``init_alpha`` accept a scalar, a vector (diagonal) or a
    matrix; ``norm_in``/``norm_out`` a scalar or a vector.
    """

    n_in: int
    n_out: int = 1
    max_rfs: int = 128
    norm_in: float | tuple = 1.0
    norm_out: float | tuple = 1.0
    init_D: float | tuple = 25.0
    init_alpha: float | tuple = 50.0
    diag_only: bool = True
    update_D: bool = True
    meta: bool = False
    meta_rate: float = 250.0
    penalty: float = 1e-6
    w_gen: float = 0.1
    w_prune: float = 1.0
    init_lambda: float = 0.999
    final_lambda: float = 0.99999
    tau_lambda: float = 0.9999
    init_S2: float = 1e-10
    add_threshold: float = 0.5
    kernel: str = "gaussian"
    max_proj: int | None = None
    learn_chunk: int = 16
    chunk_buckets: int = 2
    proj_buckets: int = 4
    prune_rule: str = "narrower"
    batch_pool: str = "auto"

    def __post_init__(self):
        def bad(field, value, why):
            raise ValueError(f"LWPRConfig.{field}={value!r}: {why}")

        for f in ("n_in", "n_out", "max_rfs"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                bad(f, v, "must be an int")
            if v < 1:
                bad(f, v, "must be >= 1")
            object.__setattr__(self, f, int(v))
        lc = self.learn_chunk
        if isinstance(lc, bool) or not isinstance(lc, (int, np.integer)) or lc < 0:
            bad("learn_chunk", lc, "must be an int >= 0")
        object.__setattr__(self, "learn_chunk", int(lc))
        for f in ("chunk_buckets", "proj_buckets"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                bad(f, v, "must be an int >= 1")
            object.__setattr__(self, f, int(v))
        n = self.n_in
        for f in ("diag_only", "update_D", "meta"):
            v = getattr(self, f)
            if not isinstance(v, (bool, np.bool_)):
                bad(f, v, "must be a bool")
            object.__setattr__(self, f, bool(v))
        if self.kernel not in KERNELS:
            bad("kernel", self.kernel, f"must be one of {KERNELS}")
        if self.prune_rule not in PRUNE_RULES:
            bad("prune_rule", self.prune_rule, f"must be one of {PRUNE_RULES}")
        if self.batch_pool not in BATCH_POOLS:
            bad("batch_pool", self.batch_pool, f"must be one of {BATCH_POOLS}")
        mp = self.max_proj
        if mp is not None:
            if isinstance(mp, bool) or not isinstance(mp, (int, np.integer)):
                bad("max_proj", mp, "must be an int or None")
            lo = min(2, n)
            if not lo <= mp <= n:
                bad("max_proj", mp, f"must lie in [{lo}, n_in={n}]")
            object.__setattr__(self, "max_proj", int(mp))
        # Scalar parameters.
        for f in ("meta_rate", "penalty", "w_gen", "w_prune", "init_lambda",
                  "final_lambda", "tau_lambda", "init_S2", "add_threshold"):
            v = getattr(self, f)
            try:
                fv = float(v)
            except (TypeError, ValueError):
                bad(f, v, "must be a real number")
            if not np.isfinite(fv):
                bad(f, v, "must be finite")
            object.__setattr__(self, f, fv)
        if not 0.0 < self.w_gen < 1.0:
            bad("w_gen", self.w_gen, "must lie in (0, 1)")
        if not self.w_prune > 0.0:
            bad("w_prune", self.w_prune, "must be > 0 (>= 1 disables pruning)")
        for f in ("init_lambda", "final_lambda"):
            if not 0.0 < getattr(self, f) <= 1.0:
                bad(f, getattr(self, f), "must lie in (0, 1]")
        if not 0.0 <= self.tau_lambda <= 1.0:
            bad("tau_lambda", self.tau_lambda, "must lie in [0, 1]")
        for f in ("meta_rate", "penalty"):
            if getattr(self, f) < 0.0:
                bad(f, getattr(self, f), "must be >= 0")
        for f in ("init_S2", "add_threshold"):
            if not getattr(self, f) > 0.0:
                bad(f, getattr(self, f), "must be > 0")
        # Array-valued parameters, stored as nested tuples.
        for f, size in (("norm_in", n), ("norm_out", self.n_out)):
            v = getattr(self, f)
            try:
                a = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                bad(f, v, "must be a scalar or a vector of numbers")
            if a.ndim > 1 or (a.ndim == 1 and a.shape[0] != size):
                bad(f, v, f"must be a scalar or a vector of length {size}")
            if not np.all(np.isfinite(a)) or not np.all(a > 0):
                bad(f, v, "entries must be finite and > 0")
            object.__setattr__(self, f, _to_tuple(a))
        for f in ("init_D", "init_alpha"):
            v = getattr(self, f)
            try:
                a = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                bad(f, v, "must be a scalar, vector or matrix of numbers")
            if not (a.ndim == 0 or a.shape == (n,) or a.shape == (n, n)):
                bad(f, v, f"must be a scalar, a vector ({n},) or a matrix ({n}, {n})")
            if not np.all(np.isfinite(a)):
                bad(f, v, "entries must be finite")
            object.__setattr__(self, f, _to_tuple(a))
        D = self.init_D_matrix()
        if not np.allclose(D, D.T, rtol=1e-12, atol=0.0):
            bad("init_D", self.init_D, "must be symmetric")
        try:
            np.linalg.cholesky(D)
        except np.linalg.LinAlgError:
            bad("init_D", self.init_D, "must be positive definite")
        if self.diag_only and np.any(D != np.diag(np.diag(D))):
            bad("init_D", self.init_D, "must be diagonal when diag_only=True")
        A = self.init_alpha_matrix()
        if not np.all(A > 0):
            bad("init_alpha", self.init_alpha, "entries must be > 0")

    # Derived values (NumPy, float64) ---------------------------------------
    @property
    def n_proj(self) -> int:
        """Projection slots per RF (max_proj, default n_in)."""
        return self.n_in if self.max_proj is None else self.max_proj

    @property
    def init_n_reg(self) -> int:
        """Projections of a fresh RF: 2 if N > 1 else 1 (doc, constants)."""
        return 2 if self.n_in > 1 else 1

    def _mat(self, v) -> np.ndarray:
        a = np.asarray(v, dtype=np.float64)
        n = self.n_in
        if a.ndim == 0:
            return a * np.eye(n)
        if a.ndim == 1:
            return np.diag(a)
        return a.copy()

    def init_D_matrix(self) -> np.ndarray:
        return self._mat(self.init_D)

    def init_alpha_matrix(self) -> np.ndarray:
        a = np.asarray(self.init_alpha, dtype=np.float64)
        if a.ndim == 0:
            return np.full((self.n_in, self.n_in), float(a))
        if a.ndim == 1:
            # A vector sets the diagonal; off-diagonal rates take its mean.
            m = np.full((self.n_in, self.n_in), float(np.mean(a)))
            np.fill_diagonal(m, a)
            return m
        return a.copy()

    def init_M_matrix(self) -> np.ndarray:
        """Upper-triangular M with M^T M = init_D (M = chol(init_D))."""
        return np.linalg.cholesky(self.init_D_matrix()).T.copy()

    def norm_in_vector(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.norm_in, np.float64), (self.n_in,)).copy()

    def norm_out_vector(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.norm_out, np.float64), (self.n_out,)).copy()

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, s: str) -> "LWPRConfig":
        return cls(**json.loads(s))


# --------------------------------------------------------------------------
# State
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


class LWPRState(NamedTuple):
    """One LWPR model: the RF slots plus counters."""

    rfs: RFState
    n_overflow: jax.Array  # (n_out,) RFs not created: capacity full
    n_proj_overflow: jax.Array  # (n_out,) projection adds refused by max_proj
    n_pruned: jax.Array  # (n_out,) RFs removed by pruning
    n_skipped: jax.Array  # () non-finite samples ignored
    n_updates: jax.Array  # () samples learned


def _fdtype():
    """Float dtype of the current precision mode (follows jax_enable_x64)."""
    return jnp.asarray(0.0).dtype


def _metric_init(cfg: LWPRConfig, dt):
    """init M, D, alpha in the state layout (vectors with diag_only)."""
    M = cfg.init_M_matrix()
    D = cfg.init_D_matrix()
    A = cfg.init_alpha_matrix()
    if cfg.diag_only:
        M, D, A = np.diag(M).copy(), np.diag(D).copy(), np.diag(A).copy()
    return (jnp.asarray(M, dt), jnp.asarray(D, dt), jnp.asarray(A, dt))


def _blank_rf(cfg: LWPRConfig, dt) -> RFState:
    """A fresh RF (doc, "A new RF") centred at 0, inactive, for one slot."""
    n, R = cfg.n_in, cfg.n_proj
    M, D, A = _metric_init(cfg, dt)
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


def init(cfg: LWPRConfig) -> LWPRState:
    """An empty model: every slot inactive, counters zero."""
    dt = _fdtype()
    blank = _blank_rf(cfg, dt)
    K, O = cfg.max_rfs, cfg.n_out
    rfs = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (O, K) + a.shape).copy(), blank
    )
    zi = jnp.zeros((O,), jnp.int32)
    return LWPRState(rfs, zi, zi, zi, jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32))


def num_rfs(state: LWPRState) -> jax.Array:
    """(n_out,) number of active RFs per output."""
    return jnp.sum(state.rfs.active, axis=-1).astype(jnp.int32)


# --------------------------------------------------------------------------
# Kernel and projection helpers (one submodel, vectorised over K slots)
# --------------------------------------------------------------------------


SMALL = 8  # axes up to this size are reduced by unrolled adds


def _rsum(x, axis=-1, keepdims=False):
    """Sum over one axis. Small axes are summed by unrolled adds, which keeps
    the work inside one elementwise fusion (a separate reduction kernel per
    sum costs more than the arithmetic at these sizes)."""
    n = x.shape[axis]
    if n > SMALL:
        return jnp.sum(x, axis=axis, keepdims=keepdims)
    out = jax.lax.index_in_dim(x, 0, axis, keepdims=keepdims)
    for i in range(1, n):
        out = out + jax.lax.index_in_dim(x, i, axis, keepdims=keepdims)
    return out


def _rmax(x, axis=-1):
    """Max over one axis, unrolled for small axes (see _rsum)."""
    n = x.shape[axis]
    if n > SMALL:
        return jnp.max(x, axis=axis)
    out = jax.lax.index_in_dim(x, 0, axis, keepdims=False)
    for i in range(1, n):
        out = jnp.maximum(out, jax.lax.index_in_dim(x, i, axis, keepdims=False))
    return out


def _matvec(A, v):
    """(K, N, N) @ (K, N) -> (K, N)."""
    if A.shape[-1] > SMALL:
        return jnp.einsum("kij,kj->ki", A, v)
    return _rsum(A * v[:, None, :], axis=-1)


def _diag(A):
    """Diagonals (K, N) of (K, N, N) matrices, without a gather."""
    eye = jnp.eye(A.shape[-1], dtype=bool)
    return _rsum(jnp.where(eye, A, 0.0))


def _quad(cfg, D, dx):
    """q = dx^T D dx per RF (doc, update step 2)."""
    if cfg.diag_only:
        return _rsum(D * dx * dx)
    return _rsum(_matvec(D, dx) * dx)


def _kernel(cfg, q):
    """w(q): gaussian exp(-q/2); bisquare (1-q/4)^2 where 1 - q/4 > 0, else 0.

    The bisquare support is q < 4, as the reference computes it
    (lwpr_aux.c: w = 1 - q/4, 0 if negative, then squared), so that w is
    continuous; the doc's table says "q < 2", which would make w jump from
    1/4 to 0."""
    if cfg.kernel == "gaussian":
        return jnp.exp(-0.5 * q)
    a = 1.0 - 0.25 * q
    return jnp.where(a > 0.0, a * a, 0.0)


def _log_kernel(cfg, q):
    """log w(q) computed from q (finite far from the centre for gaussian)."""
    if cfg.kernel == "gaussian":
        return -0.5 * q
    a = 1.0 - 0.25 * q
    return jnp.where(a > 0.0, 2.0 * jnp.log(jnp.where(a > 0.0, a, 1.0)), -jnp.inf)


def _kernel_derivs(cfg, w):
    """dw/dq and d2w/dq2 as functions of w (doc, distance-metric update)."""
    if cfg.kernel == "gaussian":
        return -0.5 * w, 0.25 * w
    return -0.5 * jnp.sqrt(w), jnp.where(w > 0.0, 0.125, 0.0)


def _forget(x, omega):
    """lambda x, computed as x - omega x with omega = 1 - lambda stored.

    lambda approaches 0.99999, where a float32 lambda has ~0.5% error in
    1 - lambda and its schedule stalls below the float32 spacing; storing
    omega keeps the forgetting rate accurate in float32."""
    return x - omega * x


def _unroll(R):
    return True if R <= 8 else 1


def _project(cfg, U, P, z, rmask):
    """Sequential PLS projection: s_r = U_r . z_r, z_{r+1} = z_r - P_r s_r.

    U, P: (K, R, N); z: (K, N); rmask (K, R). Returns s (K, R) (0 in unused
    columns) and xres (K, R, N), the z_r of each stage."""
    R = U.shape[-2]
    if R <= SMALL:
        s, xres, zr = [], [], z
        for r in range(R):
            sr = jnp.where(rmask[:, r], _rsum(U[:, r] * zr), 0.0)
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
        unroll=_unroll(R),
    )
    return s.T, jnp.swapaxes(xres, 0, 1)


def _pick(a, idx):
    """a[k, idx[k]] for a (K, R), by a one-hot sum (no gather)."""
    R = a.shape[-1]
    oh = jnp.arange(R)[None, :] == idx[:, None]
    return _rsum(jnp.where(oh, a, 0.0))


def _n_eff(cfg, rf):
    """R' = R if n_data_R > 2N else R - 1 (doc, step 3b)."""
    nd_R = _pick(rf.n_data, rf.n_reg - 1)
    return jnp.where(nd_R > 2 * cfg.n_in, rf.n_reg, rf.n_reg - 1)


# Projection widths: the columns past every RF's n_reg hold nothing that an
# update, prediction or Jacobian reads or changes, so the kernels run on the
# first k columns only, for the smallest compiled k that covers the RFs in
# use. Results equal those on all columns: the sums over columns add the
# same terms in the same order (for max_proj > 8, whose sums over all columns
# are reduction kernels, up to rounding).

_PROJ_VEC = ("U", "P", "SXresYres", "SSXres")  # (..., R, N)
_PROJ_SCAL = ("SSs2", "SSYres", "beta", "H", "rr", "sum_w", "sum_e_cv2", "n_data", "omega", "s")


def _widths(cfg: LWPRConfig) -> tuple:
    """Compiled projection widths, ascending, the last n_proj: proj_buckets
    geometric steps from init_n_reg + 1 (a fresh RF and the column it may add)."""
    R, nb = cfg.n_proj, cfg.proj_buckets
    lo = min(R, cfg.init_n_reg + 1)
    if nb <= 1 or lo >= R:
        return (R,)
    return tuple(sorted({int(round(lo * (R / lo) ** (i / (nb - 1)))) for i in range(nb)}))


def _cols(rf: RFState, k: int) -> RFState:
    """The first k projection columns of every slot (any leading axes)."""
    return rf._replace(**{f: getattr(rf, f)[..., :k, :] for f in _PROJ_VEC},
                       **{f: getattr(rf, f)[..., :k] for f in _PROJ_SCAL})


def _uncols(full: RFState, sub: RFState) -> RFState:
    """full with its first k columns (k: sub's width) and other fields from sub."""
    k = sub.U.shape[-2]
    return sub._replace(**{f: getattr(full, f).at[..., :k, :].set(getattr(sub, f))
                           for f in _PROJ_VEC},
                        **{f: getattr(full, f).at[..., :k].set(getattr(sub, f))
                           for f in _PROJ_SCAL})


@jax.custom_batching.custom_vmap
def _lanes_max(i):
    """i; under vmap the max over the lanes, unbatched, so that a
    `lax.switch` on it stays one branch for all lanes (a batched index would
    run every branch)."""
    return i


@_lanes_max.def_vmap
def _lanes_max_rule(axis_size, in_batched, i):
    del axis_size
    # The max goes through _lanes_max again, so that an enclosing vmap
    # takes the max over its lanes too.
    return (_lanes_max(jnp.max(i, axis=0)) if in_batched[0] else i), False


def _width_switch(cfg: LWPRConfig, need, fn, *args):
    """fn(k, *args) for the smallest width k of `_widths` with k >= need
    (traced int; the largest width if none), through `lax.switch`."""
    ws = _widths(cfg)
    if len(ws) == 1:
        return fn(ws[0], *args)
    idx = jnp.minimum(jnp.searchsorted(jnp.asarray(ws), need), len(ws) - 1)
    return jax.lax.switch(_lanes_max(idx), [functools.partial(fn, k) for k in ws], *args)


# --------------------------------------------------------------------------
# Update of one submodel
# --------------------------------------------------------------------------


def _metric_update(cfg, rf, w, dx, s, SSs2, sum_w, sum_e_cv2, sum_e2, e, e_cv_star,
                   rmask):
    """Distance-metric update (doc, "Distance-metric update", step 3d), all K.

    Returns (M, D, alpha, b, h, H, rr, ok0); the caller keeps the old values
    where ok0 (derivOk_0) or the RF's participation is false."""
    n = cfg.n_in
    g = cfg.penalty / n
    om0 = rf.omega[:, :1]
    nR = rf.n_reg
    derivok = rmask & (rf.n_data * om0 > 0.1)
    ok0 = derivok[:, 0]
    Ps = jnp.where(derivok, s / SSs2, 0.0)
    h_lev = w * _rsum(Ps * s)
    W = sum_w[:, 0]
    nd_R = _pick(rf.n_data, nR - 1)
    e_idx = jnp.where((nR > 1) & (nd_R <= 2 * n), nR - 2, nR - 1)
    E = _pick(sum_e_cv2, e_idx)
    T = jnp.minimum(1.0, (sum_e2 / (E + 1e-10)) ** 4)
    Pse = e[:, None] * Ps
    ecs2 = e_cv_star * e_cv_star
    dJ1dw = (-E / W + ecs2 - _rsum(2.0 * Pse * rf.H + 2.0 * Ps * Ps * rf.rr)) / W
    dwdq, d2wdq2 = _kernel_derivs(cfg, w)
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
        Mdx = _matvec(M, dx)
        dqdM = jnp.where(tri, 2.0 * Mdx[:, :, None] * dx[:, None, :], 0.0)
        if n > SMALL:
            MD = jnp.einsum("kni,kim->knm", M, D)
        else:
            MD = _rsum(M[:, :, :, None] * D[:, None, :, :], axis=2)
        dJ2dM = 4.0 * g * MD
        ex = lambda a: a[:, None, None]  # noqa: E731
    dwdM = ex(dwdq) * dqdM
    dJdM = ex(wW) * dJ2dM + dwdM * ex(dJ1dw)
    alpha, b, hm = rf.alpha, rf.b, rf.h
    Tx = ex(T)
    if cfg.meta:
        sPse = _rsum(s * Pse, keepdims=True)
        d2J1dw2 = (
            2.0 * (e * e * h_lev / w - ecs2 / W)
            + E / (W * W)
            + _rsum(4.0 * (Pse / W[:, None] + Ps * sPse) * rf.H)
        ) / W
        if cfg.diag_only:
            d2wdM2 = ex(d2wdq2) * dqdM * dqdM + 2.0 * ex(dwdq) * dx2
            d2J2dM2 = 4.0 * g * (D + 2.0 * M * M)
        else:
            d2wdM2 = ex(d2wdq2) * dqdM * dqdM + 2.0 * ex(dwdq) * (dx * dx)[:, None, :]
            Dmm = _diag(D)
            rowsq = _rsum(jnp.where(tri, M * M, 0.0))
            d2J2dM2 = 4.0 * g * (Dmm[:, None, :] + rowsq[:, :, None] + M * M)
        d2JdM2 = ex(wW) * d2J2dM2 + d2wdM2 * ex(dJ1dw) + dwdM * dwdM * ex(d2J1dw2)
        aux = jnp.clip(cfg.meta_rate * Tx * dJdM * hm, -0.1, 0.1)
        b = jnp.clip(b - aux, -10.0, 10.0)
        alpha = jnp.exp(b)
        hm = hm * jnp.maximum(0.0, 1.0 - alpha * d2JdM2 * Tx) - alpha * Tx * dJdM
    dM = alpha * Tx * dJdM
    if cfg.diag_only:
        maxM = _rmax(jnp.abs(M))
        big = dM > 0.1 * ex(maxM)
        upd = ~big
    else:
        maxM = _rmax(_rmax(jnp.abs(jnp.where(tri, M, 0.0))))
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
            D = jnp.einsum("kin,kim->knm", M, M)
        else:
            D = _rsum(M[:, :, :, None] * M[:, :, None, :], axis=1)
    one_h = 1.0 - h_lev
    H = jnp.where(derivok, _forget(rf.H, rf.omega) + (w / one_h * e_cv_star * T)[:, None] * s,
                  rf.H)
    rr = jnp.where(
        derivok, _forget(rf.rr, rf.omega) + (w * w * ecs2 / one_h * T)[:, None] * s * s, rf.rr
    )
    return M, D, alpha, b, hm, H, rr, ok0


def _learn(cfg: LWPRConfig, rows, blank: RFState, w, part, dx, xn, yn, keep=True):
    """`_learn_cols` on the projection columns the participating RFs use
    (n_reg + 1: room for an added one), through `_width_switch`. rows: the
    slots as an RFState or packed (`_Packed`); they come back in that kind.
    Packed rows stay packed through the switch, since each operand of a
    branch is materialized as its own buffer."""
    R = cfg.n_proj
    need = jnp.max(jnp.where(part, _view(blank, rows).n_reg, 0)) + 1

    def at(k, rows, blank, w, part, dx):
        rf = _view(blank, rows)
        if k == R:
            sub, num, den, povf = _learn_cols(cfg, rf, blank, w, part, dx, xn, yn, keep)
        else:
            sub, num, den, povf = _learn_cols(dataclasses.replace(cfg, max_proj=k),
                                              _cols(rf, k), _cols(blank, k), w, part, dx,
                                              xn, yn, keep)
            sub = _uncols(rf, sub)
        return _like(rows, sub), num, den, povf

    return _width_switch(cfg, need, at, rows, blank, w, part, dx)


def _learn_cols(cfg: LWPRConfig, rf: RFState, blank: RFState, w, part, dx, xn, yn, keep=True):
    """Step 3 of the update (doc, steps 3a-3f) for the slots of `rf` (leading
    axis: any number of slots) with activations w and participation mask part.

    Slots are independent here; those with part false come back unchanged
    (with keep false they come back changed: for a caller that discards them).
    Returns (rf, num, den, proj_overflow): num/den are sum w (yhat+beta0) and
    sum w over the trustworthy participating RFs (doc, step 3c)."""
    n, R = cfg.n_in, cfg.n_proj
    K = w.shape[0]
    rs = jnp.arange(R)

    # Step 3a: weighted means with S = lambda_0 sum_w_0 (old values).
    S = _forget(rf.sum_w[:, 0], rf.omega[:, 0])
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
    sum_w = jnp.where(rmask, _forget(rf.sum_w, om) + wc, rf.sum_w)
    # lambda_slow = 0.9 + 0.1 lambda = 1 - 0.1 omega
    SXY = _forget(rf.SXresYres, 0.1 * om3) + (wc * ytar)[..., None] * xres
    nrm2 = _rsum(SXY * SXY)
    okn = nrm2 > 1e-24
    U = jnp.where(okn[..., None], SXY * jax.lax.rsqrt(jnp.where(okn, nrm2, 1.0))[..., None],
                  rf.U)
    SSs2 = _forget(rf.SSs2, om) + wc * s_old * s_old
    SSYres = _forget(rf.SSYres, om) + wc * ytar * s_old
    SSXres = _forget(rf.SSXres, om3) + (wc * s_old)[..., None] * xres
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
    om_R = _pick(om, rf.n_reg - 1)
    SSp = _forget(rf.SSp, om_R) + _rsum(jnp.where(rmask, wc * wc * s_old * s_old / SSs2, 0.0))
    s_new, _ = _project(cfg, U, P, z, rmask)
    n_eff = _n_eff(cfg, rf)  # uses the old n_data (before step f)
    yhat = _rsum(jnp.where(rs[None, :] < n_eff[:, None], beta * s_new, 0.0))
    e = t - yhat
    e_cv_star = jnp.where(n_eff > 0, _pick(e_cv, n_eff - 1), t)
    err_ok = rf.n_data[:, 0] * om[:, 0] > 0.1
    sum_e2 = jnp.where(err_ok, _forget(rf.sum_e2, om_R) + w * e * e, rf.sum_e2)
    sum_e_cv2 = jnp.where(err_ok[:, None] & rmask, _forget(rf.sum_e_cv2, om) + wc * e_cv * e_cv,
                          rf.sum_e_cv2)
    trust = rf.trustworthy | (rf.n_data[:, 0] > 2 * n)

    # Step 3c: contribution to the returned prediction.
    contrib = part & trust
    num = jnp.sum(jnp.where(contrib, w * (yhat + beta0), 0.0))
    den = jnp.sum(jnp.where(contrib, w, 0.0))

    # Step 3d: distance metric.
    M, D, alpha, b, hm, H, rr = rf.M, rf.D, rf.alpha, rf.b, rf.h, rf.H, rf.rr
    if cfg.update_D:
        Mn, Dn, An, bn, hn, Hn, rrn, ok0 = _metric_update(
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
    mse_R = _pick(mse, nR - 1)
    mse_R1 = _pick(mse, jnp.maximum(nR - 2, 0))
    nd_R = _pick(rf.n_data, nR - 1)
    want = (
        part & (nR < n) & (nR >= 2)
        & (mse_R < cfg.add_threshold * mse_R1)
        & (nd_R > 0.99 * rf.n_data[:, 0])
        & (nd_R * om_R > 0.5)
    )
    add = want & (nR < R)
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
    n_data = jnp.where(rmask2, _forget(n_data, om) + 1.0, n_data)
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


# Packed slots: every float field of a slot in one row, the int/bool fields in
# another, so that gathering, scattering or carrying the slots is one array
# operation instead of one per field.


def _pack(rfs: RFState, lead: int):
    """RFState with `lead` leading axes -> (floats (..., F), ints (..., 3))."""
    shape = rfs.active.shape[:lead]
    fl = [a.reshape(shape + (-1,)) for a in rfs if jnp.issubdtype(a.dtype, jnp.floating)]
    ints = jnp.stack([rfs.active.astype(jnp.int32), rfs.trustworthy.astype(jnp.int32),
                      rfs.n_reg], axis=-1)
    return jnp.concatenate(fl, axis=-1), ints


def _unpack(blank: RFState, fl, ints):
    """Inverse of `_pack`; `blank` (one slot) gives the field shapes."""
    shape = ints.shape[:-1]
    out, off = {}, 0
    for name, a in zip(RFState._fields, blank):
        if jnp.issubdtype(a.dtype, jnp.floating):
            size = int(np.prod(a.shape, dtype=np.int64))
            out[name] = fl[..., off:off + size].reshape(shape + a.shape)
            off += size
    out["active"] = ints[..., 0] > 0
    out["trustworthy"] = ints[..., 1] > 0
    out["n_reg"] = ints[..., 2]
    return RFState(**out)


class _Packed(NamedTuple):
    """The slots of a submodel as two arrays (`_pack`): the carry of `fit`."""

    fl: jax.Array
    ints: jax.Array


# Slot access for either store: an RFState (one array per field; `update`,
# which then touches only the rows it changes) or _Packed (`fit`, where two
# carried arrays beat one per field).


def _view(blank, store) -> RFState:
    return store if isinstance(store, RFState) else _unpack(blank, *store)


def _rows(store, idx):
    """Rows idx (clipped into range), in the kind of store."""
    return jax.tree_util.tree_map(lambda a: jnp.take(a, idx, axis=0, mode="clip"), store)


def _put(store, idx, sub):
    """Rows idx set from sub (an RFState or rows in the kind of store);
    out-of-range indices are dropped."""
    put = lambda a, v: a.at[idx].set(v, mode="drop")  # noqa: E731
    return jax.tree_util.tree_map(put, store, _like(store, sub))


def _set_row(store, i, one: RFState, do):
    """Row i set from the one-slot RFState `one` where do."""
    put = lambda a, v: a.at[i].set(jnp.where(do, v, a[i]))  # noqa: E731
    if isinstance(store, RFState):
        return jax.tree_util.tree_map(put, store, one)
    return _Packed(*map(put, store, _pack(one, 0)))


def _like(store, rf):
    """rf (an RFState or rows already in the kind of store) in the kind of store."""
    return rf if isinstance(rf, type(store)) else _Packed(*_pack(rf, 1))


def _deactivate(store, mask):
    if isinstance(store, RFState):
        return store._replace(active=store.active & ~mask)
    return store._replace(ints=store.ints.at[:, 0].set(jnp.where(mask, 0, store.ints[:, 0])))


def _chunks(cfg: LWPRConfig) -> tuple:
    """Round sizes of `_learn_gathered`, ascending, the last learn_chunk:
    chunk_buckets halvings of learn_chunk (at least 1 slot)."""
    C, nb = cfg.learn_chunk, cfg.chunk_buckets
    return tuple(sorted({max(1, -(-C // 2 ** i)) for i in range(nb)}))


def _learn_gathered(cfg: LWPRConfig, lanes: int, store, w, part, dx, xn, yn, n_size=None):
    """`_learn` on the participating slots only, for `lanes` submodels whose
    slots lie end to end (store, w, part, dx: leading axis lanes * max_rfs;
    xn (lanes, n_in), yn (lanes,)). The participating slots are gathered in
    slot order, `lanes * learn_chunk` at a time, learned, and scattered back,
    for as many rounds as it takes. Equal to `_learn` on all slots (the slots
    are independent in step 3); the cost follows the number of participating
    RFs (a handful per submodel) instead of max_rfs. The first round takes
    the smallest size of `_chunks` (times lanes) that holds them all, if one
    does, through `lax.switch`. n_size (default: the number participating,
    at least that) is what the rounds are sized for. Returns (store, num,
    den, proj_overflow), the last three per lane. Under vmap see `_pool`."""
    K = cfg.max_rfs
    N = lanes * K
    sizes = tuple(lanes * c for c in _chunks(cfg))
    C = sizes[-1]
    blank = _blank_rf(cfg, _fdtype())
    n_part = jnp.sum(part.astype(jnp.int32))
    n_size = n_part if n_size is None else n_size
    rank = jnp.cumsum(part.astype(jnp.int32)) - 1
    n_round = -(-N // C)
    # order[j]: slot of the j-th participating RF; N (out of range) past the end.
    order = jnp.full((n_round * C,), N, jnp.int32).at[jnp.where(part, rank, n_round * C)].set(
        jnp.arange(N, dtype=jnp.int32), mode="drop")

    def learn_one(row, w, p, dx, x, y):
        one = jax.tree_util.tree_map(lambda a: a[None], (row, w, p, dx))
        sub, dn, dd, dp = _learn(cfg, one[0], blank, *one[1:], x, y, keep=False)
        return jax.tree_util.tree_map(lambda a: a[0], sub), dn, dd, dp

    def learn_rows(c, rows, idx):
        """The first c of the gathered rows (in the kind of store) learned,
        each with its lane's sample; the others as they were (their idx are N
        when c < C: the scatters drop them). Also num, den and proj_overflow:
        their sums (one lane) or per row (several). Packed rows stay packed
        through the switch on c (see `_learn`)."""
        i = idx[:c]
        head = jax.tree_util.tree_map(lambda a: a[:c], rows)
        lane = jnp.minimum(i // K, lanes - 1) if lanes > 1 else None
        wi, dxi = _rows((w, dx), i)
        if lanes == 1:
            sub, *contrib = _learn(cfg, head, blank, wi, i < N, dxi, xn[0], yn[0], keep=False)
        else:
            sub, *contrib = jax.vmap(learn_one)(head, wi, i < N, dxi, xn[lane], yn[lane])
            if c < C:
                contrib = [jnp.concatenate([a, jnp.zeros((C - c,), a.dtype)]) for a in contrib]
        if c < C:
            sub = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[c:]]), sub, rows)
        return sub, contrib

    def put(carry, idx, sub, contrib):
        """Rows scattered back; num, den, proj_overflow added (one lane) or
        set per slot (several: summed per lane at the end)."""
        store, *acc = carry
        if lanes == 1:
            acc = (a + v for a, v in zip(acc, contrib))
        else:
            acc = (a.at[idx].set(v, mode="drop") for a, v in zip(acc, contrib))
        return (_put(store, idx, sub), *acc)

    def one_round(r, carry):
        idx = jax.lax.dynamic_slice(order, (r * C,), (C,))
        return put(carry, idx, *learn_rows(C, _rows(carry[0], idx), idx))

    # The first round's gather and scatter stay outside the switch, so that
    # XLA updates the slots in place (a scatter inside a branch copies them).
    idx = order[:C]
    rows = _rows(store, idx)
    if len(sizes) == 1:
        sub, contrib = learn_rows(C, rows, idx)
    else:
        b = jnp.minimum(jnp.searchsorted(jnp.asarray(sizes), n_size), len(sizes) - 1)
        sub, contrib = jax.lax.switch(b, [functools.partial(learn_rows, c) for c in sizes],
                                      rows, idx)
    n_acc = 1 if lanes == 1 else N
    zeros = (jnp.zeros((n_acc,), w.dtype), jnp.zeros((n_acc,), w.dtype),
             jnp.zeros((n_acc,), jnp.int32))
    carry = put((store, *zeros), idx, sub, contrib)
    store, *acc = jax.lax.fori_loop(1, (n_size + C - 1) // C, one_round, carry)
    return (store, *(a.reshape(lanes, -1).sum(axis=1, dtype=a.dtype) for a in acc))


def _broadcast(axis_size, in_batched, args):
    """args with the batch axis in front (custom_vmap rules)."""
    bcast = lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + a.shape)  # noqa: E731
    return jax.tree_util.tree_map(bcast, args, tuple(in_batched))


def _merge(args):
    """The two leading axes of every array made one."""
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), args)


def _split(axis_size, out):
    """Inverse of `_merge`: the leading axis back into (axis_size, -1)."""
    return jax.tree_util.tree_map(lambda a: a.reshape((axis_size, -1) + a.shape[1:]), out)


@functools.lru_cache(maxsize=None)
def _pool(cfg: LWPRConfig, lanes: int = 1):
    """`_learn_gathered` for `lanes` submodels, as a function with a batching
    rule (``batch_pool``, `_joins`). Joined, a batch's submodels become one
    pool (their slots end to end): the batch gathers its participating RFs
    together, lanes * learn_chunk per round, and learns about as many rows as
    they number in all, instead of each lane learning as many as the busiest
    lane needs. Separate, each model keeps its own rounds (`_separate`)."""

    @jax.custom_batching.custom_vmap
    def learn(store, w, part, dx, xn, yn):
        return _learn_gathered(cfg, lanes, store, w, part, dx, xn, yn)

    @learn.def_vmap
    def _batched(axis_size, in_batched, *args):
        args = _broadcast(axis_size, in_batched, args)
        if _joins(cfg):
            out = _split(axis_size, _pool(cfg, lanes * axis_size)(*_merge(args)))
        else:
            out = _separate(cfg, lanes)(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return learn


@functools.lru_cache(maxsize=None)
def _separate(cfg: LWPRConfig, lanes: int):
    """`_learn_gathered` mapped over a leading axis of models, each with its
    own slots and rounds, the rounds sized for the batch's busiest model
    (n_size): the first round's switch and the loop over further rounds then
    take one branch and one trip count for the whole batch. Sized per model,
    both would be batched, and a batched switch computes every branch, a
    batched loop selects every carried array (the whole store) per round. A
    further vmap folds its axis into the models'."""

    @jax.custom_batching.custom_vmap
    def learn(store, w, part, dx, xn, yn):
        n_size = jnp.max(jnp.sum(part.astype(jnp.int32), axis=-1))
        one = functools.partial(_learn_gathered, cfg, lanes, n_size=n_size)
        return jax.vmap(one)(store, w, part, dx, xn, yn)

    @learn.def_vmap
    def _nested(axis_size, in_batched, *args):
        out = _split(axis_size, learn(*_merge(_broadcast(axis_size, in_batched, args))))
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return learn


def _joins(cfg: LWPRConfig) -> bool:
    """Whether a vmapped batch joins its models' slots into one pool
    (``batch_pool``; "auto": on the CPU only, decided when traced)."""
    if cfg.batch_pool == "auto":
        return jax.default_backend() == "cpu"
    return cfg.batch_pool == "joined"


def _trace(cfg, D):
    """trace(D) of one RF's metric."""
    return jnp.sum(D) if cfg.diag_only else jnp.trace(D)


def _update_sub(cfg: LWPRConfig, store, blank: RFState, xn, yn, finite):
    """One sample for one submodel (doc, "update(x, y) for one submodel").

    store: the slots of the submodel (RFState or _Packed, leading axis K);
    finite false leaves them unchanged (a skipped sample). Returns (store,
    num, den, overflow, proj_overflow, pruned): num/den are sum w (yhat+beta0)
    and sum w over the trustworthy updated RFs (doc, step 3c)."""
    K = cfg.max_rfs
    ks = jnp.arange(K)
    rf = _view(blank, store)

    # Step 2: activations and the two most active RFs.
    dx = xn[None, :] - rf.c
    q = _quad(cfg, rf.D, dx)
    w = jnp.where(rf.active, _kernel(cfg, q), 0.0)
    i1 = jnp.argmax(w)
    w1 = w[i1]
    w_rest = jnp.where(ks == i1, -1.0, w)
    i2 = jnp.argmax(w_rest)
    w2 = jnp.maximum(w_rest[i2], 0.0)
    part = rf.active & (w > W_UPDATE) & finite  # RFs updated by this sample

    # Step 3: learn in every participating RF.
    if 0 < cfg.learn_chunk < K:
        store, num, den, proj_overflow = _pool(cfg)(store, w, part, dx, xn[None], yn[None])
        num, den, proj_overflow = num[0], den[0], proj_overflow[0]
    else:
        store, num, den, proj_overflow = _learn(cfg, store, blank, w, part, dx, xn, yn)

    # Step 4: add an RF (copying the nearest one if it is close and
    # trustworthy), or prune.
    need = (w1 <= cfg.w_gen) & finite
    active = _view(blank, store).active
    has_free = ~jnp.all(active)
    slot = jnp.argmax(~active)
    do_add = need & has_free
    overflow = (need & ~has_free).astype(jnp.int32)
    two = _view(blank, _rows(store, jnp.stack([i1, i2])))
    near = jax.tree_util.tree_map(lambda a: a[0], two)
    tmpl = (w1 > TEMPLATE_FRAC * cfg.w_gen) & near.trustworthy
    fresh = blank._replace(
        active=jnp.asarray(True),
        c=xn,
        M=jnp.where(tmpl, near.M, blank.M),
        D=jnp.where(tmpl, near.D, blank.D),
        alpha=jnp.where(tmpl, near.alpha, blank.alpha),
        b=jnp.log(jnp.where(tmpl, near.alpha, blank.alpha) + 1e-10),
        beta0=jnp.where(tmpl, near.beta0, yn),
        n_reg=jnp.where(tmpl, near.n_reg, blank.n_reg),
    )
    store = _set_row(store, slot, fresh, do_add)
    prune = (~need) & (w2 > cfg.w_prune) & finite
    # Remove the narrower of the two (larger trace(D)), as the doc chooses,
    # or the wider one (prune_rule="wider").
    t1, t2 = _trace(cfg, two.D[0]), _trace(cfg, two.D[1])
    victim = jnp.where(t1 > t2 if cfg.prune_rule == "narrower" else t1 < t2, i1, i2)
    store = _deactivate(store, prune & (ks == victim))
    return store, num, den, overflow, proj_overflow, prune.astype(jnp.int32)


def _consts(cfg):
    dt = _fdtype()
    return (jnp.asarray(cfg.norm_in_vector(), dt), jnp.asarray(cfg.norm_out_vector(), dt))


def _update_store(cfg: LWPRConfig, store, counters, x, y):
    """`update` on the slots in either store (leading axes (n_out, K); (K,)
    for a one-output model) and the counters (the LWPRState fields after
    rfs). Returns ((store, counters), y_pred)."""
    dt = _fdtype()
    x = jnp.asarray(x, dt).reshape((cfg.n_in,))
    y = jnp.asarray(y, dt).reshape((cfg.n_out,))
    norm_in, norm_out = _consts(cfg)
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
    xn = jnp.where(finite, x, 0.0) / norm_in
    yn = jnp.where(finite, y, 0.0) / norm_out
    blank = _blank_rf(cfg, dt)
    if cfg.n_out == 1:
        # One submodel: its slots come without the output axis (`_output_axis`).
        store, *rest = _update_sub(cfg, store, blank, xn, yn[0], finite)
        num, den, ovf, povf, pr = (a[None] for a in rest)
    else:
        store, num, den, ovf, povf, pr = jax.vmap(
            functools.partial(_update_sub, cfg), in_axes=(0, None, None, 0, None))(
            store, blank, xn, yn, finite)
    y_pred = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0) * norm_out
    n_overflow, n_proj_overflow, n_pruned, n_skipped, n_updates = counters
    ok = finite.astype(jnp.int32)
    counters = (n_overflow + ovf, n_proj_overflow + povf, n_pruned + pr,
                n_skipped + 1 - ok, n_updates + ok)
    return (store, counters), jnp.where(finite, y_pred, 0.0)


def _output_axis(cfg: LWPRConfig, store, keep: bool):
    """A one-output model's slots (either store) without their output axis
    (keep=False) or with it again (keep=True); others as they are. `update`
    and `fit` carry them so, since a size-1 leading axis costs layout copies
    in the scan."""
    if cfg.n_out != 1:
        return store
    return jax.tree_util.tree_map(lambda a: a[None] if keep else a[0], store)


def update(cfg: LWPRConfig, state: LWPRState, x, y):
    """Learn one sample (x (n_in,), y (n_out,)); returns (state, y_pred).

    y_pred is the prediction made during the update by the trustworthy
    participating RFs (doc, step 3c), in output units; 0 where none. A
    sample with a non-finite entry leaves the model untouched, is counted in
    ``n_skipped`` and returns y_pred = 0."""
    rfs = _output_axis(cfg, state.rfs, keep=False)
    (rfs, counters), y_pred = _update_store(cfg, rfs, tuple(state[1:]), x, y)
    return LWPRState(_output_axis(cfg, rfs, keep=True), *counters), y_pred


def fit(cfg: LWPRConfig, state: LWPRState, X, Y) -> LWPRState:
    """Learn a stream of samples X (T, n_in), Y (T, n_out) in order (lax.scan);
    the same result as calling `update` on each sample. The scan carries the
    packed slots: two buffers per step instead of one per field."""

    def step(carry, xy):
        return _update_store(cfg, *carry, xy[0], xy[1])[0], None

    dt = _fdtype()
    X = jnp.asarray(X, dt).reshape((-1, cfg.n_in))
    Y = jnp.asarray(Y, dt).reshape((-1, cfg.n_out))
    packed = _output_axis(cfg, _Packed(*_pack(state.rfs, 2)), keep=False)
    (packed, counters), _ = jax.lax.scan(step, (packed, tuple(state[1:])), (X, Y))
    packed = _output_axis(cfg, packed, keep=True)
    return LWPRState(_unpack(_blank_rf(cfg, dt), *packed), *counters)


# --------------------------------------------------------------------------
# Prediction, Jacobian, activations
# --------------------------------------------------------------------------


def _local_sub(cfg, rf, xn, cutoff):
    """Per-RF quantities for prediction in one submodel (doc, "Prediction")."""
    R = cfg.n_proj
    rs = jnp.arange(R)
    dx = xn[None, :] - rf.c
    q = _quad(cfg, rf.D, dx)
    w = _kernel(cfg, q)
    mask = rf.active & rf.trustworthy & (w > cutoff)
    rmask = rs[None, :] < rf.n_reg[:, None]

    def proj(k, U, P, z, rmask):
        s, _ = _project(cfg, U[:, :k], P[:, :k], z, rmask[:, :k])
        return jnp.pad(s, ((0, 0), (0, R - k)))

    need = jnp.max(jnp.where(mask, rf.n_reg, 0))
    s = _width_switch(cfg, need, proj, rf.U, rf.P, xn[None, :] - rf.x0, rmask)
    n_eff = _n_eff(cfg, rf)
    emask = rs[None, :] < n_eff[:, None]
    yloc = rf.beta0 + _rsum(jnp.where(emask, rf.beta * s, 0.0))
    return dx, w, mask, s, n_eff, emask, yloc


def _predict_sub(cfg, rf, xn, cutoff):
    dx, w, mask, s, n_eff, emask, yloc = _local_sub(cfg, rf, xn, cutoff)
    sw = jnp.sum(jnp.where(mask, w, 0.0))
    swy = jnp.sum(jnp.where(mask, w * yloc, 0.0))
    any_ = sw > 0
    sw_safe = jnp.where(any_, sw, 1.0)
    y = jnp.where(any_, swy / sw_safe, 0.0)
    idx = jnp.maximum(n_eff - 1, 0)
    lev = _rsum(jnp.where(emask, s * s / rf.SSs2, 0.0))
    sig2 = _pick(rf.sum_e_cv2, idx) / (_pick(rf.sum_w, idx) - rf.SSp) * (1.0 + w * lev)
    var = (jnp.sum(jnp.where(mask, w * sig2, 0.0))
           + jnp.sum(jnp.where(mask, w * yloc * yloc, 0.0)) - swy * y)
    conf = jnp.where(any_, jnp.sqrt(jnp.abs(var)) / sw_safe, 1e20)
    return y, conf


def predict(cfg: LWPRConfig, state: LWPRState, x, cutoff=0.001):
    """Prediction y (n_out,) and confidence bound conf (n_out,) at x.

    Over trustworthy RFs with w > cutoff; y = 0 and conf = 1e20 for an
    output with no such RF (doc, "Prediction")."""
    dt = _fdtype()
    norm_in, norm_out = _consts(cfg)
    xn = jnp.asarray(x, dt).reshape((cfg.n_in,)) / norm_in
    y, conf = jax.vmap(functools.partial(_predict_sub, cfg), in_axes=(0, None, None))(
        state.rfs, xn, cutoff)
    return y * norm_out, jnp.where(conf < 1e20, conf * norm_out, conf)


def _slope(cfg, rf, emask):
    """d yhat_k / d xn of each local model: sum_{r<=R'} beta_r G_r u_r, by the
    reverse recursion g_r = g_{r+1} + (beta_r - p_r . g_{r+1}) u_r."""
    beta = jnp.where(emask, rf.beta, 0.0)

    def step(g, inp):
        u, p, bt = inp
        a = bt - _rsum(p * g)
        return g + a[:, None] * u, None

    g0 = jnp.zeros(rf.c.shape, rf.c.dtype)
    g, _ = jax.lax.scan(
        step, g0, (jnp.swapaxes(rf.U, 0, 1), jnp.swapaxes(rf.P, 0, 1), beta.T),
        reverse=True, unroll=_unroll(rf.U.shape[-2]))
    return g


def _jacobian_sub(cfg, rf, xn, cutoff):
    dx, w, mask, s, n_eff, emask, yloc = _local_sub(cfg, rf, xn, cutoff)
    wm = jnp.where(mask, w, 0.0)
    sw = jnp.sum(wm)
    any_ = sw > 0
    sw_safe = jnp.where(any_, sw, 1.0)
    y = jnp.where(any_, jnp.sum(jnp.where(mask, w * yloc, 0.0)) / sw_safe, 0.0)
    q = _quad(cfg, rf.D, dx)
    dwdq, _ = _kernel_derivs(cfg, _kernel(cfg, q))
    Ddx = rf.D * dx if cfg.diag_only else _matvec(rf.D, dx)
    dwdx = jnp.where(mask[:, None], 2.0 * dwdq[:, None] * Ddx, 0.0)
    need = jnp.max(jnp.where(mask, n_eff, 0))
    slope = _width_switch(cfg, need, lambda k, rf, emask: _slope(cfg, _cols(rf, k), emask[:, :k]),
                          rf, emask)
    num = jnp.sum(jnp.where(mask, yloc, 0.0)[:, None] * dwdx + wm[:, None] * jnp.where(mask[:, None], slope, 0.0),
                  axis=0)
    dy = jnp.where(any_, (num - y * jnp.sum(dwdx, axis=0)) / sw_safe, 0.0)
    return y, dy


def jacobian(cfg: LWPRConfig, state: LWPRState, x, cutoff=0.001):
    """Prediction y (n_out,) and analytic Jacobian J = dy/dx (n_out, n_in) in
    un-normalised units (doc, "Jacobian dy/dx")."""
    dt = _fdtype()
    norm_in, norm_out = _consts(cfg)
    xn = jnp.asarray(x, dt).reshape((cfg.n_in,)) / norm_in
    y, dy = jax.vmap(functools.partial(_jacobian_sub, cfg), in_axes=(0, None, None))(
        state.rfs, xn, cutoff)
    return y * norm_out, dy * norm_out[:, None] / norm_in[None, :]


def _q_all(cfg, state, x):
    dt = _fdtype()
    norm_in, _ = _consts(cfg)
    xn = jnp.asarray(x, dt).reshape((cfg.n_in,)) / norm_in
    return jax.vmap(lambda rf: _quad(cfg, rf.D, xn[None, :] - rf.c))(state.rfs)


def _include(state, trusted_only):
    inc = state.rfs.active
    return jnp.where(trusted_only, inc & state.rfs.trustworthy, inc)


def activations(cfg: LWPRConfig, state: LWPRState, x, trusted_only=False):
    """RF activations w (n_out, max_rfs) at x; 0 for inactive slots (and for
    untrustworthy RFs if trusted_only)."""
    q = _q_all(cfg, state, x)
    return jnp.where(_include(state, trusted_only), _kernel(cfg, q), 0.0)


def log_activations(cfg: LWPRConfig, state: LWPRState, x, trusted_only=False):
    """log w (n_out, max_rfs) computed from q (finite and differentiable far
    from every RF for the gaussian kernel); -inf where excluded."""
    q = _q_all(cfg, state, x)
    return jnp.where(_include(state, trusted_only), _log_kernel(cfg, q), -jnp.inf)


# --------------------------------------------------------------------------
# Persistence
# --------------------------------------------------------------------------


def save(path, cfg: LWPRConfig, state: LWPRState) -> None:
    """Write config and state to an .npz file (exact round trip)."""
    arrays = {f"rfs.{k}": np.asarray(v) for k, v in state.rfs._asdict().items()}
    for k in LWPRState._fields[1:]:
        arrays[k] = np.asarray(getattr(state, k))
    arrays["__config__"] = np.asarray(cfg.to_json())
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def load(path):
    """Read (cfg, state) written by ``save``; dtypes are kept as saved."""
    with np.load(path, allow_pickle=False) as z:
        cfg = LWPRConfig.from_json(str(z["__config__"]))
        rfs = RFState(**{k: jnp.asarray(z[f"rfs.{k}"]) for k in RFState._fields})
        rest = {k: jnp.asarray(z[k]) for k in LWPRState._fields[1:]}
    return cfg, LWPRState(rfs=rfs, **rest)
