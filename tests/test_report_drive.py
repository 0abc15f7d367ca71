"""The chapter's claims as rates over seeds (metrics.claims), their table, and the figure
of the per-seed distributions, on hand-made metric rows."""

import math

import numpy as np
import pytest

from jlearn.drive import metrics, plots
from jlearn.drive.scenario import DriveConfig, Phase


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
