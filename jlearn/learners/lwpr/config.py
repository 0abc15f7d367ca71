"""LWPRConfig: the parameters of the algorithm (docs/lwpr-algorithm.md,
"Parameters and defaults"), validated and canonical (hashable nested tuples).
It holds nothing about execution, so it alone is a model's compile key
and what a saved model file stores."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

KERNELS = ("gaussian", "bisquare")
PRUNE_RULES = ("narrower", "wider")  # the RF that pruning removes (doc, step 4)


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
    """The algorithm's parameters (hashable; pass as a static jit argument).

    Every parameter of docs/lwpr-algorithm.md with the reference's defaults,
    plus ``n_out``, ``max_rfs`` (RF slots per output), ``max_proj``
    (projection slots; None -> n_in, the reference's behaviour), ``kernel``
    and ``prune_rule``: which of the two most active RFs pruning removes,
    "wider" (the smaller trace(D); the reference's C code and the doc's
    default, step 4) or "narrower" (the larger trace(D); the library's
    documentation and MATLAB code). ``init_D``/``init_alpha`` accept a
    scalar, a vector (diagonal) or a matrix; ``norm_in``/``norm_out`` a
    scalar or a vector. How a model executes (chunks, widths, batch pools)
    is not here: see `jlearn.learners.lwpr.Execution`.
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
    prune_rule: str = "wider"

    def __post_init__(self):
        def bad(field, value, why):
            raise ValueError(f"LWPRConfig.{field}={value!r}: {why}")

        for f in ("n_in", "n_out", "max_rfs"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                bad(f, v, "must be an int")
            if not 1 <= v <= 2**31 - 1:
                bad(f, v, "must lie in [1, 2**31 - 1] (sizes and indices are int32)")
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
        """Projections of a fresh RF: 2 if N > 1 else 1 (doc, "Fixed constants")."""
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
        """Inverse of `to_json`; an unknown field raises a ValueError naming it."""
        d = json.loads(s)
        if not isinstance(d, dict):
            raise ValueError(f"LWPRConfig JSON must be an object, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"LWPRConfig has no field {unknown[0]!r}")
        return cls(**d)

    def differences(self, other: "LWPRConfig") -> list:
        """Names of the fields whose values differ from other's."""
        return [f.name for f in dataclasses.fields(self)
                if getattr(self, f.name) != getattr(other, f.name)]
