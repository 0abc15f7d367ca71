"""Worlds drawn per seed: drivable circuits, determinism, fixed shapes, the chapter default."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.spatial

from jlearn.worlds.drive import camera, car, teacher, track, worlds

RANDOM = worlds.WorldRanges(world="random", px_per_m=20.0)


@pytest.fixture(scope="module")
def batch():
    seeds = list(range(6))
    return seeds, worlds.draw_many(RANDOM, seeds), worlds.build_many(RANDOM, seeds)


def _leaves(w):
    return [np.asarray(a) for a in jax.tree_util.tree_leaves(w)]


def _index(b, i):
    """World i of a batch (sliced on the host: no compile per leaf)."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[i]), b)


def test_drawn_layouts_are_closed_simple_circuits_within_range():
    r = RANDOM
    n_corners, n_straight0 = set(), 0
    for seed in range(120):
        lay = worlds.draw_layout(r, seed, lane_width=0.5)
        trk = track.build(lay, 1024)
        p = np.asarray(trk.points, float)
        # closed: the step from the last sample back to the first is one spacing
        steps = np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1)
        np.testing.assert_allclose(steps, float(trk.length) / len(p), rtol=1e-3)
        # simple and closed: total turning +-2 pi (a figure of eight turns 0 or +-4 pi)
        ang = np.arctan2(*np.diff(np.vstack([p, p[:1]]), axis=0).T[::-1])
        turn = float(np.sum((np.diff(np.append(ang, ang[0])) + np.pi) % (2 * np.pi) - np.pi))
        assert abs(abs(turn) - 2 * math.pi) < 1e-6, (seed, lay.tiles)
        # no two parts closer than a lane and the widest markers (independent KD tree)
        s = np.asarray(trk.s, float)
        tree = scipy.spatial.cKDTree(p)
        ij = tree.query_pairs(0.5 + 2 * worlds.marker_reach(), output_type="ndarray")
        gap = np.abs(s[ij[:, 0]] - s[ij[:, 1]])
        assert np.all(np.minimum(gap, float(trk.length) - gap) < math.pi / 2 + 0.01), lay.tiles
        cells = np.array(lay.cells())
        assert len(set(map(tuple, cells))) == len(cells)  # no tile visited twice
        assert cells.min() >= 0 and cells.max() < r.max_grid
        corners = sum(k != "S" for k in lay.tiles)
        assert r.corners[0] <= corners <= r.corners[1]
        assert r.tiles[0] <= len(lay.tiles) <= r.tiles[1]
        assert min(worlds.straight_runs(lay)) >= r.straight_tiles[0]
        assert lay.tiles[0] == "S" or "S" not in lay.tiles
        n_corners.add(corners)
        n_straight0 += min(worlds.straight_runs(lay)) == 0
    # the family is not one shape: several corner counts, both turn kinds, back-to-back corners
    assert len(n_corners) >= 3 and n_straight0 > 0


def test_layout_ranges_are_obeyed():
    r = worlds.WorldRanges(world="random", max_grid=8, corners=(6, 8), straight_tiles=(1, 3),
                           tiles=(10, 40), directions=("cw",))
    seen = set()
    for seed in range(40):
        lay = worlds.draw_layout(r, seed, 0.5)
        seen.add(sum(k != "S" for k in lay.tiles))
        assert min(worlds.straight_runs(lay)) >= 1 and 10 <= len(lay.tiles) <= 40
        # clockwise: the right corners outnumber the left ones by four
        assert lay.tiles.count("R") - lay.tiles.count("L") == 4
    assert seen == {6, 8}
    # a grid with room for two blocks a side admits six corners at most: eight gives way
    small = worlds.WorldRanges(world="random", corners=(6, 8), straight_tiles=(1, 3),
                               max_tries=200)
    assert {sum(k != "S" for k in worlds.draw_layout(small, s, 0.5).tiles)
            for s in range(10)} == {6}


def test_boundary_rejects_holes_and_pinches():
    assert worlds.boundary({(0, 0)}) == [(0, 0), (1, 0), (1, 1), (0, 1)]
    ring = {(i, j) for i in range(3) for j in range(3)} - {(1, 1)}
    assert worlds.boundary(ring) is None
    assert worlds.boundary({(0, 0), (1, 1)}) is None
    assert len(worlds.boundary({(0, 0), (1, 0), (0, 1)})) == 6  # an L: six corners


def test_teacher_drives_a_lap_of_every_drawn_world(batch):
    _, specs, b = batch
    ccfg, tcfg = car.CarConfig(), teacher.TeacherConfig(noise_std=0.0)
    n = int(math.ceil(float(jnp.max(b.trk.length)) / (ccfg.speed * ccfg.dt))) + 30

    def lap(w):
        def body(st, _):
            cs, ts = st
            ts, u = teacher.step(tcfg, ts, w.trk, cs, jax.random.PRNGKey(0))
            ct, s, _ = track.locate(w.trk, jnp.stack([cs.x, cs.y]))
            return (car.step(ccfg, cs, u), ts), (ct, s)

        _, out = jax.lax.scan(body, (car.from_pose(worlds.start_pose(w)), teacher.init(tcfg)),
                              None, length=n)
        return out

    ct, s = (np.asarray(a, float) for a in jax.jit(jax.vmap(lap))(b))
    hw = np.asarray(b.trk.half_width, float)
    length = np.asarray(b.trk.length, float)
    for i, sp in enumerate(specs):
        # the car stays well inside its lane (the operator's threshold is 0.6 half lane)
        assert np.abs(ct[i]).max() < 0.5 * hw[i], (sp.layout.tiles, np.abs(ct[i]).max())
        d = np.diff(s[i])
        progress = np.sum(np.where(d < -length[i] / 2, d + length[i], d))
        assert progress > length[i]  # a whole lap


def test_a_seeds_world_is_the_same_at_any_batch_size_and_order():
    one = worlds.build_many(RANDOM, [3])
    eight = worlds.build_many(RANDOM, [7, 0, 3, 12, 5, 1, 9, 4])
    backwards = worlds.build_many(RANDOM, [4, 9, 1, 5, 12, 3, 0, 7])
    for a, b, c in zip(_leaves(one), _leaves(eight), _leaves(backwards)):
        np.testing.assert_array_equal(a[0], b[2])
        np.testing.assert_array_equal(a[0], c[5])
    assert worlds.draw(RANDOM, 3) == worlds.draw_many(RANDOM, [9, 3])[1]
    # the texture is the one the spec draws, the camera and lighting its values
    sp = worlds.draw(RANDOM, 3)
    np.testing.assert_array_equal(np.asarray(one.image[0]), worlds.ground(sp, RANDOM).image)
    np.testing.assert_allclose(np.asarray(one.view.gamma[0]), sp.gamma, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(one.view.d_pitch_deg[0]), sp.d_pitch_deg, rtol=1e-6)


def test_seeds_draw_different_worlds(batch):
    _, specs, b = batch
    assert len({sp.layout for sp in specs}) == len(specs)
    assert len({sp.look for sp in specs}) == len(specs)
    assert len({round(sp.gain, 9) for sp in specs}) == len(specs)
    assert len({sp.markers.kind for sp in specs}) >= 2
    im = np.asarray(b.image)
    assert not np.array_equal(im[0], im[1])


def test_stacked_worlds_have_fixed_shapes_and_masks(batch):
    seeds, specs, b = batch
    B, side = len(seeds), int(math.ceil(RANDOM.canvas_m * RANDOM.px_per_m))
    assert b.image.shape == (B, side, side) and b.image.dtype == jnp.uint8
    assert b.trk.points.shape == (B, 2048, 2) and b.trk_rev.points.shape == (B, 2048, 2)
    assert b.tiles.shape == (B, RANDOM.max_tiles) and b.cells.shape == (B, RANDOM.max_tiles, 2)
    assert b.corner_end.shape == (B, RANDOM.max_corners) and b.start.shape == (B, 3)
    assert b.view.gain.shape == (B,) and b.meta.origin[0].shape == (B,)
    for i, sp in enumerate(specs):
        lay = sp.layout
        n = len(lay.tiles)
        assert int(b.tile_mask[i].sum()) == n and np.all(np.asarray(b.tiles[i, n:]) == -1)
        codes = [worlds.TILE_CODES[k] for k in lay.tiles]
        np.testing.assert_array_equal(np.asarray(b.tiles[i, :n]), codes)
        np.testing.assert_array_equal(np.asarray(b.cells[i, :n]), np.array(lay.cells()))
        nc = sum(k != "S" for k in lay.tiles)
        assert int(b.n_corners[i]) == nc
        for ends in (b.corner_end[i], b.corner_end_rev[i]):
            e = np.asarray(ends)
            assert np.isfinite(e[:nc]).all() and np.isnan(e[nc:]).all()
            assert np.sum(np.diff(e[:nc]) < 0) <= 1  # travel order (the last may wrap to 0)
        assert float(b.lane_width[i]) == pytest.approx(lay.lane_width, rel=1e-6)
        assert float(b.teacher_noise_std[i]) == pytest.approx(sp.teacher_noise_std, rel=1e-6)
        # the reversed track covers the same centreline the other way round
        assert float(b.trk_rev.length[i]) == pytest.approx(float(b.trk.length[i]), rel=1e-6)
    other = worlds.build(worlds.draw(worlds.WorldRanges(world="random", px_per_m=10.0), 0),
                         worlds.WorldRanges(world="random", px_per_m=10.0))
    with pytest.raises(ValueError, match="world 1 has shapes"):
        worlds.stack_worlds([_index(b, 0), other])


def test_start_pose_is_the_drawn_offset(batch):
    _, specs, b = batch

    def where(w):
        pose = worlds.start_pose(w)
        ct, s, idx = track.locate(w.trk, pose[:2])
        return pose, ct, s, w.trk.tangents[idx]

    pose, ct, s, t = (np.asarray(a, float) for a in jax.jit(jax.vmap(where))(b))
    for i, sp in enumerate(specs):
        assert ct[i] == pytest.approx(sp.start_lateral, abs=1e-4)
        assert s[i] == pytest.approx(sp.start_s, abs=1e-3)
        assert pose[i, 2] == pytest.approx(math.atan2(t[i, 1], t[i, 0]) + sp.start_yaw, abs=1e-2)


def test_one_compiled_render_serves_every_world(batch):
    _, specs, b = batch
    cam = camera.CameraConfig(size=32)
    poses = jax.jit(jax.vmap(worlds.start_pose))(b)
    f = jax.jit(jax.vmap(lambda w, p: camera.render(cam, w.image, w.meta, p, w.view)))
    imgs = np.asarray(f(b, poses), float)
    below = slice(int(math.ceil(cam.horizon_row)) + 4, None)
    for i, sp in enumerate(specs):
        ref = camera.render_cv(cam, worlds.ground(sp, RANDOM), np.asarray(poses[i], float),
                               _index(b.view, i))
        assert np.abs(imgs[i] - ref)[below].mean() < 1.5, i
    assert f._cache_size() == 1


def test_chapter_world_is_the_fixed_default():
    r = worlds.WorldRanges(px_per_m=40.0)
    a, b = worlds.draw(r, 0), worlds.draw(r, 5)
    for sp in (a, b):
        assert sp.layout == track.layouts["chapter"]
        assert sp.look == track.LOOKS["indoor"] and sp.markers == track.MARKERS["a"]
        assert (sp.gain, sp.offset, sp.gamma, sp.d_height, sp.d_pitch_deg) == (1, 0, 1, 0, 0)
        assert sp.teacher_noise_std == teacher.TeacherConfig().noise_std
    assert (a.start_s, a.start_lateral) != (b.start_s, b.start_lateral)
    # the texture is the chapter's default texture at that resolution, pixel for pixel
    ref = track.texture(track.build(track.layouts["chapter"]), px_per_m=40.0)
    g = worlds.ground(a, r)
    np.testing.assert_array_equal(g.image, ref.image)
    assert (g.origin, g.fill) == (ref.origin, ref.fill)
    w = worlds.build(a, r)
    np.testing.assert_allclose(np.asarray(w.corner_end)[:4],
                               track.corner_ends(track.build(track.layouts["chapter"]))[:4],
                               rtol=1e-6)


@pytest.mark.parametrize("kw, field", [
    (dict(world="moon"), "world"), (dict(corners=(2, 6)), "corners"),
    (dict(tile_size=0.8), "tile_size"), (dict(lane_width=(0.4, 0.9)), "lane_width"),
    (dict(gain=(1.2, 0.8)), "gain"), (dict(looks=("indoor", "lava")), "looks"),
    (dict(straight_tiles=(5, 6)), "straight_tiles"),
    (dict(d_pitch_deg=(-30.0, 0.0)), "d_pitch_deg"),
    (dict(max_grid=1), "max_grid"),
])
def test_bad_ranges_raise_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=f"WorldRanges.{field}="):
        worlds.WorldRanges(**kw)


def test_bad_seed_and_impossible_ranges_raise():
    with pytest.raises(ValueError, match="-1"):
        worlds.draw(RANDOM, -1)
    r = worlds.WorldRanges(world="random", max_grid=3, corners=(10, 12), max_tries=20)
    with pytest.raises(ValueError, match="no circuit"):
        worlds.draw(r, 0)


def test_changed_markers_and_road_keep_the_rest_of_the_world():
    for r in (RANDOM, worlds.WorldRanges(px_per_m=20.0)):
        for seed in (0, 4):
            sp = worlds.draw(r, seed)
            mk, road = worlds.changed(sp, r, "markers"), worlds.changed(sp, r, "road")
            assert mk.markers.kind != sp.markers.kind
            assert dataclasses.replace(mk, markers=sp.markers) == sp
            assert road.layout.tiles != sp.layout.tiles
            assert road.layout.lane_width == sp.layout.lane_width
            assert dataclasses.replace(road, layout=sp.layout) == sp
            assert worlds.changed(sp, r, "road") == road  # a pure function of the seed
            worlds.build(road, r)  # fits the same shapes
    chap = worlds.WorldRanges()
    sp = worlds.draw(chap, 0)
    assert worlds.changed(sp, chap, "markers").markers == track.MARKERS["b"]
    assert worlds.changed(sp, chap, "road").layout == track.layouts["notch"]
    with pytest.raises(ValueError, match="'lights'"):
        worlds.changed(sp, chap, "lights")
