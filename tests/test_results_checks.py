"""jlearn.results: a results file whose numbers were changed is not a finished job.

A consistent reaching file passes; each change (a float `moves` with a NaN, NaN targets, an
error beside `reached` that the protocol cannot give, broken update counts, a deleted or
edited config.yaml) is named, and resume reruns the job instead of skipping it.
"""

import os

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from jlearn import app, results
from jlearn.report import pose

S, R, T, MAX_MOVES, TOL = 2, 3, 8, 20, 0.15
SIGMAS = [0.005, 0.03]
EXPECT = {"S": S, "R": R, "T": T, "max_moves": MAX_MOVES, "tol": TOL, "sigmas": SIGMAS}


def reach_arrays(seed=0):
    """A reaching job's arrays as the protocol makes them."""
    rng = np.random.default_rng(seed)
    true_error = rng.uniform(0, 2 * TOL, (S, R, T))
    error = np.abs(true_error + 0.005 * rng.normal(size=(S, R, T)))
    reached = error <= TOL
    moves = np.where(reached, rng.integers(1, MAX_MOVES, (S, R, T)), MAX_MOVES).astype(np.int32)
    return dict(moves=moves, error=error, true_error=true_error, reached=reached,
                n_updates=(15 + np.cumsum(moves, axis=-1)).astype(np.int32),
                n_rfs=np.full((S, R, T), 7, np.int32),
                targets=np.broadcast_to(rng.normal(size=(1, R, T, 2)), (S, R, T, 2)).copy(),
                cluster=np.broadcast_to(np.arange(T) % 4, (S, R, T)).astype(np.int32),
                n_overflow=np.zeros((S, R), np.int32))


def _with(a, **changes):
    b = {k: v.copy() for k, v in a.items()}
    for k, f in changes.items():
        b[k] = f(b[k])
    return b


def _nan_moves(m):
    m = m.astype(float)
    m[0, 0, 0] = np.nan
    return m


def _set(idx, v):
    def f(x):
        x[idx] = v
        return x
    return f


def _unreached_short(a):
    """error 1e30 and reached False on a target that ended before max_moves."""
    i = tuple(np.argwhere(a["reached"])[0])
    return _with(a, error=_set(i, 1e30), reached=_set(i, False))


def _far(a):
    """error 1e30 on a target not reached (it took max_moves): beyond any noise."""
    i = tuple(np.argwhere(~a["reached"])[0])
    return _with(a, error=_set(i, 1e30))


CASES = {
    "moves float with a NaN": (lambda a: _with(a, moves=_nan_moves),
                               "moves has dtype float64, not an integer"),
    "NaN targets": (lambda a: _with(a, targets=_set((1, 2, 3, 0), np.nan)),
                    "targets has non-finite values"),
    "error 1e30 beside reached=False": (_unreached_short, "targets not reached ended before "
                                        "max_moves=20"),
    "error 1e30 at max_moves": (_far, "error and true_error differ by more than the noise"),
    "reached as integers": (lambda a: _with(a, reached=lambda r: r.astype(np.int8)),
                            "reached has dtype int8, not bool"),
    "a target without a movement": (lambda a: _with(a, moves=_set((0, 0, 0), 0),
                                                    reached=_set((0, 0, 0), True),
                                                    error=_set((0, 0, 0), 0.0)),
                                    "targets without a movement"),
    "n_updates edited": (lambda a: _with(a, n_updates=_set((1, 1, 4), 3)),
                         "n_updates is not the initial set plus the movements so far"),
    "cluster of one run": (lambda a: _with(a, cluster=_set((0, 2, 1), 3)),
                           "cluster differs between runs"),
    "targets of one noise level": (lambda a: _with(a, targets=_set((1, 0, 0, 0), 9.0)),
                                   "targets differs between noise levels"),
}


def test_a_consistent_file_passes():
    assert results.check_reach(reach_arrays(), EXPECT) == []
    lm = _with(reach_arrays(1), n_updates=lambda u: np.zeros_like(u))  # lm learns nothing
    assert results.check_reach(lm, EXPECT) == []


@pytest.mark.parametrize("case", sorted(CASES))
def test_each_change_is_named(case, tmp_path):
    change, message = CASES[case]
    a = change(reach_arrays())
    assert any(message in p for p in results.check_reach(a, EXPECT)), \
        results.check_reach(a, EXPECT)
    p = str(tmp_path / results.RESULTS_FILE)
    results.save(p, a, {"experiment": "reach", "sigmas": SIGMAS, "run_ids": list(range(R)),
                        "n_targets": T, "max_moves": MAX_MOVES, "tol": TOL})
    with pytest.raises(results.ResultsError, match=f"{p}: .*{message}"):
        results.validate(p)


def test_pose_fields_drawn_from_the_run_key_agree_over_noise_levels():
    rng = np.random.default_rng(0)
    shape = (2, 2, 4)
    moves = rng.integers(1, 30, shape).astype(np.int32)
    same = lambda *s: np.broadcast_to(rng.random((1,) + s[1:]), s).copy()  # noqa: E731
    a = {"moves": moves, "probes": moves // 2, "pos_error": np.zeros(shape),
         "ang_error": np.zeros(shape), "true_pos_error": np.zeros(shape),
         "true_ang_error": np.zeros(shape), "reached": np.ones(shape, bool),
         "n_updates": np.cumsum(moves, -1), "n_rfs": np.ones(shape, np.int32),
         "cluster": np.broadcast_to(np.arange(4) % 2, shape).astype(np.int32),
         "oracle_iters": np.full(shape, 7, np.int32), "oracle_reached": np.ones(shape, bool),
         "oracle_pos_error": same(*shape) * 1e-3, "oracle_ang_error": same(*shape) * 1e-3,
         "q_final": rng.normal(size=shape + (7,)), "targets": same(*shape, 6),
         "q_targets": same(*shape, 7), "n_overflow": np.zeros(shape[:2], np.int32)}
    expect = {"S": 2, "R": 2, "T": 4, "n": 7, "max_moves": 30, "tol": 0.025,
              "tol_angle": 0.05, "oracle_iterations": 100}
    assert pose.check(a, expect) == []
    b = dict(a, oracle_pos_error=a["oracle_pos_error"].copy())
    b["oracle_pos_error"][1, 0, 0] += 1e-4
    assert pose.check(b, expect) == ["oracle_pos_error differs between noise levels (drawn "
                                     "from the run key alone)"]
    c = dict(a, probes=a["probes"].astype(float))
    assert pose.check(c, expect) == ["probes has dtype float64, not an integer"]


@pytest.fixture
def job(tmp_path):
    """A finished reaching job's folder as the app writes it: (cfg, sig, expect, path)."""
    with initialize_config_dir(config_dir=app.CONFIG_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["noise.levels=[0.005,0.03]",
                                           "noise.labels=[low,high]", "experiment.runs=3"])
    sig = app.signature(cfg)
    a = reach_arrays()
    path = str(tmp_path / results.RESULTS_FILE)
    results.save(path, a, {"experiment": "reach", "signature": sig, "sigmas": SIGMAS,
                           "run_ids": list(range(R)), "n_targets": T, "max_moves": MAX_MOVES,
                           "tol": TOL})
    results.save_text(str(tmp_path / results.CONFIG_FILE), OmegaConf.to_yaml(cfg, resolve=True))
    return cfg, sig, path


def test_resume_reruns_a_job_without_its_config_file(job, capsys):
    cfg, sig, path = job
    assert app.finished(path, sig, EXPECT, "naive")
    cfile = os.path.join(os.path.dirname(path), results.CONFIG_FILE)
    text = open(cfile).read()
    os.remove(cfile)
    assert not app.finished(path, sig, EXPECT, "naive")
    assert f"naive: redoing the job: {cfile} is missing" in capsys.readouterr().out
    results.save_text(cfile, text.replace("tol: 0.15", "tol: 0.5"))
    assert not app.finished(path, sig, EXPECT, "naive")
    assert f"{cfile} differs from the job's config in ['experiment']" in capsys.readouterr().out
    results.save_text(cfile, text)
    assert app.finished(path, sig, EXPECT, "naive")


def test_resume_reruns_a_job_whose_numbers_were_changed(job, capsys):
    cfg, sig, path = job
    arrays, meta = results.load(path)
    results.save(path, _unreached_short(arrays), meta)
    assert not app.finished(path, sig, EXPECT, "naive")
    assert "redoing the job" in capsys.readouterr().out


def drive_frames(n=12):
    """One phase's frames as the scenario makes them: the teacher drives the first half,
    the learner the rest."""
    rng = np.random.default_rng(0)
    mode = np.where(np.arange(n) < n // 2, 0, 1).astype(np.int32)[None]
    u_t, u_p = rng.uniform(-1, 1, (1, n)), rng.uniform(-1, 1, (1, n))
    conf = np.where(mode == 1, 0.1, 1e20).astype(np.float32)
    f = lambda v: np.asarray(v, np.float32)  # noqa: E731
    return {"x": f(rng.random((1, n))), "y": f(rng.random((1, n))), "yaw": f(np.zeros((1, n))),
            "cross_track": f(np.zeros((1, n))), "progress": f(np.linspace(0, 1, n)[None]),
            "corners": np.zeros((1, n), np.int32), "mode": mode, "released": mode == 1,
            "ready": mode == 1, "u_teacher": f(u_t), "u_pred": f(u_p), "conf": conf,
            "pred_valid": conf < np.float32(1e19), "u_exec": f(np.where(mode == 1, u_p, u_t)),
            "trained": mode == 0, "w_max": f(np.ones((1, n))), "n_rfs": np.ones((1, n), np.int32)}


@pytest.mark.parametrize("field, change, message", [
    ("u_exec", lambda a: a + np.float32(0.01), "u_exec is not the prediction on autonomous"),
    ("trained", lambda a: np.ones_like(a), "trained on autonomous frames"),
    ("u_pred", lambda a: a * 3, "u_pred outside [-1, 1]"),
    ("pred_valid", lambda a: ~a, "pred_valid is not conf < 1e19"),
    ("mode", lambda a: a.astype(float), "mode has dtype float64, not an integer"),
    ("x", lambda a: np.where(a > 0.5, np.nan, a), "x has non-finite values"),
])
def test_a_driving_phase_is_checked_frame_by_frame(field, change, message):
    rec = drive_frames()
    assert results.check_drive_frames(rec) == []
    rec[field] = change(rec[field])
    assert any(message in p for p in results.check_drive_frames(rec, "demo/")), \
        results.check_drive_frames(rec, "demo/")
