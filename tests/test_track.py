"""Track layouts, centreline sampling, lane lookup and ground textures."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.spatial

from jlearn.worlds.drive import track


@pytest.fixture(scope="module")
def chapter():
    return track.build(track.layouts["chapter"])


@pytest.fixture(scope="module")
def textures(chapter):
    return {(look, mk): track.texture(chapter, look, mk, px_per_m=100)
            for look, mk in (("indoor", "a"), ("indoor", "b"), ("outdoor", "a"))}


def _dense_reference(lay, n_per_tile=4000):
    """Independent float64 centreline: walk the tiles again, sample each piece densely."""
    ts, r = lay.tile_size, lay.tile_size / 2
    dirs = {"E": (1, 0), "N": (0, 1), "W": (-1, 0), "S": (0, -1)}
    h = np.array(dirs[lay.heading], float)
    cell = np.array(lay.start, float)
    pts = []
    for k in lay.tiles:
        entry = (cell + 0.5) * ts - h * ts / 2
        u = np.linspace(0, 1, n_per_tile, endpoint=False)
        if k == "S":
            pts.append(entry + np.outer(u * ts, h))
            out = h
        else:
            sgn = 1.0 if k == "L" else -1.0
            c = entry + r * sgn * np.array([-h[1], h[0]])
            a0 = np.arctan2(*(entry - c)[::-1])
            a = a0 + sgn * u * np.pi / 2
            pts.append(c + r * np.stack([np.cos(a), np.sin(a)], -1))
            out = sgn * np.array([-h[1], h[0]])
        h = out
        cell = cell + h
    return np.concatenate(pts)


_locate_many = jax.jit(jax.vmap(track.locate, (None, 0)))


@pytest.mark.parametrize("name", sorted(track.layouts))
def test_layouts_build_closed_uniform_loops(name):
    lay = track.layouts[name]
    trk = track.build(lay)
    n_s = sum(k == "S" for k in lay.tiles)
    n_c = len(lay.tiles) - n_s
    length = n_s * lay.tile_size + n_c * math.pi * lay.tile_size / 4
    assert float(trk.length) == pytest.approx(length, rel=1e-12)
    p = np.asarray(trk.points, float)
    steps = np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1)
    ds = length / len(p)
    # chord of an arc step: 2 r sin(ds / 2r), within 1e-4 relative of ds
    np.testing.assert_allclose(steps, ds, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(trk.s), np.arange(len(p)) * ds, rtol=1e-12, atol=1e-12)
    # tangents: unit and along the finite-difference direction
    t = np.asarray(trk.tangents, float)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-12)
    fd = (np.roll(p, -1, 0) - np.roll(p, 1, 0)) / (2 * ds)
    np.testing.assert_allclose(fd, t, atol=2e-2)
    # corners: radius tile/2 = 0.5 m, one id per corner tile, -1 exactly on straights
    k = np.asarray(trk.curvature)
    c = np.asarray(trk.corner)
    assert set(np.unique(c)) == set(range(-1, n_c))
    np.testing.assert_allclose(np.abs(k[c >= 0]), 1 / 0.5)
    assert np.all(k[c < 0] == 0)
    # every sample lies on the independently walked centreline
    d, _ = scipy.spatial.cKDTree(_dense_reference(lay)).query(p)
    assert d.max() < 2e-3


def test_chapter_layout_size_and_defaults(chapter):
    lay = track.layouts["chapter"]
    assert (lay.tile_size, lay.lane_width) == (1.0, 0.5)
    x0, x1, y0, y1 = np.asarray(chapter.extent)
    assert 5 <= x1 - x0 <= 7 and 5 <= y1 - y0 <= 7
    assert track.n_corners(chapter) == 4
    assert float(chapter.half_width) == 0.25
    assert len(track.layouts) >= 3


def test_reversed_layout_drives_the_same_circuit_backwards():
    for name, lay in track.layouts.items():
        rev = lay.reversed()
        assert rev.reversed() == lay
        a, b = track.build(lay), track.build(rev)
        assert float(a.length) == pytest.approx(float(b.length))
        cte, _, idx = _locate_many(a, b.points)
        assert float(jnp.max(jnp.abs(cte))) < 1e-3
        # tangents point the other way
        dots = jnp.sum(a.tangents[idx] * b.tangents, axis=1)
        assert float(jnp.max(dots)) < -0.99
        assert sorted(k for k in rev.tiles) == sorted(
            {"S": "S", "L": "R", "R": "L"}[k] for k in lay.tiles)


@pytest.mark.parametrize("kw, words", [
    (dict(tiles=tuple("SSSRSSSR")), ["close"]),
    (dict(tiles=tuple("SRSRSRSX")), ["tiles[7]", "'X'"]),
    (dict(tiles=tuple("SRSRSRSRS")), ["twice"]),
    (dict(tiles=tuple("SRSRSRSR"), heading="Q"), ["heading", "'Q'"]),
    (dict(tiles=tuple("SRSRSRSR"), lane_width=1.2), ["lane_width", "1.2"]),
    (dict(tiles=tuple("SRSRSRSR"), tile_size=-1.0), ["tile_size", "-1.0"]),
    (dict(tiles=tuple("LLLLLLLL")), ["twice"]),
])
def test_bad_layouts_raise_naming_the_problem(kw, words):
    with pytest.raises(ValueError) as e:
        track.Layout(**kw)
    for w in words:
        assert w in str(e.value)


def test_layout_is_hashable_and_accepts_strings():
    a = track.Layout(tiles="SRSRSRSR")
    b = track.Layout(tiles=list("SRSRSRSR"))
    assert a == b and hash(a) == hash(b) and a.tiles == tuple("SRSRSRSR")


def test_locate_matches_dense_reference(chapter):
    lay = track.layouts["chapter"]
    ref = _dense_reference(lay, 20000)
    rng = np.random.default_rng(1)
    s = rng.uniform(0, float(chapter.length), 200)
    off = rng.uniform(-0.3, 0.3, 200)
    xy = np.asarray(jax.jit(jax.vmap(track.pose_at, (None, 0, 0)))(chapter, s, off))[:, :2]
    cte, s_hat, idx = _locate_many(chapter, xy)
    dist, j = scipy.spatial.cKDTree(ref).query(xy)
    tangent = np.roll(ref, -1, 0)[j] - ref[j]
    rel = xy - ref[j]
    sign = np.sign(tangent[:, 0] * rel[:, 1] - tangent[:, 1] * rel[:, 0])
    np.testing.assert_allclose(np.asarray(cte), sign * dist, atol=2e-4)
    np.testing.assert_allclose(np.asarray(cte), off, atol=2e-4)
    ds = (np.asarray(s_hat) - s + float(chapter.length) / 2) % float(chapter.length)
    np.testing.assert_allclose(ds, float(chapter.length) / 2, atol=2e-3)
    # jit == eager, vmap == separate calls
    one = jax.jit(track.locate)(chapter, xy[3])
    eager = track.locate(chapter, xy[3])
    assert np.allclose(float(one[0]), float(eager[0])) and int(one[2]) == int(eager[2])
    assert float(cte[3]) == pytest.approx(float(eager[0]), abs=1e-12)
    assert float(s_hat[3]) == pytest.approx(float(eager[1]), abs=1e-12)


def test_locate_sign_convention_left_positive(chapter):
    # s = 1.0 lies on the first straight, heading west: south is left
    p, t = track.point_at(chapter, 1.0)
    assert np.allclose(np.asarray(t), [-1.0, 0.0])
    cte, _, _ = track.locate(chapter, p + jnp.array([0.0, -0.1]))
    assert float(cte) == pytest.approx(0.1, abs=1e-9)


def _sample(g, img, xy):
    """Nearest texture pixel values at world points."""
    uv = np.round(track.world_to_pixel(g, xy)).astype(int)
    return img[uv[:, 1], uv[:, 0]].astype(float)


def test_texture_indoor_draws_road_lines_and_markers(chapter, textures):
    g = textures[("indoor", "a")]
    assert g.image.dtype == np.uint8 and g.image.ndim == 2
    h, w = g.image.shape
    assert w == pytest.approx((6 + 4) * g.px_per_m, abs=1)
    left, right, bottom, top = g.extent
    assert (left, top) == (-2.0, 8.0) and right - left == pytest.approx(w / g.px_per_m)
    pts = np.asarray(chapter.points, float)[::37]
    nrm = np.asarray(chapter.tangents, float)[::37] @ np.array([[0, 1], [-1, 0]])
    road, line, carpet = (_sample(g, g.image, pts + o * nrm) for o in (0.0, 0.235, 0.6))
    assert road.mean() < 80 and line.mean() > 190 and 80 < np.median(carpet) < 140
    # the changed markers differ only off the road
    gb = textures[("indoor", "b")]
    diff = g.image.astype(int) != gb.image.astype(int)
    on_road = _sample(g, diff, pts)
    assert diff.mean() > 0.001 and on_road.sum() == 0


def test_texture_outdoor_and_seeds(chapter, textures):
    g = textures[("outdoor", "a")]
    pts = np.asarray(chapter.points, float)[::37]
    nrm = np.asarray(chapter.tangents, float)[::37] @ np.array([[0, 1], [-1, 0]])
    road, edge, grass = (_sample(g, g.image, pts + o * nrm) for o in (0.0, 0.235, 0.6))
    assert road.mean() > grass.mean() + 30  # light gravel between darker grass
    assert edge.mean() < 190  # no white edge lines outdoors
    a = track.texture(chapter, "indoor", "a", px_per_m=100, seed=0)
    assert np.array_equal(a.image, textures[("indoor", "a")].image)
    b = track.texture(chapter, "indoor", "a", px_per_m=100, seed=1)
    assert not np.array_equal(a.image, b.image)
    with pytest.raises(ValueError, match="look"):
        track.texture(chapter, look="space")
    with pytest.raises(ValueError, match="markers"):
        track.texture(chapter, markers="c")


def test_corner_ends_are_the_ends_of_the_corner_tiles(chapter):
    lay = track.layouts["chapter"]
    lengths = [1.0 if k == "S" else math.pi / 4 for k in lay.tiles]
    ends = np.cumsum(lengths)[[i for i, k in enumerate(lay.tiles) if k != "S"]]
    got = track.corner_ends(chapter, 8)
    ds = float(chapter.length) / chapter.points.shape[0]
    np.testing.assert_allclose(got[:4], ends, atol=1.01 * ds)
    assert np.isnan(got[4:]).all()
    with pytest.raises(ValueError, match="max_corners=3"):
        track.corner_ends(chapter, 3)


def test_named_looks_and_markers_are_the_string_defaults(chapter, textures):
    g = track.texture(chapter, track.LOOKS["indoor"], track.MARKERS["b"], px_per_m=100)
    np.testing.assert_array_equal(g.image, textures[("indoor", "b")].image)
    g = track.texture(chapter, track.Look(), track.Markers(), px_per_m=100)
    np.testing.assert_array_equal(g.image, textures[("indoor", "a")].image)


def test_asphalt_look_and_marker_parameters(chapter):
    pts = np.asarray(chapter.points, float)[::37]
    nrm = np.asarray(chapter.tangents, float)[::37] @ np.array([[0, 1], [-1, 0]])
    g = track.texture(chapter, "asphalt", "none", px_per_m=60)
    road, line, grass = (_sample(g, g.image, pts + o * nrm) for o in (0.0, 0.235, 0.6))
    assert road.mean() < 75 and line.mean() > 170 and 70 < np.median(grass) < 120
    assert g.fill == track.LOOKS["asphalt"].ground_level
    # a darker road level and no lines show in the road's pixels
    dim = track.texture(chapter, dataclasses.replace(track.LOOKS["asphalt"], road_level=30.0,
                                                     lines=False), "none", px_per_m=60)
    assert _sample(dim, dim.image, pts).mean() < road.mean() - 20
    assert _sample(dim, dim.image, pts + 0.235 * nrm).mean() < 100
    # twice the marker spacing: about half the marker pixels
    cover = []
    for spacing in (0.25, 0.5):
        mk = track.Markers(spacing=spacing, level=255.0)
        a = track.texture(chapter, "indoor", mk, px_per_m=60)
        b = track.texture(chapter, "indoor", "none", px_per_m=60)
        cover.append(np.sum(a.image.astype(int) - b.image.astype(int) > 60))
    assert cover[1] == pytest.approx(cover[0] / 2, rel=0.1)


def test_texture_size_m_fixes_the_shape(chapter, textures):
    g = track.texture(chapter, px_per_m=100, size_m=(10.0, 10.0))
    np.testing.assert_array_equal(g.image, textures[("indoor", "a")].image)  # its own size
    big = track.texture(chapter, "outdoor", px_per_m=20, size_m=(12.0, 11.0))
    assert big.image.shape == (220, 240) and big.origin == (-2.0, 8.0)
    with pytest.raises(ValueError, match="size_m"):
        track.texture(chapter, px_per_m=20, size_m=(9.0, 12.0))


@pytest.mark.parametrize("make, words", [
    (lambda: track.Look(ground="sand"), ["Look.ground", "'sand'"]),
    (lambda: track.Look(road_level=300.0), ["Look.road_level", "300.0"]),
    (lambda: track.Look(ground_noise=-1.0), ["Look.ground_noise", "-1.0"]),
    (lambda: track.Markers(kind="cone"), ["Markers.kind", "'cone'"]),
    (lambda: track.Markers(spacing=0.0), ["Markers.spacing", "0.0"]),
])
def test_bad_looks_and_markers_raise_naming_them(make, words):
    with pytest.raises(ValueError) as e:
        make()
    for w in words:
        assert w in str(e.value)
