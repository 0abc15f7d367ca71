"""The chapter's claims as rates over seeds (metrics.claims), their table, and the figure
of the per-seed distributions, on hand-made metric rows."""

import math

import numpy as np
import pytest

from jlearn.protocols.drive import DriveConfig, Phase
from jlearn.report.drive import metrics, plots


def _row(phase, seed, **kw):
    base = dict(phase=phase, seed=seed, demo_s=0.0, demo_corners=0, demo_laps=0.0, auto_s=60.0,
                laps=2.0, interventions=0, interventions_per_lap=0.0, autonomy_pct=100.0,
                clean_laps=2, corr_pct=0.0, ct_mean_lw=0.05, ct_rms_lw=0.06, ct_max_lw=0.2,
                steer_rms=0.1, n_rfs=10)
    base.update(kw)
    return base


def _rows():
    """Four seeds: seed 0 meets every claim; seed 1 needs 1.6 laps clockwise; seed 2 is
    released counter-clockwise after 0.8 lap but has no clean lap; seed 3 needs
    interventions on the changed markers and road. Seeds 0 and 2 cut the changed road
    (max |ct| above the recheck's)."""
    rows = []
    for s in range(4):
        rows.append(_row("cw", s, demo_laps=1.6 if s == 1 else 1.45))
        rows.append(_row("ccw", s, demo_laps=0.8 if s == 2 else 0.6,
                         clean_laps=0 if s == 2 else 3))
        rows.append(_row("markers", s, interventions=2 if s == 3 else 0,
                         interventions_per_lap=1.0 if s == 3 else 0.0))
        rows.append(_row("road", s, interventions=1 if s == 3 else 0,
                         interventions_per_lap=0.5 if s == 3 else 0.0,
                         ct_max_lw=0.3 if s in (0, 2) else 0.1))
        rows.append(_row("recheck_cw", s, ct_max_lw=0.2))
    return rows


def test_claim_rates_hand_computed():
    got = {c["key"]: c for c in metrics.claims(_rows(), n_boot=2000)}
    assert list(got) == ["cw", "ccw", "markers", "road", "road_cut"]
    want = {"cw": 0.75, "ccw": 0.75, "markers": 0.75, "road": 0.75, "road_cut": 0.5}
    for k, r in want.items():
        c = got[k]
        assert c["n"] == 4 and c["rate"] == pytest.approx(r), k
        assert 0.0 <= c["rate_lo"] <= c["rate"] <= c["rate_hi"] <= 1.0, k
    assert got["cw"]["value_mean"] == pytest.approx((1.45 * 3 + 1.6) / 4)
    assert got["road_cut"]["value_mean"] == pytest.approx(0.0, abs=1e-12)  # +0.1, -0.1 each twice
    assert got["markers"]["value_mean"] == pytest.approx(0.25)
    # the sentences are the chapter's
    assert "1.5 laps of demonstration" in got["cw"]["sentence"]
    assert "three quarters of one lap" in got["ccw"]["sentence"]


def test_claim_ci_matches_a_numpy_bootstrap():
    """The rate's CI against a plain NumPy percentile bootstrap over seeds (20 seeds)."""
    rows = [_row("markers", s, interventions=int(s % 3 == 0)) for s in range(20)]
    (c,) = metrics.claims(rows, n_boot=20000)
    ok = np.array([s % 3 != 0 for s in range(20)], float)
    rng = np.random.default_rng(1)
    means = ok[rng.integers(0, 20, (20000, 20))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    assert c["rate"] == pytest.approx(ok.mean())
    assert c["rate_lo"] == pytest.approx(lo, abs=0.051) and c["rate_hi"] == pytest.approx(hi,
                                                                                          abs=0.051)


def test_claims_of_one_seed_or_equal_seeds():
    (one,) = metrics.claims([_row("markers", 0)])
    assert one["rate"] == 1.0 and math.isnan(one["rate_lo"]) and math.isnan(one["rate_hi"])
    (same,) = metrics.claims([_row("markers", s) for s in range(5)])
    assert (same["rate_lo"], same["rate_hi"]) == (1.0, 1.0)
    assert metrics.claims([_row("other", 0)]) == []
    # never released: no demonstration laps to average, the claim fails
    (cw,) = metrics.claims([_row("cw", 0, auto_s=0.0, demo_laps=0.0, clean_laps=0)])
    assert cw["rate"] == 0.0 and math.isnan(cw["value_mean"])


def test_claims_table_and_distribution_figure(tmp_path):
    claims = metrics.claims(_rows(), n_boot=1000)
    md = metrics.claims_markdown(claims)
    lines = md.strip().splitlines()
    assert len(lines) == 2 + len(claims)
    assert lines[2].startswith('| "For the indoor track, 1.5 laps') and "| 4 | 0.75 |" in lines[2]
    cfg = DriveConfig(layout="small", phases=(
        Phase("cw", 1.0, demo_corners=6), Phase("ccw", 1.0, direction="ccw", demo_corners=3),
        Phase("markers", 1.0, learn=False, markers="b"),
        Phase("road", 1.0, learn=False, layout="notch"), Phase("recheck_cw", 1.0, learn=False)))
    path = plots.distributions(cfg, _rows(), str(tmp_path / "d.png"))
    assert (tmp_path / "d.png").stat().st_size > 5000 and path.endswith("d.png")


# --------------------------------------------------------------------------
# A run you can watch


def _modes():
    """Two phases of 200 frames: demonstrated until frame 50, then autonomous with a
    correction over frames 120-150; the second autonomous from the start, one correction
    at frame 30."""
    m0 = np.full(200, 1, np.int32)
    m0[:50] = 0
    m0[120:150] = 2
    m1 = np.ones(200, np.int32)
    m1[30:60] = 2
    return m0, m1


def test_events_are_the_release_and_each_intervention():
    m0, m1 = _modes()
    recs = {"cw": {"mode": m0[None], "released": (np.arange(200) >= 50)[None]},
            "markers": {"mode": m1[None], "released": np.ones((1, 200), bool)}}
    assert plots.events(recs) == [("cw", 50, "release"), ("cw", 120, "intervention"),
                                  ("markers", 30, "intervention")]


def test_animation_of_a_seed_is_a_small_gif(tmp_path):
    """A GIF of one seed of a drawn world: one frame per shown step (before_s to after_s
    around each event, every stride-th), the camera rendered from the poses; under 1 MB."""
    from PIL import Image

    from jlearn.protocols import drive as scenario
    from jlearn.report import drive as drive_report
    from jlearn.worlds.drive import camera, track, worlds

    import jax.numpy as jnp

    ranges = worlds.WorldRanges(world="random", max_grid=3, tiles=(8, 9), corners=(4, 6),
                                straight_tiles=(0, 1), lane_width=(0.45, 0.5), px_per_m=40.0,
                                margin=1.0)
    cfg = DriveConfig(layout="small", px_per_m=40.0, world=ranges,
                      camera=camera.CameraConfig(size=64),
                      phases=(Phase("cw", 1.0, demo_corners=1),
                              Phase("markers", 1.0, learn=False, markers="b")))
    ws = drive_report.seed_worlds(cfg, 3)
    recs = {}
    for (name, (w, g)), m in zip(ws.items(), _modes()):
        s = np.linspace(0, 0.5 * float(w.trk.length), 200)
        poses = np.stack([np.asarray(track.pose_at(w.trk, jnp.asarray(v, jnp.float32)))
                          for v in s[::10]])
        pose = np.stack([np.interp(np.arange(200), np.arange(0, 200, 10), poses[:, k])
                         for k in range(3)], axis=1)
        recs[name] = {"x": pose[None, :, 0], "y": pose[None, :, 1], "yaw": pose[None, :, 2],
                      "mode": m[None], "released": (np.cumsum(m == 1) > 0)[None]}
    path, n = plots.animation(cfg, recs, ws, str(tmp_path / "s.gif"), label="seed 3")
    # 3 events, 1 s before and 2 s after each at 30 Hz, every 6th frame
    assert n == len(range(20, 111, 6)) + len(range(90, 181, 6)) + len(range(0, 91, 6))
    im = Image.open(path)
    assert im.n_frames == n and 0 < (tmp_path / "s.gif").stat().st_size < 1_000_000
    assert scenario.phase_spec(cfg, cfg.phases[1], 3).markers != \
        scenario.phase_spec(cfg, cfg.phases[0], 3).markers


# --------------------------------------------------------------------------
# World features and failure


def test_logistic_fit_matches_a_direct_minimisation():
    from scipy.optimize import minimize

    rng = np.random.default_rng(4)
    X = rng.normal(size=(80, 2))
    y = (rng.random(80) < 1 / (1 + np.exp(-(0.3 + 1.5 * X[:, 0] - 0.8 * X[:, 1])))).astype(float)
    b, se = metrics.logistic_fit(X, y, ridge=0.01)
    A = np.column_stack([np.ones(80), X])

    def nll(v):
        z = A @ v
        return np.sum(np.logaddexp(0, z) - y * z) + 0.005 * np.sum(v[1:] ** 2)

    ref = minimize(nll, np.zeros(3), method="BFGS", options={"gtol": 1e-10}).x
    np.testing.assert_allclose(b, ref, atol=1e-5)
    assert np.all(se > 0) and b[1] > 0 > b[2]


def test_failure_factors_stratify_by_corners():
    """Seeds 0-5: the 6-corner worlds (seeds 3-5) fail the cw claim, the 4-corner ones pass."""
    rows, facts = [], []
    for s in range(6):
        rows.append(_row("cw", s, demo_laps=1.45, clean_laps=0 if s >= 3 else 2))
        facts.append(dict(seed=s, corners=6 if s >= 3 else 4, tiles=12, lane_width=0.4 + 0.03 * s,
                          teacher_noise_std=0.05, gain=1.0, gamma=1.0, offset=0.0, d_height=0.0,
                          d_pitch_deg=0.0, ground="grass", road="dark",
                          markers="disc" if s % 2 else "none"))
    f = metrics.failure_factors(rows, facts, "cw")
    assert f["n"] == 6 and f["failures"] == 3
    by = {(r["feature"], r["value"]): r for r in f["strata"]}
    assert by[("corners", "4")]["rate"] == 0.0 and by[("corners", "6")]["rate"] == 1.0
    assert by[("markers", "disc")]["seeds"] == 3
    lo, hi = by[("corners", "6")]["lo"], by[("corners", "6")]["hi"]
    assert 0.4 < lo < 0.5 and hi == pytest.approx(1.0)  # Wilson interval of 3 of 3
    fit = {r["feature"]: r for r in f["fit"]}
    assert fit["corners"]["coef"] > 0 and "gamma" not in fit  # constant features are left out
    assert "| corners | 6 | 3 | 3 | 1.00 |" in metrics.factors_markdown(f)
