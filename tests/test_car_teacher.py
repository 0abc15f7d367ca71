"""Car (kinematic bicycle) against closed forms; the teacher drives every layout."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.worlds.drive import car, teacher, track

CFG = car.CarConfig()
TCFG = teacher.TeacherConfig()


@pytest.mark.parametrize("kw, field", [
    (dict(wheelbase=0.0), "wheelbase"), (dict(speed=-0.6), "speed"),
    (dict(max_steer_deg=95.0), "max_steer_deg"), (dict(dt=0.0), "dt"),
])
def test_bad_car_config_raises_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=f"CarConfig.{field}"):
        car.CarConfig(**kw)


@pytest.mark.parametrize("kw, field", [
    (dict(lookahead=0.0), "lookahead"), (dict(lag_s=-0.1), "lag_s"),
    (dict(noise_std=-1.0), "noise_std"), (dict(noise_tau_s=0.0), "noise_tau_s"),
])
def test_bad_teacher_config_raises_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=f"TeacherConfig.{field}"):
        teacher.TeacherConfig(**kw)


def test_turning_radius_fits_the_corners():
    # drive-design.md: at 30 degrees 0.43 m < the 0.5 m corner radius; at 25 degrees 0.54 m
    assert CFG.min_turn_radius == pytest.approx(0.25 / math.tan(math.radians(30)))
    assert 0.43 <= CFG.min_turn_radius < 0.5 == track.layouts["chapter"].tile_size / 2
    assert car.CarConfig(max_steer_deg=25.0).min_turn_radius == pytest.approx(0.536, abs=1e-3)
    assert (TCFG.wheelbase, TCFG.max_steer_deg, TCFG.dt) == (CFG.wheelbase, CFG.max_steer_deg,
                                                            CFG.dt)
    fast = car.CarConfig(dt=0.1, max_steer_deg=25.0)
    t = teacher.TeacherConfig.for_car(fast, lag_s=0.2)
    assert (t.dt, t.max_steer_deg, t.lag_frames) == (0.1, 25.0, 2)


@pytest.fixture(scope="module")
def step_jit():
    return jax.jit(car.step, static_argnums=0)


@pytest.mark.parametrize("steer", [1.0, -0.6, 0.3])
def test_constant_steering_follows_the_closed_form_circle(steer, step_jit):
    x0, y0, yaw0 = 0.7, -1.2, 0.4
    n = 90
    st = car.init(x0, y0, yaw0)
    run = jax.jit(lambda s: jax.lax.scan(lambda c, _: (car.step(CFG, c, steer), car.pose(c)),
                                         s, None, length=n))
    final, _ = run(st)
    delta = steer * math.radians(CFG.max_steer_deg)
    r = CFG.wheelbase / math.tan(delta)  # signed: + left
    cx, cy = x0 - r * math.sin(yaw0), y0 + r * math.cos(yaw0)
    th = yaw0 + CFG.speed * n * CFG.dt / r
    np.testing.assert_allclose([float(final.x), float(final.y)],
                               [cx + r * math.sin(th), cy - r * math.cos(th)], atol=1e-12)
    wrapped = math.atan2(math.sin(th), math.cos(th))
    assert float(final.yaw) == pytest.approx(wrapped, abs=1e-12)
    # every intermediate pose lies on the circle too
    _, poses = run(st)
    rad = np.hypot(np.asarray(poses[:, 0]) - cx, np.asarray(poses[:, 1]) - cy)
    np.testing.assert_allclose(rad, abs(r), atol=1e-12)
    # -1 is full right: the heading decreases
    one = step_jit(CFG, st, -1.0)
    assert float(one.yaw) < yaw0


def test_straight_and_clipping(step_jit):
    st = car.init(1.0, 2.0, -0.3)
    s0 = step_jit(CFG, st, 0.0)
    d = CFG.speed * CFG.dt
    np.testing.assert_allclose([float(s0.x), float(s0.y), float(s0.yaw)],
                               [1.0 + d * math.cos(-0.3), 2.0 + d * math.sin(-0.3), -0.3],
                               atol=1e-15)
    a, b = step_jit(CFG, st, 2.5), step_jit(CFG, st, 1.0)
    assert np.allclose(car.pose(a), car.pose(b), atol=0)
    # a tiny curvature is continuous with the straight line (no branch at kappa = 0)
    c = step_jit(CFG, st, 1e-9)
    assert np.allclose(car.pose(c), car.pose(s0), atol=1e-10)


def test_car_vmap_equals_loop_and_jit_equals_eager(step_jit):
    rng = np.random.default_rng(0)
    poses = rng.uniform(-2, 2, (5, 3))
    steers = rng.uniform(-1, 1, 5)
    batch = jax.jit(jax.vmap(lambda p, u: car.pose(car.step(CFG, car.from_pose(p), u))))(
        poses, steers)
    for p, u, b in zip(poses, steers, np.asarray(batch)):
        np.testing.assert_allclose(np.asarray(car.pose(step_jit(CFG, car.from_pose(p), u))), b,
                                   atol=1e-12)
    eager = car.pose(car.step(CFG, car.from_pose(poses[0]), steers[0]))
    np.testing.assert_allclose(np.asarray(eager), np.asarray(batch[0]), atol=1e-12)


@pytest.fixture(scope="module")
def small_track():
    return track.build(track.layouts["small"])


def test_pursuit_points_back_to_the_centreline(small_track):
    f = jax.jit(lambda p: teacher.pursuit(TCFG, small_track, car.from_pose(p)))
    # first straight heads west along y = 0.5; left of travel is south (smaller y)
    on = float(f(jnp.array([2.0, 0.5, math.pi])))
    left = float(f(jnp.array([2.0, 0.4, math.pi])))
    right = float(f(jnp.array([2.0, 0.6, math.pi])))
    assert left < on < right  # offset left -> steer right (negative)
    # on the corner's arc, heading along it: pure pursuit of a circle gives its curvature
    s_mid = 1.0 + 0.25 * math.pi / 2  # middle of the first corner (right, radius 0.5)
    # goal 0.5 m of arc ahead on the same circle: alpha = theta / 2, chord 2 r sin(theta / 2)
    st = track.pose_at(small_track, s_mid - 0.25)
    cmd = float(f(st))
    want = -math.atan(TCFG.wheelbase / 0.5) / math.radians(TCFG.max_steer_deg)
    assert cmd == pytest.approx(want, abs=1e-3)


def test_teacher_lag_and_noise_statistics(small_track):
    cfg = teacher.TeacherConfig(lag_s=0.1, noise_std=0.0)
    assert cfg.lag_frames == 3
    rng = np.random.default_rng(2)
    poses = np.column_stack([rng.uniform(1.0, 2.0, 12), rng.uniform(0.3, 0.7, 12),
                             np.full(12, math.pi)])

    def run(cfg, poses, key):
        def body(ts, xs):
            p, k = xs
            ts, u = teacher.step(cfg, ts, small_track, car.from_pose(p), k)
            return ts, (u, teacher.pursuit(cfg, small_track, car.from_pose(p)))
        return jax.lax.scan(body, teacher.init(cfg), (poses, jax.random.split(key, len(poses))))

    _, (u, cmd) = jax.jit(lambda p: run(cfg, p, jax.random.PRNGKey(0)))(poses)
    u, cmd = np.asarray(u), np.asarray(cmd)
    np.testing.assert_allclose(u[3:], cmd[:-3], atol=1e-12)  # executed = decided 3 frames ago
    assert np.all(u[:3] == 0)
    # noise: stationary std noise_std, lag-1 correlation exp(-dt / tau)
    ncfg = teacher.TeacherConfig(lag_s=0.0, noise_std=0.05, noise_tau_s=0.2)
    still = np.tile(np.array([[1.5, 0.5, math.pi]]), (300, 1))
    keys = jax.random.split(jax.random.PRNGKey(1), 400)
    _, (un, base) = jax.jit(jax.vmap(lambda k: run(ncfg, still, k)))(keys)
    noise = np.asarray(un - base)[:, 100:]
    assert noise.std() == pytest.approx(0.05, rel=0.06)
    a = math.exp(-ncfg.dt / ncfg.noise_tau_s)
    rho = np.mean(noise[:, 1:] * noise[:, :-1]) / noise.var()
    assert rho == pytest.approx(a, abs=0.03)


def test_teacher_noise_std_traced_per_world(small_track):
    """A traced noise_std (one per world under vmap) scales the same draws as the config's."""
    cfg = teacher.TeacherConfig(lag_s=0.0, noise_std=0.05, noise_tau_s=0.2)
    c = car.from_pose(jnp.array([1.5, 0.5, math.pi]))
    keys = jax.random.split(jax.random.PRNGKey(4), 50)

    def noise(std):
        def body(ts, k):
            ts, u = teacher.step(cfg, ts, small_track, c, k, noise_std=std)
            return ts, ts.noise
        return jax.lax.scan(body, teacher.init(cfg), keys)[1]

    stds = jnp.array([0.0, 0.05, 0.1])
    got = np.asarray(jax.jit(jax.vmap(noise))(stds))
    np.testing.assert_array_equal(got[0], 0.0)
    np.testing.assert_allclose(got[2], 2 * got[1], rtol=1e-12)
    ref = np.asarray(jax.jit(lambda: noise(None))())  # None: cfg.noise_std
    np.testing.assert_allclose(got[1], ref, rtol=1e-12)


def test_teacher_vmap_equals_loop(small_track):
    poses = jnp.array([[2.0, 0.45, math.pi], [1.0, 0.6, 3.0], [0.5, 1.2, 1.5]])
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    one = jax.jit(lambda p, k: teacher.step(TCFG, teacher.init(TCFG), small_track,
                                            car.from_pose(p), k))
    (tsb, ub) = jax.jit(jax.vmap(lambda p, k: teacher.step(
        TCFG, teacher.init(TCFG), small_track, car.from_pose(p), k)))(poses, keys)
    for i in range(3):
        ts, u = one(poses[i], keys[i])
        assert float(u) == pytest.approx(float(ub[i]), abs=1e-12)
        np.testing.assert_allclose(np.asarray(ts.buffer), np.asarray(tsb.buffer[i]), atol=1e-12)


def _all_tracks():
    names = sorted(track.layouts)
    lays = [track.layouts[n] for n in names] + [track.layouts[n].reversed() for n in names]
    tags = [f"{n}/cw" for n in names] + [f"{n}/ccw" for n in names]
    return tags, [track.build(lay) for lay in lays]


def test_teacher_alone_completes_laps_on_every_layout_both_ways():
    """Teacher + car.step in a lax.scan, vmapped over (layout x direction) and seeds."""
    with jax.enable_x64(False):  # the float32 the experiment runs in
        tags, trks = _all_tracks()
        stack = jax.tree.map(lambda *a: jnp.stack(a), *trks)
    lengths = np.array([float(t.length) for t in trks])
    frames = int(1.05 * lengths.max() / (CFG.speed * CFG.dt))

    def drive(trk, key):
        st = car.from_pose(track.pose_at(trk, 0.0))

        def body(c, k):
            st, ts = c
            ts, u = teacher.step(TCFG, ts, trk, st, k)
            st = car.step(CFG, st, u)
            cte, s, _ = track.locate(trk, jnp.stack([st.x, st.y]))
            return (st, ts), (cte, s)

        return jax.lax.scan(body, (st, teacher.init(TCFG)), jax.random.split(key, frames))[1]

    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    with jax.enable_x64(False):
        cte, s = jax.jit(jax.vmap(jax.vmap(drive, (None, 0)), (0, None)))(stack, keys)
    cte, s = np.asarray(cte, float), np.asarray(s, float)
    for i, tag in enumerate(tags):
        L = lengths[i]
        ds = np.diff(s[i], axis=-1)
        ds = np.where(ds < -L / 2, ds + L, ds)
        laps = ds.sum(-1) / L
        worst = np.abs(cte[i]).max()
        assert np.all(laps >= 1.0), (tag, laps)
        assert worst < 0.15, (tag, worst)
        assert np.all(ds > 0), tag  # never turns back
