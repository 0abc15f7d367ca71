"""Camera: validation, homography against closed-form pinhole geometry, JAX render vs OpenCV."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jlearn.worlds.drive import camera, track

CAM = camera.CameraConfig()


@pytest.fixture(scope="module")
def world():
    trk = track.build(track.layouts["chapter"])
    g = track.texture(trk)
    return trk, g, jnp.asarray(g.image, jnp.float32)


@pytest.fixture(scope="module")
def render32(world):
    """One compiled float32 renderer of the default camera, vmapped over poses."""
    _, g, img = world
    f = jax.jit(jax.vmap(lambda p: camera.render(CAM, img, g.meta, p)))

    def run(poses):
        with jax.enable_x64(False):
            return np.asarray(f(jnp.asarray(poses, jnp.float32)), float)
    return run


@pytest.mark.parametrize("kw, field", [
    (dict(height=0.0), "height"), (dict(height=-0.2), "height"),
    (dict(pitch_deg=0.0), "pitch_deg"), (dict(pitch_deg=95.0), "pitch_deg"),
    (dict(hfov_deg=0.0), "hfov_deg"), (dict(hfov_deg=180.0), "hfov_deg"),
    (dict(size=4), "size"), (dict(size=64.5), "size"),
    (dict(supersample=0), "supersample"), (dict(sky=300.0), "sky"),
])
def test_bad_camera_parameters_raise_naming_them(kw, field):
    with pytest.raises(ValueError, match=f"CameraConfig.{field}") as e:
        camera.CameraConfig(**kw)
    assert repr(next(iter(kw.values()))) in str(e.value)


def _to_ground(hm, uv):
    q = hm @ np.array([uv[0], uv[1], 1.0])
    return q[:2] / q[2], q[2]


def test_homography_matches_closed_form_pinhole(world):
    _, g, _ = world
    pose = np.array([1.3, -0.4, 0.7])
    hm = np.asarray(camera.homography(CAM, pose, g, xp=np))
    wm = track.world_to_pixel_matrix(g)
    to_world = np.linalg.inv(wm) @ hm  # image px -> ground metres
    h, p = CAM.height, math.radians(CAM.pitch_deg)
    f, c = CAM.focal_px, (CAM.size - 1) / 2
    assert f == pytest.approx(64.0)
    fwd = np.array([math.cos(pose[2]), math.sin(pose[2])])
    right = np.array([math.sin(pose[2]), -math.cos(pose[2])])
    cam_xy = pose[:2] + CAM.forward * fwd
    # principal point: the optical axis meets the ground h / tan(pitch) ahead
    xy, w = _to_ground(to_world, (c, c))
    assert w > 0
    np.testing.assert_allclose(xy, cam_xy + h / math.tan(p) * fwd, atol=1e-12)
    # a row below the centre looks down by atan(dv / f) more
    for dv in (10.0, 40.0, 63.5):
        xy, _ = _to_ground(to_world, (c, c + dv))
        np.testing.assert_allclose(xy, cam_xy + h / math.tan(p + math.atan(dv / f)) * fwd,
                                   atol=1e-12)
    # a column right of the centre on the centre row: lateral a h / sin(pitch)
    for du in (-50.0, 20.0):
        xy, _ = _to_ground(to_world, (c + du, c))
        want = cam_xy + h / math.tan(p) * fwd + (du / f) * h / math.sin(p) * right
        np.testing.assert_allclose(xy, want, atol=1e-12)
    # horizon: rows above c - f tan(pitch) see the sky (w < 0)
    assert CAM.horizon_row == pytest.approx(c - f * math.tan(p))
    assert _to_ground(to_world, (c, CAM.horizon_row - 0.5))[1] < 0
    assert _to_ground(to_world, (c, CAM.horizon_row + 0.5))[1] > 0
    # in texture pixels: the same as mapping the ground metres through world_to_pixel
    xy, _ = _to_ground(to_world, (c, c + 30))
    uv, _ = _to_ground(hm, (c, c + 30))
    np.testing.assert_allclose(uv, track.world_to_pixel(g, xy), atol=1e-9)


def test_homography_inverts_an_independent_projection(world):
    _, g, _ = world
    pose = np.array([2.0, 5.5, -2.1])
    # camera rotation from scipy: yaw about z, then the OpenCV axes, then the pitch
    base = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)  # world (fwd,left,up) -> cam
    r_wc = (Rotation.from_euler("x", CAM.pitch_deg, degrees=True).as_matrix() @ base
            @ Rotation.from_euler("z", -pose[2]).as_matrix())
    centre = np.array([pose[0] + CAM.forward * math.cos(pose[2]),
                       pose[1] + CAM.forward * math.sin(pose[2]), CAM.height])
    k = np.array([[CAM.focal_px, 0, 63.5], [0, CAM.focal_px, 63.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    local = np.stack([rng.uniform(0.1, 2.0, 50), rng.uniform(-0.5, 0.5, 50)], 1)
    ground = pose[:2] + local[:, :1] * np.array([math.cos(pose[2]), math.sin(pose[2])]) \
        + local[:, 1:] * np.array([-math.sin(pose[2]), math.cos(pose[2])])
    pts = np.column_stack([ground, np.zeros(50)])
    q = (k @ (r_wc @ (pts - centre).T)).T
    uv = q[:, :2] / q[:, 2:]
    to_world = np.linalg.inv(track.world_to_pixel_matrix(g)) @ np.asarray(
        camera.homography(CAM, pose, g, xp=np))
    back = np.array([_to_ground(to_world, p)[0] for p in uv])
    np.testing.assert_allclose(back, ground, atol=1e-10)
    # the JAX homography is the NumPy one
    np.testing.assert_allclose(np.asarray(camera.homography(CAM, jnp.asarray(pose), g.meta)),
                               np.asarray(camera.homography(CAM, pose, g, xp=np)), rtol=1e-12)


def _poses(trk):
    f = jax.jit(lambda s, o: track.pose_at(trk, s, o))
    poses = [np.asarray(f(s, o)) for s, o in ((1.0, 0.0), (4.2, 0.1), (8.0, -0.15), (11.3, 0.0))]
    poses.append(np.array([-1.5, 7.5, 2.3]))  # near the texture's corner: border fill
    poses.append(np.array([3.0, 3.0, 0.4]) + np.array([0.0, 0.0, 0.0]))
    return np.array(poses)


def test_render_equals_opencv_warp(world, render32):
    trk, g, _ = world
    poses = _poses(trk)
    imgs = render32(poses)
    below = slice(int(math.ceil(CAM.horizon_row)) + 3, None)
    for pose, img in zip(poses, imgs):
        ref = camera.render_cv(CAM, g, pose)
        assert img.shape == (128, 128)
        err = np.abs(img - ref)
        assert err[below].mean() < 1.0, err[below].mean()
        assert np.all(img[: int(CAM.horizon_row) - 1] == CAM.sky)
        assert np.all(ref[: int(CAM.horizon_row) - 1] == CAM.sky)
    # the test can fail: a pose 2 cm off gives a visibly different image
    ref = camera.render_cv(CAM, g, poses[0] + np.array([0.02, 0.0, 0.0]))
    assert np.abs(imgs[0] - ref)[below].mean() > 1.0


def test_render_supersampled_equals_opencv(world):
    trk, g, img = world
    cam = camera.CameraConfig(supersample=2, size=32)
    pose = _poses(trk)[1]
    with jax.enable_x64(False):
        out = np.asarray(jax.jit(lambda p: camera.render(cam, img, g.meta, p))(
            jnp.asarray(pose, jnp.float32)), float)
    ref = camera.render_cv(cam, g, pose)
    below = slice(int(math.ceil(cam.horizon_row)) + 2, None)
    assert np.abs(out - ref)[below].mean() < 1.0
    # supersampling is the block mean of the twice-as-large rendering
    big = camera.render_cv(camera.CameraConfig(size=64), g, pose)
    np.testing.assert_allclose(ref, big.reshape(32, 2, 32, 2).mean((1, 3)), atol=1e-9)


def test_render_vmap_equals_loop(world, render32):
    trk, g, img = world
    poses = _poses(trk)
    batch = render32(poses)
    with jax.enable_x64(False):
        single = jax.jit(lambda p: camera.render(CAM, img, g.meta, p))
        for pose, b in zip(poses[::2], batch[::2]):
            np.testing.assert_allclose(np.asarray(single(jnp.asarray(pose, jnp.float32))), b,
                                       atol=1e-3)
        # a CarState-like tuple pose renders the same as the array
        tup = tuple(jnp.float32(v) for v in poses[0])
        np.testing.assert_allclose(np.asarray(single(tup)), batch[0], atol=1e-3)


def test_straight_view_is_a_third_sky_and_half_road(world):
    trk, g, _ = world
    road = track.Ground(np.where(g.image < 90, 255, 0).astype(np.uint8), g.px_per_m,
                        g.origin, 0.0)
    cam = camera.CameraConfig(sky=0.0)
    pose = np.asarray(jax.jit(lambda s: track.pose_at(trk, s))(1.0))  # first straight
    frac_road = camera.render_cv(cam, road, pose).mean() / 255
    assert 0.4 < frac_road < 0.6, frac_road
    frac_sky = (CAM.horizon_row + 0.5) / CAM.size
    assert 0.28 < frac_sky < 0.38
    # the road is centred: as much road in the left half as in the right
    img = camera.render_cv(cam, road, pose) / 255
    assert abs(img[:, :64].mean() - img[:, 64:].mean()) < 0.02


JITTER = camera.View(*(np.float32(v) for v in (0.015, -1.5, 1.1, -10.0, 0.85)))


def test_lighting_is_the_formula():
    x = np.array([0.0, 1.0, 30.0, 128.0, 200.0, 255.0])
    for gain, offset, gamma in ((1.0, 0.0, 1.0), (1.3, -12.0, 0.7), (0.8, 25.0, 1.6)):
        v = camera.View(0.0, 0.0, gain, offset, gamma)
        want = np.clip(gain * 255.0 * (x / 255.0) ** gamma + offset, 0, 255)
        np.testing.assert_allclose(camera.lighting(v, x, xp=np), want, rtol=1e-12, atol=1e-12)
        with jax.enable_x64(False):
            got = np.asarray(jax.jit(camera.lighting)(camera.View(*map(jnp.float32, v)),
                                                      jnp.asarray(x, jnp.float32)))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)
    # neutral: every grey level unchanged exactly
    g = jnp.arange(256, dtype=jnp.float32)
    assert np.array_equal(np.asarray(camera.lighting(camera.neutral_view(jnp.float32), g)),
                          np.asarray(g))


def test_neutral_view_renders_as_without_view(world, render32):
    trk, g, img = world
    poses = _poses(trk)[:3]
    with jax.enable_x64(False):
        f = jax.jit(jax.vmap(lambda p: camera.render(CAM, img, g.meta, p,
                                                     camera.neutral_view(jnp.float32))))
        out = np.asarray(f(jnp.asarray(poses, jnp.float32)), float)
    np.testing.assert_array_equal(out, render32(poses))
    np.testing.assert_array_equal(camera.render_cv(CAM, g, poses[0], camera.neutral_view()),
                                  camera.render_cv(CAM, g, poses[0]))


def test_jittered_view_equals_opencv_of_the_moved_camera(world):
    trk, g, img = world
    pose = _poses(trk)[1]
    with jax.enable_x64(False):
        f = jax.jit(lambda p, v: camera.render(CAM, img, g.meta, p, v))
        out = np.asarray(f(jnp.asarray(pose, jnp.float32), JITTER), float)
        plain = np.asarray(f(jnp.asarray(pose, jnp.float32), camera.neutral_view(jnp.float32)))
    ref = camera.render_cv(CAM, g, pose, JITTER)
    moved = dataclasses.replace(CAM, height=CAM.height + 0.015, pitch_deg=CAM.pitch_deg - 1.5)
    below = slice(int(math.ceil(moved.horizon_row)) + 3, None)
    assert np.abs(out - ref)[below].mean() < 1.0
    # the reference: the moved camera's plain rendering under the lighting formula
    raw = camera.render_cv(moved, g, pose)
    np.testing.assert_allclose(ref, np.clip(1.1 * 255 * (raw / 255) ** 0.85 - 10.0, 0, 255),
                               atol=1e-9)
    # pitched up by 1.5 degrees the horizon moves down: rows between the two are sky now
    assert moved.horizon_row > CAM.horizon_row + 1.5
    rows = slice(int(math.ceil(CAM.horizon_row)) + 1, int(moved.horizon_row))
    sky = np.clip(1.1 * 255 * (CAM.sky / 255) ** 0.85 - 10.0, 0, 255)
    assert np.all(plain[rows] != CAM.sky)
    np.testing.assert_allclose(out[rows], sky, rtol=1e-5)
    assert np.abs(out - plain)[below].mean() > 5.0
