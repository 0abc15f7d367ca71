"""Gist: JAX against OpenCV, filter selectivity, layout, prefilter, jit/vmap, config."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.worlds import gist

CFG = gist.GistConfig()
GIST = jax.jit(gist.gist, static_argnums=0)
S = CFG.image_size


# float64 against OpenCV in float64: per-feature relative errors of 3e-14 to 4.2e-14 measured
# (four images, two sizes, two configs); the bound keeps a margin of 20x.
F64_TOL = 1e-12


def _rel(a, b):
    """Per-feature relative error."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.max(np.abs(a - b) / np.abs(b))


def _grating(f, phi, size=S, phase=0.3):
    """cos(2 pi f (x cos phi + y sin phi)), x = column, y = row, f in cycles per pixel."""
    y, x = np.mgrid[:size, :size].astype(np.float64)
    return 128 + 100 * np.cos(2 * np.pi * f * (x * np.cos(phi) + y * np.sin(phi)) + phase)


def _structured(size=S):
    """A drawn scene: road-like polygon, lines, circles, a checkerboard patch, a ramp."""
    img = np.tile(np.linspace(40, 90, size), (size, 1))
    pts = np.array([[size // 2 - 10, size // 3], [size // 2 + 10, size // 3], [size - 1, size - 1], [0, size - 1]])
    cv2.fillPoly(img, [pts.astype(np.int32)], 160.0)
    cv2.line(img, (size // 2, size // 3), (size // 2, size - 1), 250.0, 2)
    cv2.circle(img, (size // 5, size // 5), size // 10, 220.0, -1)
    yy, xx = np.mgrid[: size // 4, : size // 4]
    img[: size // 4, -size // 4 :] = np.where((yy // 4 + xx // 4) % 2, 255.0, 0.0)
    return img


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(0)
    return np.stack([rng.random((S, S)) * 255, _structured(), cv2.GaussianBlur(rng.random((S, S)) * 255, (0, 0), 3)])


@pytest.fixture(scope="module")
def gist_images(images):
    return np.stack([np.asarray(GIST(CFG, jnp.asarray(im))) for im in images])


@pytest.fixture(scope="module")
def gratings():
    """One grating per filter, at that filter's centre frequency and orientation."""
    imgs = []
    for i in range(CFG.n_scales):
        for j in range(CFG.n_orientations):
            imgs.append(_grating(CFG.f0 / CFG.scale_ratio**i, -np.pi * j / CFG.n_orientations))
    return np.stack(imgs)


@pytest.fixture(scope="module")
def gist_gratings(gratings):
    return np.asarray(jax.jit(jax.vmap(lambda im: gist.gist(CFG, im)))(jnp.asarray(gratings)))


def test_matches_opencv_float64(images, gist_images):
    for im, f in zip(images, gist_images):
        ref = gist.gist_cv(CFG, im)
        assert f.shape == ref.shape == (2048,)
        assert _rel(f, ref) < F64_TOL


@pytest.mark.parametrize("shape", [(256, 192), (90, 100)])
def test_matches_opencv_resized(shape):
    """Other input sizes: area shrink and linear growth, as cv2.resize does them."""
    rng = np.random.default_rng(1)
    im = cv2.GaussianBlur(rng.random(shape) * 255, (0, 0), 1.5)
    f = np.asarray(GIST(CFG, jnp.asarray(im)))
    assert _rel(f, gist.gist_cv(CFG, im)) < F64_TOL


def test_matches_opencv_other_config():
    """A smaller, non-default bank and grid (fewer scales and orientations, pad = image size)."""
    cfg = gist.GistConfig(image_size=32, n_scales=3, n_orientations=6, n_blocks=4, pad=32, channel_sigma=5.0)
    im = _structured(48)
    f = np.asarray(GIST(cfg, jnp.asarray(im)))
    assert f.shape == (3 * 6 * 16,) == (gist.n_features(cfg),)
    assert _rel(f, gist.gist_cv(cfg, im)) < F64_TOL


def test_matches_opencv_float32(images):
    with jax.enable_x64(False):
        f = np.asarray(GIST(CFG, jnp.asarray(images[1], jnp.float32)))
        assert f.dtype == np.float32
    assert _rel(f, gist.gist_cv(CFG, images[1])) < 1e-4  # measured 1.7e-5
    assert _rel(gist.gist_cv(CFG, images[1], np.float32), gist.gist_cv(CFG, images[1])) < 1e-4  # 3.4e-5


def test_gabor_selectivity(gist_gratings):
    """Every grating excites its own filter (scale and orientation) most."""
    per_filter = gist_gratings.reshape(len(gist_gratings), CFG.n_filters, -1).mean(axis=2)
    np.testing.assert_array_equal(np.argmax(per_filter, axis=1), np.arange(CFG.n_filters))
    # and clearly: own response over the best other filter
    own = per_filter[np.arange(CFG.n_filters), np.arange(CFG.n_filters)]
    other = np.where(np.eye(CFG.n_filters, dtype=bool), -np.inf, per_filter).max(axis=1)
    assert np.all(own > 1.3 * other)


def test_filter_bank_closed_form():
    bank = gist.filter_bank(CFG)
    n = CFG.fft_size
    assert bank.shape == (32, n, n) and n == 192
    assert CFG.angular_bandwidth == 1.0
    f = np.fft.fftfreq(n, 1.0 / n)
    for i in range(CFG.n_scales):
        for j in range(CFG.n_orientations):
            g = bank[i * 8 + j]
            ky, kx = np.unravel_index(np.argmax(g), g.shape)
            radius = n * 0.3 / 1.85**i
            phi = -np.pi * j / 8
            assert abs(np.hypot(f[kx], f[ky]) - radius) <= 1.0
            assert abs(np.angle(np.exp(1j * (np.arctan2(f[ky], f[kx]) - phi)))) <= 1.0 / radius + 1e-9
            assert 0.98 < g.max() <= 1.0
            # one point of the formula, written out
            fx, fy = 5.0, -3.0
            th = np.angle(np.exp(1j * (np.arctan2(fy, fx) + np.pi * j / 8)))
            expect = np.exp(-3.5 * (np.hypot(fx, fy) / radius - 1) ** 2 - 2 * np.pi * th**2)
            assert np.isclose(g[-3, 5], expect, rtol=1e-12)


def test_feature_order_localised_patch():
    """A patch at pixel (row 24, col 104) lands in channel (ky, kx) = (1, 6)."""
    y, x = np.mgrid[:S, :S].astype(np.float64)
    env = np.exp(-((y - 24) ** 2 + (x - 104) ** 2) / (2 * 6.0**2))
    im = 128 + 100 * env * np.cos(2 * np.pi * 0.3 * x)  # scale 0, orientation 0
    v = np.asarray(GIST(CFG, jnp.asarray(im))).reshape(4, 8, 8, 8)
    assert np.unravel_index(np.argmax(v[0, 0]), (8, 8)) == (1, 6)
    assert np.unravel_index(np.argmax(v.sum(axis=(2, 3))), (4, 8)) == (0, 0)
    assert gist.feature_index(CFG, 0, 0, 1, 6) == 14
    assert gist.n_features(CFG) == 2048
    assert v.reshape(-1)[gist.feature_index(CFG, 2, 5, 3, 7)] == v[2, 5, 3, 7]


def test_prefilter_constant_is_zero():
    pre = jax.jit(gist.prefilter, static_argnums=0)
    for c in (0.0, 37.0, 255.0):
        im = np.full((S, S), c)
        assert np.max(np.abs(np.asarray(pre(CFG, jnp.asarray(im))))) < 1e-10
        assert np.max(np.abs(gist.prefilter_cv(CFG, im))) < 1e-10
    assert np.max(np.abs(np.asarray(GIST(CFG, jnp.full((S, S), 37.0))))) < 1e-10


def test_prefilter_matches_fft_reference(images):
    """Circulant-matmul prefilter == the FFT form of prefilt.m (NumPy) == OpenCV."""
    im = images[1]
    w = CFG.prefilter_pad
    x = np.pad(np.log(im + 1.0), w, mode="symmetric")
    n = x.shape[0]
    fy, fx = np.meshgrid(np.fft.fftfreq(n, 1 / n), np.fft.fftfreq(n, 1 / n), indexing="ij")
    gf = np.exp(-(fx**2 + fy**2) / (CFG.fc_prefilter**2 / np.log(2)))
    out = x - np.real(np.fft.ifft2(np.fft.fft2(x) * gf))
    out = out / (0.2 + np.sqrt(np.abs(np.fft.ifft2(np.fft.fft2(out**2) * gf))))
    ref = out[w:-w, w:-w]
    pre = jax.jit(gist.prefilter, static_argnums=0)
    np.testing.assert_allclose(np.asarray(pre(CFG, jnp.asarray(im))), ref, atol=1e-10)
    np.testing.assert_allclose(gist.prefilter_cv(CFG, im), ref, atol=1e-10)


def test_grey_range_invariance(images, gist_images):
    f = np.asarray(GIST(CFG, jnp.asarray(0.5 * images[0] + 3.0)))
    np.testing.assert_allclose(f, gist_images[0], rtol=1e-9)


def test_jit_equals_eager(images, gist_images):
    eager = np.asarray(gist.gist(CFG, jnp.asarray(images[2])))
    np.testing.assert_allclose(eager, gist_images[2], rtol=1e-10, atol=1e-14)


def test_vmap_equals_loop(gratings, gist_gratings):
    for k in (0, 13, 31):
        single = np.asarray(GIST(CFG, jnp.asarray(gratings[k])))
        np.testing.assert_allclose(gist_gratings[k], single, rtol=1e-9, atol=1e-13)


def test_vmap_sequential_same_features(gratings, gist_gratings):
    cfg = gist.GistConfig(vmap_sequential=True)
    out = jax.jit(jax.vmap(lambda im: gist.gist(cfg, im)))(jnp.asarray(gratings[:3]))
    np.testing.assert_allclose(out, gist_gratings[:3], rtol=1e-9, atol=1e-13)


def test_filter_chunk_same_features(images, gist_images):
    cfg = gist.GistConfig(filter_chunk=8)
    np.testing.assert_allclose(np.asarray(GIST(cfg, jnp.asarray(images[0]))), gist_images[0], rtol=1e-10)


STEPS = gist.GistConfig(sample_steps=(2, 2, 4, 4))


def test_sampled_matches_direct_dft(images):
    """Sampled scales (folded inverse DFTs) against the inverse DFT summed directly at the
    block centres (gist_cv), float64."""
    for im in images[1:]:
        f = np.asarray(GIST(STEPS, jnp.asarray(im)))
        ref = gist.gist_cv(STEPS, im)
        np.testing.assert_allclose(f, ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())


def test_sampled_matches_direct_dft_float32(images):
    """The same in float32, the driving loop's dtype (on a GPU: its products at full
    precision, not TF32)."""
    with jax.enable_x64(False):
        f = np.asarray(GIST(STEPS, jnp.asarray(images[1], jnp.float32)))
        assert f.dtype == np.float32
    assert _rel(f, gist.gist_cv(STEPS, images[1])) < 1e-4  # measured 1.7e-5 on a CPU


def test_sampled_step_one_is_every_pixel(images, gist_images):
    cfg = gist.GistConfig(sample_steps=(1, 1, 1, 1))
    np.testing.assert_allclose(np.asarray(GIST(cfg, jnp.asarray(images[1]))), gist_images[1],
                               rtol=1e-9, atol=1e-12)


def test_sampled_close_to_every_pixel(images, gist_images):
    """Block-centre samples average to nearly the every-pixel channels: within 5 % of each
    scale's largest feature, and within 1 % at the coarse scales (steps 4)."""
    for im, full in zip(images[1:], gist_images[1:]):
        f = np.asarray(GIST(STEPS, jnp.asarray(im))).reshape(CFG.n_scales, -1)
        full = full.reshape(CFG.n_scales, -1)
        err = np.abs(f - full).max(axis=1) / np.abs(full).max(axis=1)
        assert err.max() < 0.05 and err[2:].max() < 0.01, err


def test_sampled_vmap_sequential(gratings):
    seq = gist.GistConfig(sample_steps=(2, 2, 4, 4), vmap_sequential=True)
    out = jax.jit(jax.vmap(lambda im: gist.gist(seq, im)))(jnp.asarray(gratings[:2]))
    one = [np.asarray(GIST(STEPS, jnp.asarray(g))) for g in gratings[:2]]
    np.testing.assert_allclose(out, one, rtol=1e-9, atol=1e-13)


def test_input_types():
    im = (np.random.default_rng(3).random((S, S)) * 255).astype(np.uint8)
    with jax.enable_x64(False):
        f = np.asarray(GIST(CFG, jnp.asarray(im)))
    assert f.dtype == np.float32 and f.shape == (2048,)
    bgr = np.repeat(im[:, :, None], 3, axis=2)
    np.testing.assert_allclose(gist.gist_cv(CFG, bgr), gist.gist_cv(CFG, im), rtol=1e-12)
    with pytest.raises(ValueError, match="grey image"):
        gist.gist(CFG, jnp.zeros((4, S, S)))


@pytest.mark.parametrize("n_in,n_out", [(256, 128), (192, 128), (331, 128), (90, 128), (128, 128)])
def test_resize_matrix_matches_cv2(n_in, n_out):
    rng = np.random.default_rng(n_in)
    x = rng.random((5, n_in))
    m = gist.resize_matrix(n_in, n_out)
    np.testing.assert_allclose(m.sum(axis=1), 1.0, rtol=1e-12)
    interp = cv2.INTER_AREA if n_out < n_in else cv2.INTER_LINEAR
    ref = cv2.resize(x, (n_out, 5), interpolation=interp)
    np.testing.assert_allclose(x @ m.T, ref, atol=2e-3 if n_in % n_out and n_out < n_in else 1e-9)


@pytest.mark.parametrize(
    "field,value",
    [
        ("image_size", 4),
        ("image_size", 128.0),
        ("n_scales", 0),
        ("n_orientations", -1),
        ("n_blocks", 0),
        ("n_blocks", 200),
        ("pad", -1),
        ("pad", 500),
        ("fc_prefilter", 0.0),
        ("channel_sigma", -2.0),
        ("channel_sigma", float("nan")),
        ("a", 0.0),
        ("f0", 0.7),
        ("scale_ratio", 1.0),
        ("b", -1.0),
        ("prefilter_pad", -3),
        ("normalize", 1),
        ("filter_chunk", 5),
        ("vmap_sequential", 1),
        ("sample_steps", (2, 2)),
        ("sample_steps", (3, 1, 1, 1)),
        ("sample_steps", (0, 1, 1, 1)),
    ],
)
def test_bad_config_raises(field, value):
    with pytest.raises(ValueError, match=rf"GistConfig\.{field}="):
        gist.GistConfig(**{field: value})


def test_config_hashable():
    assert hash(gist.GistConfig()) == hash(gist.GistConfig())
    with pytest.raises(AttributeError):
        CFG.pad = 3
