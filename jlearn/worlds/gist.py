"""Visual Gist: the chapter's holistic image descriptor (section 3.2).

A grey image is resized to ``image_size`` x ``image_size``, prefiltered
(whitening and local contrast normalisation, as in Oliva and Torralba's
``prefilt.m``), padded symmetrically, filtered in the frequency domain by a
bank of ``n_scales`` x ``n_orientations`` Gabor-like transfer functions
(``createGabor.m``), and the response magnitudes are averaged over
``n_blocks`` x ``n_blocks`` Gaussian channels regularly spaced over the
image. Defaults are those of docs/drive-design.md, "Perception:
visual Gist": 4 x 8 x 64 = 2048 features.

Feature order (both implementations): the flat vector is the C-order
reshape of an array of shape (n_scales, n_orientations, n_blocks,
n_blocks) indexed [i, j, ky, kx]: scale i (0 = finest, f0 = 0.3 cycles per
pixel), orientation j, channel row ky (top to bottom) and channel column kx
(left to right). Index = ((i * n_orientations + j) * n_blocks + ky) *
n_blocks + kx.

Orientation j passes the frequencies around the direction at angle
-pi j / n_orientations from the +x axis (x to the right, y down the image
rows): j = 0 responds to vertical bars and edges (intensity varying along
x), j = n_orientations / 2 to horizontal ones.

Two implementations compute the same features: ``gist`` in JAX (the one the
experiment uses; jittable, vmappable over frames) and ``gist_cv`` with
OpenCV for real camera frames and as a reference.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "GistConfig",
    "filter_bank",
    "prefilter_kernel",
    "pooling_weights",
    "resize_matrix",
    "sample_points",
    "sampled_pooling_weights",
    "n_features",
    "feature_index",
    "prefilter",
    "gist",
    "prefilter_cv",
    "gist_cv",
]


@dataclasses.dataclass(frozen=True)
class GistConfig:
    """Static Gist parameters (drive-design.md, "Perception: visual Gist").

    image_size: side of the square image the input is resized to (px).
    n_scales, n_orientations: size of the Gabor bank.
    n_blocks: channels per side; centres at (k + 1/2) * image_size / n_blocks.
    pad: symmetric padding before the Gabor filtering (px); the FFT size is
        image_size + 2 * pad.
    fc_prefilter: prefilter cut-off (cycles per image), fc in ``prefilt.m``.
    channel_sigma: standard deviation of the Gaussian channels (px).
    a: radial bandwidth parameter (0.35 in ``createGabor.m``).
    f0: centre frequency of the finest scale (cycles per pixel).
    scale_ratio: f0_i = f0 / scale_ratio ** i.
    b: angular bandwidth; None = 16 * n_orientations**2 / 32**2 as in
        ``createGabor.m`` (1 for 8 orientations).
    prefilter_pad: symmetric padding inside the prefilter (w = 5 in
        ``prefilt.m``).
    normalize: rescale the resized image to [0, 255] first (``LMgist.m``),
        which makes the features independent of the input's grey range.
    filter_chunk: filters applied per step of the loop over the bank (a
        divisor of n_filters; speed only, same features). 1 keeps each
        step's 192 x 192 spectra in cache, fastest on a CPU core; a GPU
        may prefer n_filters (the whole bank in one step).
    vmap_sequential: under ``jax.vmap``, compute the frames one after
        another (``lax.map``) instead of as one batch: the same features,
        and on a CPU core about 2.5x cheaper per frame at 64 frames, whose
        batched spectra no longer fit in cache. Leave False on a GPU.
    sample_steps: None (every pixel, the original Gist) or one step d per
        scale: that scale's response is evaluated at the centres of d x d
        pixel blocks only (``sample_points``), exactly, by an inverse DFT
        of size fft_size / d of the filtered spectrum folded onto that grid
        (``_gist_sampled``), and the channels average those samples. The
        Gaussian channels (sigma 12 px) are far smoother than the coarse
        scales' magnitudes, so few samples give nearly the same average:
        (2, 2, 4, 4) moves the default features by at most 4 % of a
        scale's largest (scale 0) and 0.2-0.4 % (scales 1-3) on camera
        frames of the chapter's track, at a third of the cost. Each d must
        divide image_size and pad.
    """

    image_size: int = 128
    n_scales: int = 4
    n_orientations: int = 8
    n_blocks: int = 8
    pad: int = 32
    fc_prefilter: float = 4.0
    channel_sigma: float = 12.0
    a: float = 0.35
    f0: float = 0.3
    scale_ratio: float = 1.85
    b: float | None = None
    prefilter_pad: int = 5
    normalize: bool = True
    filter_chunk: int = 1
    vmap_sequential: bool = False
    sample_steps: tuple | None = None

    def __post_init__(self):
        if isinstance(self.sample_steps, list):
            object.__setattr__(self, "sample_steps", tuple(self.sample_steps))
        def bad(name, why):
            raise ValueError(f"GistConfig.{name}={getattr(self, name)!r}: {why}")

        for name in ("image_size", "n_scales", "n_orientations", "n_blocks", "pad", "prefilter_pad", "filter_chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                bad(name, "must be an int")
        for name in ("fc_prefilter", "channel_sigma", "a", "f0", "scale_ratio", "b"):
            v = getattr(self, name)
            if v is None and name == "b":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                bad(name, "must be a number")
            if not np.isfinite(v) or v <= 0:
                bad(name, "must be finite and > 0")
        if self.image_size < 8:
            bad("image_size", "must be >= 8")
        if self.n_scales < 1:
            bad("n_scales", "must be >= 1")
        if self.n_orientations < 1:
            bad("n_orientations", "must be >= 1")
        if not 1 <= self.n_blocks <= self.image_size:
            bad("n_blocks", "must be in [1, image_size]")
        if not 0 <= self.pad <= self.image_size:
            bad("pad", "must be in [0, image_size]")
        if not 0 <= self.prefilter_pad <= self.image_size:
            bad("prefilter_pad", "must be in [0, image_size]")
        if self.f0 > 0.5:
            bad("f0", "must be <= 0.5 cycles per pixel (Nyquist)")
        if self.scale_ratio <= 1:
            bad("scale_ratio", "must be > 1")
        for name in ("normalize", "vmap_sequential"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "must be a bool")
        if self.filter_chunk < 1 or self.n_filters % self.filter_chunk:
            bad("filter_chunk", f"must be a positive divisor of n_scales * n_orientations = {self.n_filters}")
        if self.sample_steps is not None:
            st = self.sample_steps
            if not (isinstance(st, tuple) and len(st) == self.n_scales
                    and all(isinstance(d, (int, np.integer)) and not isinstance(d, bool)
                            and d >= 1 for d in st)):
                bad("sample_steps", f"must be None or {self.n_scales} ints >= 1 (one per scale)")
            for d in st:
                if self.image_size % d or self.pad % d:
                    bad("sample_steps", f"step {d} must divide image_size={self.image_size} "
                                        f"and pad={self.pad}")

    @property
    def steps(self) -> tuple:
        """The sample step of each scale (1 everywhere when sample_steps is None)."""
        return (1,) * self.n_scales if self.sample_steps is None else tuple(
            int(d) for d in self.sample_steps)

    @property
    def n_filters(self) -> int:
        return self.n_scales * self.n_orientations

    @property
    def fft_size(self) -> int:
        return self.image_size + 2 * self.pad

    @property
    def angular_bandwidth(self) -> float:
        return 16.0 * self.n_orientations**2 / 32.0**2 if self.b is None else float(self.b)


def n_features(cfg: GistConfig) -> int:
    """Length of the feature vector: n_scales * n_orientations * n_blocks**2."""
    return cfg.n_filters * cfg.n_blocks**2


def feature_index(cfg: GistConfig, scale: int, orientation: int, ky: int, kx: int) -> int:
    """Position of feature (scale, orientation, channel row ky, column kx)."""
    return ((scale * cfg.n_orientations + orientation) * cfg.n_blocks + ky) * cfg.n_blocks + kx


def _freeze(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@functools.lru_cache(maxsize=16)
def filter_bank(cfg: GistConfig) -> np.ndarray:
    """Transfer functions (n_scales * n_orientations, n, n), n = fft_size, float64.

    drive-design.md, "Perception: visual Gist" (``createGabor.m``): with fr
    the radial frequency (cycles per image) and theta its angle, in FFT
    order (DC at [0, 0], rows = vertical frequency),
    G_ij = exp(-10 a (fr / (n f0_i) - 1)^2 - 2 pi b theta_r^2),
    f0_i = f0 / scale_ratio^i, theta_r = theta + pi j / n_orientations
    wrapped into [-pi, pi]. Filter index = i * n_orientations + j.
    Computed once in NumPy (cached, read-only).
    """
    n = cfg.fft_size
    f = np.fft.fftfreq(n, 1.0 / n)  # integer cycles per image, FFT order
    fy, fx = np.meshgrid(f, f, indexing="ij")
    fr = np.hypot(fx, fy)
    t = np.arctan2(fy, fx)
    b = cfg.angular_bandwidth
    out = np.empty((cfg.n_filters, n, n))
    for i in range(cfg.n_scales):
        f0 = cfg.f0 / cfg.scale_ratio**i
        radial = -10.0 * cfg.a * (fr / (n * f0) - 1.0) ** 2
        for j in range(cfg.n_orientations):
            tr = t + np.pi * j / cfg.n_orientations
            tr = tr + 2 * np.pi * (tr < -np.pi) - 2 * np.pi * (tr > np.pi)
            out[i * cfg.n_orientations + j] = np.exp(radial - 2.0 * np.pi * b * tr**2)
    return _freeze(out)


def _prefilter_size(cfg: GistConfig) -> int:
    n = cfg.image_size + 2 * cfg.prefilter_pad
    return n + n % 2


@functools.lru_cache(maxsize=16)
def prefilter_kernel(cfg: GistConfig) -> np.ndarray:
    """1-D factor of the prefilter's Gaussian transfer function, FFT order.

    ``prefilt.m``: gf = exp(-(fx^2 + fy^2) / s1^2), s1 = fc / sqrt(ln 2), on
    the (image_size + 2 w)-point grid (rounded up to even); gf(fx, fy) =
    g(fx) g(fy) with g returned here.
    """
    n = _prefilter_size(cfg)
    f = np.fft.fftfreq(n, 1.0 / n)
    s1 = cfg.fc_prefilter / np.sqrt(np.log(2.0))
    return _freeze(np.exp(-(f**2) / s1**2))


@functools.lru_cache(maxsize=16)
def _prefilter_matrix(cfg: GistConfig) -> np.ndarray:
    """Circulant matrix K with K @ v = real(ifft(fft(v) * g)), g = prefilter_kernel.

    The prefilter's 2-D low-pass is separable, so X -> K X K^T is the same
    circular convolution as the FFT product of ``prefilt.m``.
    """
    g = prefilter_kernel(cfg)
    n = g.shape[0]
    k = np.real(np.fft.ifft(g))  # circular impulse response, symmetric
    idx = (np.arange(n)[:, None] - np.arange(n)[None, :]) % n
    return _freeze(k[idx])


@functools.lru_cache(maxsize=16)
def pooling_weights(cfg: GistConfig) -> np.ndarray:
    """Normalised 1-D Gaussian channels (image_size, n_blocks), float64.

    drive-design.md: channel centres at (k + 1/2) * image_size / n_blocks px
    (pixel p at coordinate p + 1/2), sigma = channel_sigma. The 2-D channel
    C_kl(y, x) = w_k(y) w_l(x) is separable, so sum |r| C_kl / sum C_kl =
    W^T |r| W with columns of W summing to one.
    """
    s = cfg.image_size
    p = np.arange(s) + 0.5
    c = (np.arange(cfg.n_blocks) + 0.5) * s / cfg.n_blocks
    w = np.exp(-0.5 * ((p[:, None] - c[None, :]) / cfg.channel_sigma) ** 2)
    return _freeze(w / w.sum(axis=0, keepdims=True))


def sample_points(cfg: GistConfig, d: int) -> np.ndarray:
    """Coordinates (px, pixel p centred at p + 1/2) of the samples of a scale of step d
    along one axis: the centres of the d-pixel blocks, d a + d / 2, a = 0 .. image_size / d - 1."""
    return np.arange(0, cfg.image_size, d) + d / 2.0


@functools.lru_cache(maxsize=64)
def sampled_pooling_weights(cfg: GistConfig, d: int) -> np.ndarray:
    """``pooling_weights`` evaluated at ``sample_points`` (image_size / d, n_blocks),
    columns normalised to one; d = 1 gives ``pooling_weights``."""
    p = sample_points(cfg, d)
    c = (np.arange(cfg.n_blocks) + 0.5) * cfg.image_size / cfg.n_blocks
    w = np.exp(-0.5 * ((p[:, None] - c[None, :]) / cfg.channel_sigma) ** 2)
    return _freeze(w / w.sum(axis=0, keepdims=True))


@functools.lru_cache(maxsize=64)
def _sample_ramp(cfg: GistConfig, d: int) -> np.ndarray:
    """exp(2 pi i k y0 / n) over the signed frequencies k of the n = fft_size grid, y0 =
    pad + (d - 1) / 2 the first sample in padded pixel coordinates (complex128)."""
    n = cfg.fft_size
    k = np.fft.fftfreq(n, 1.0 / n)
    return _freeze(np.exp(2j * np.pi * k * (cfg.pad + (d - 1) / 2.0) / n))


@functools.lru_cache(maxsize=64)
def resize_matrix(n_in: int, n_out: int) -> np.ndarray:
    """1-D resampling matrix (n_out, n_in), float64, as OpenCV resizes one axis.

    Shrinking: area averaging (cv2.INTER_AREA; output pixel i averages the
    input interval [i s, (i + 1) s), s = n_in / n_out, by overlap).
    Growing: linear interpolation with half-pixel centres and replicated
    borders (cv2.INTER_LINEAR). Equal sizes: identity.
    """
    if n_in < 1 or n_out < 1:
        raise ValueError(f"resize_matrix: sizes must be >= 1, got n_in={n_in}, n_out={n_out}")
    m = np.zeros((n_out, n_in))
    if n_in == n_out:
        np.fill_diagonal(m, 1.0)
    elif n_out < n_in:
        s = n_in / n_out
        lo = np.arange(n_out) * s
        hi = lo + s
        j = np.arange(n_in)
        overlap = np.clip(np.minimum(hi[:, None], j[None, :] + 1) - np.maximum(lo[:, None], j[None, :]), 0, None)
        m = overlap / s
    else:
        s = n_in / n_out
        x = (np.arange(n_out) + 0.5) * s - 0.5
        x0 = np.floor(x).astype(int)
        fx = x - x0
        fx = np.where(x0 < 0, 0.0, fx)
        x0 = np.clip(x0, 0, n_in - 1)
        fx = np.where(x0 >= n_in - 1, 0.0, fx)
        x1 = np.minimum(x0 + 1, n_in - 1)
        r = np.arange(n_out)
        np.add.at(m, (r, x0), 1.0 - fx)
        np.add.at(m, (r, x1), fx)
    return _freeze(m)


# ----------------------------------------------------------------------------
# JAX


# Float32 products at full precision: a GPU's default (TF32, 10 mantissa bits) moved the
# features 3.5e-2 away from gist_cv's.
HIGHEST = jax.lax.Precision.HIGHEST


def _float_dtype(x):
    return x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.float32


def _resize(cfg: GistConfig, x):
    h, w = x.shape
    s = cfg.image_size
    if h != s:
        x = jnp.matmul(jnp.asarray(resize_matrix(h, s), x.dtype), x, precision=HIGHEST)
    if w != s:
        x = jnp.matmul(x, jnp.asarray(resize_matrix(w, s).T, x.dtype), precision=HIGHEST)
    return x


def _normalize(x):
    """LMgist.m: img - min, then * 255 / max (a constant image stays 0)."""
    x = x - jnp.min(x)
    hi = jnp.max(x)
    return x * (255.0 / jnp.where(hi > 0, hi, 1.0))


def prefilter(cfg: GistConfig, img):
    """Whitening and local contrast normalisation (``prefilt.m``), JAX.

    img: (image_size, image_size) grey. log(img + 1), pad w = prefilter_pad
    symmetrically, out = x - lowpass(x), out /= 0.2 + sqrt(|lowpass(out^2)|),
    crop. The Gaussian low-pass (fc = fc_prefilter cycles per image) is
    applied as two circulant matmuls (it is separable), which equals the
    FFT product of ``prefilt.m``. A constant image gives zeros.
    """
    x = jnp.asarray(img)
    x = x.astype(_float_dtype(x))
    s, w = cfg.image_size, cfg.prefilter_pad
    if x.shape != (s, s):
        raise ValueError(f"prefilter: image shape {x.shape} != ({s}, {s})")
    n = _prefilter_size(cfg)
    x = jnp.log(x + 1.0)
    x = jnp.pad(x, ((w, n - s - w), (w, n - s - w)), mode="symmetric")
    k = jnp.asarray(_prefilter_matrix(cfg), x.dtype)
    def lowpass(a):  # K a K^T
        return jnp.matmul(jnp.matmul(k, a, precision=HIGHEST), k.T, precision=HIGHEST)

    out = x - lowpass(x)
    localstd = jnp.sqrt(jnp.abs(lowpass(out * out)))
    out = out / (0.2 + localstd)
    return out[w : w + s, w : w + s]


def gist(cfg: GistConfig, img):
    """Gist features (n_features,) of one grey image (H, W), JAX.

    Computes in the image's float dtype (integer images in float32).
    Resize to image_size (``resize_matrix``), [0, 255] rescale if
    cfg.normalize, ``prefilter``, symmetric pad, one forward FFT, then for
    each chunk of ``filter_chunk`` filters (a ``lax.map`` over the bank): one
    batched product with the transfer functions, batched inverse FFT, crop
    and magnitude sqrt(re^2 + im^2) (cheaper than the overflow-safe complex
    abs). The Gaussian channel pooling of all n_filters magnitude maps
    follows the loop as two matmuls: on a CPU core a loop of only FFTs and
    elementwise work runs about 8 % faster than one that also pools, at the
    cost of keeping the n_filters x image_size^2 magnitudes (2 MiB per
    frame in float32).
    Jittable (cfg static) and vmappable over frames (see
    cfg.vmap_sequential). Feature order: see the module docstring.
    """
    x = jnp.asarray(img)
    if x.ndim != 2:
        raise ValueError(f"gist: expected a grey image (H, W), got shape {x.shape}")
    if cfg.vmap_sequential:
        return _sequential(cfg)(x)
    return _one(cfg, x)


def _one(cfg: GistConfig, x):
    return _gist(cfg, x) if cfg.sample_steps is None else _gist_sampled(cfg, x)


@functools.lru_cache(maxsize=16)
def _sequential(cfg: GistConfig):
    """``_gist`` whose vmap rule is a ``lax.map`` over the batch (cfg.vmap_sequential)."""

    @jax.custom_batching.custom_vmap
    def one(x):
        return _one(cfg, x)

    @one.def_vmap
    def _rule(axis_size, in_batched, x):
        del axis_size
        if not in_batched[0]:
            return one(x), False
        return jax.lax.map(one, x), True

    return one


def _prepared(cfg: GistConfig, x):
    """One image resized, normalised where cfg says, and prefiltered: what both Gist paths
    take their spectrum of."""
    x = _resize(cfg, x)
    if cfg.normalize:
        x = _normalize(x)
    return prefilter(cfg, x)


def _gist(cfg: GistConfig, x):
    """``gist`` of one (H, W) image."""
    dtype = _float_dtype(x)
    x = _prepared(cfg, x.astype(dtype))
    p, s, n, c = cfg.pad, cfg.image_size, cfg.fft_size, cfg.filter_chunk
    x = jnp.pad(x, p, mode="symmetric")
    spec = jnp.fft.fft2(x)
    bank = jnp.asarray(filter_bank(cfg), dtype).reshape(cfg.n_filters // c, c, n, n)
    wp = jnp.asarray(pooling_weights(cfg), dtype)

    def chunk(g):
        r = jnp.fft.ifft2(spec[None] * g)[:, p : p + s, p : p + s]
        return jnp.sqrt(r.real * r.real + r.imag * r.imag)

    mag = jax.lax.map(chunk, bank).reshape(cfg.n_filters, s, s)
    pooled = jnp.matmul(mag, wp, precision=HIGHEST)
    return jnp.einsum("yk,fyl->fkl", wp, pooled, precision=HIGHEST).reshape(-1)


FOLD_TINY = 1e-9  # transfer-function blocks below this share of the largest are skipped


@functools.lru_cache(maxsize=64)
def _fold_blocks(cfg: GistConfig, scale: int, d: int) -> tuple:
    """The (row, column) blocks of m = fft_size / d frequencies (FFT order) in which some
    transfer function of `scale` exceeds FOLD_TINY of the bank's largest value: the
    others add nothing above float rounding to the fold (the coarse scales' pass bands
    are small discs round the origin)."""
    n, m = cfg.fft_size, cfg.fft_size // d
    g = filter_bank(cfg).reshape(cfg.n_scales, cfg.n_orientations, n, n)[scale]
    top = FOLD_TINY * float(g.max())
    return tuple((q, t) for q in range(d) for t in range(d)
                 if g[:, q * m:(q + 1) * m, t * m:(t + 1) * m].max() > top)


def _gist_sampled(cfg: GistConfig, x):
    """``gist`` of one (H, W) image with cfg.sample_steps (see GistConfig).

    A scale of step d evaluates r = ifft2(spec G) at the block centres y0 + d a,
    y0 = pad + (d - 1) / 2, a = 0 .. image_size / d - 1 (each axis). With m = n / d,
    r(y0 + d a) = (1 / n^2) sum_k P_k exp(2 pi i k y0 / n) exp(2 pi i k a / m),
    P = spec G, k the signed frequency: the m-point inverse DFT of the spectrum
    times the ramp exp(2 pi i k y0 / n), folded onto k mod m (summed over the d
    blocks of m frequencies), times m^2 / n^2. The ramp multiplies the spectrum
    once per distinct step; the fold sums the real and imaginary parts separately
    (real bank) over the blocks of ``_fold_blocks``, as slices (a reshape and sum
    runs 3x slower on a CPU core). Channels: ``sampled_pooling_weights``.
    """
    dtype = _float_dtype(x)
    x = _prepared(cfg, x.astype(dtype))
    p, s, n, no = cfg.pad, cfg.image_size, cfg.fft_size, cfg.n_orientations
    spec = jnp.fft.fft2(jnp.pad(x, p, mode="symmetric"))
    bank = filter_bank(cfg).reshape(cfg.n_scales, no, n, n)
    shifted = {}
    out = []
    for i, d in enumerate(cfg.steps):
        if d not in shifted:
            ramp = _sample_ramp(cfg, d)
            sp = spec * jnp.asarray(np.outer(ramp, ramp), spec.dtype)
            shifted[d] = (sp.real, sp.imag)
        re, im = shifted[d]
        m, k = n // d, s // d
        g = jnp.asarray(bank[i], dtype)
        blocks = _fold_blocks(cfg, i, d)

        def fold(a):
            acc = None
            for q, t in blocks:
                rows, cols = slice(q * m, (q + 1) * m), slice(t * m, (t + 1) * m)
                term = a[None, rows, cols] * g[:, rows, cols]
                acc = term if acc is None else acc + term
            return acc

        r = jnp.fft.ifft2(jax.lax.complex(fold(re), fold(im)))[:, :k, :k]
        mag = jnp.sqrt(r.real * r.real + r.imag * r.imag) * (1.0 / (d * d))
        wp = jnp.asarray(sampled_pooling_weights(cfg, d), dtype)
        pooled = jnp.matmul(mag, wp, precision=HIGHEST)
        out.append(jnp.einsum("yk,fyl->fkl", wp, pooled, precision=HIGHEST))
    return jnp.concatenate(out).reshape(-1)


# ----------------------------------------------------------------------------
# OpenCV


def _cv_resize(cfg: GistConfig, x: np.ndarray) -> np.ndarray:
    """cv2.resize one axis at a time: INTER_AREA to shrink, INTER_LINEAR to grow."""
    s = cfg.image_size
    h, w = x.shape
    if w != s:
        x = cv2.resize(x, (s, h), interpolation=cv2.INTER_AREA if s < w else cv2.INTER_LINEAR)
    if h != s:
        x = cv2.resize(x, (s, s), interpolation=cv2.INTER_AREA if s < h else cv2.INTER_LINEAR)
    return x


def _cv_filter(x: np.ndarray, transfer: np.ndarray) -> np.ndarray:
    """real(ifft2(fft2(x) * transfer)) for a real transfer function, with cv2.dft."""
    spec = cv2.dft(x, flags=cv2.DFT_COMPLEX_OUTPUT)
    spec = spec * transfer[..., None]
    return cv2.idft(spec, flags=cv2.DFT_SCALE | cv2.DFT_REAL_OUTPUT)


def prefilter_cv(cfg: GistConfig, img: np.ndarray, dtype=np.float64) -> np.ndarray:
    """``prefilter`` with OpenCV (cv2.log, cv2.copyMakeBorder, cv2.dft)."""
    x = np.ascontiguousarray(img, dtype=dtype)
    s, w = cfg.image_size, cfg.prefilter_pad
    if x.shape != (s, s):
        raise ValueError(f"prefilter_cv: image shape {x.shape} != ({s}, {s})")
    n = _prefilter_size(cfg)
    x = cv2.log(x + 1.0)
    x = cv2.copyMakeBorder(x, w, n - s - w, w, n - s - w, cv2.BORDER_REFLECT)
    g = prefilter_kernel(cfg)
    gf = np.outer(g, g).astype(dtype)
    out = x - _cv_filter(x, gf)
    localstd = cv2.sqrt(np.abs(_cv_filter(out * out, gf)))
    out = out / (0.2 + localstd)
    return out[w : w + s, w : w + s]


def gist_cv(cfg: GistConfig, img: np.ndarray, dtype=np.float64) -> np.ndarray:
    """Gist features (n_features,) with OpenCV, for real camera frames.

    img: (H, W) grey or (H, W, 3) BGR (converted with cv2.cvtColor), any
    numeric type. Same steps and feature order as ``gist``: cv2.resize per
    axis, [0, 255] rescale, ``prefilter_cv``, cv2.copyMakeBorder
    (BORDER_REFLECT = symmetric), cv2.dft, the bank, inverse cv2.dft,
    cv2.magnitude, Gaussian channel pooling. Computes in ``dtype``.
    """
    x = np.asarray(img)
    if x.ndim == 3 and x.shape[2] == 3:
        x = cv2.cvtColor(x.astype(np.float32) if x.dtype != np.uint8 else x, cv2.COLOR_BGR2GRAY)
    if x.ndim != 2:
        raise ValueError(f"gist_cv: expected (H, W) or (H, W, 3), got shape {np.shape(img)}")
    x = _cv_resize(cfg, np.ascontiguousarray(x, dtype=dtype))
    if cfg.normalize:
        x = x - x.min()
        hi = x.max()
        x = x * (255.0 / hi) if hi > 0 else x
    x = prefilter_cv(cfg, x, dtype)
    p, s = cfg.pad, cfg.image_size
    x = cv2.copyMakeBorder(x, p, p, p, p, cv2.BORDER_REFLECT)
    spec = cv2.dft(x, flags=cv2.DFT_COMPLEX_OUTPUT)
    bank = filter_bank(cfg).astype(dtype)
    wp = pooling_weights(cfg)
    out = np.empty((cfg.n_filters, cfg.n_blocks, cfg.n_blocks))
    if cfg.sample_steps is not None:
        _sampled_cv(cfg, spec, bank, out)
        return out.reshape(-1).astype(dtype)
    for f in range(cfg.n_filters):
        r = cv2.idft(spec * bank[f][..., None], flags=cv2.DFT_SCALE | cv2.DFT_COMPLEX_OUTPUT)
        r = r[p : p + s, p : p + s]
        mag = cv2.magnitude(np.ascontiguousarray(r[..., 0]), np.ascontiguousarray(r[..., 1]))
        out[f] = wp.T @ mag @ wp
    return out.reshape(-1).astype(dtype)


def _sampled_cv(cfg: GistConfig, spec: np.ndarray, bank: np.ndarray, out: np.ndarray) -> None:
    """Channel averages of cfg.sample_steps into out (n_filters, n_blocks, n_blocks):
    the response at each scale's sample points by the inverse DFT summed directly,
    r(y, x) = (1 / n^2) sum_k P_k exp(2 pi i (k_y y + k_x x) / n), k signed, as matrix
    products (float64)."""
    n, p = cfg.fft_size, cfg.pad
    k = np.fft.fftfreq(n, 1.0 / n)
    sp = spec[..., 0].astype(np.float64) + 1j * spec[..., 1]
    for i, d in enumerate(cfg.steps):
        y = p - 0.5 + sample_points(cfg, d)  # padded pixel index of each sample
        e = np.exp(2j * np.pi * np.outer(y, k) / n)
        w = sampled_pooling_weights(cfg, d)
        for j in range(cfg.n_orientations):
            f = i * cfg.n_orientations + j
            r = e @ (sp * bank[f]) @ e.T / n**2
            out[f] = w.T @ np.abs(r) @ w
