"""jlearn.protocols.reach through jlearn.runner: on lwpr's XLA path (fused=False) every
method and Jacobian variant of both tasks gives, bit for bit, the arrays that the two
experiments' own state machines gave before they became one protocol over tasks
(tests/data/protocol_golden.npz, written by `python tests/protocol_golden.py` with that
code), through `run` and through `run_batch` in lockstep and in loops per run; through the
fused LWPR kernel (the default) the same movements, errors equal up to the kernel's
rounding; and the protocol's parts (init / step / done / result) run one run the way `run`
does."""

import dataclasses
import os

import jax
import numpy as np
import pytest

import protocol_golden as golden
from jlearn import reach, reach_pose, runner
from jlearn.protocols import reach as protocol

GOLDEN = os.path.join(os.path.dirname(__file__), "data", "protocol_golden.npz")


@pytest.fixture(scope="module")
def want():
    with np.load(GOLDEN) as f:
        return dict(f)


def _check(got: dict, want: dict):
    bad = golden.compare(got, {k: want[k] for k in got})
    assert not bad, bad


def _entry(task, name, entry, fused=False):
    cfg = dict(golden._configs(task))[name]
    mod = reach if task == "planar" else reach_pose
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    sig = golden.SIGMAS[task]
    r = (mod.run(cfg, keys[0], sig[1], fused=fused) if entry == "run"
         else mod.run_batch(cfg, keys, sig, lanes=entry, fused=fused))
    return {f"{task}/{name}/{entry}/{k}": np.asarray(v) for k, v in r._asdict().items()}


def _check_close(got: dict, want: dict):
    """Movements, reached flags, counts and targets bit for bit; the measured errors and
    final configurations up to the fused kernel's rounding (float64: about 1e-11 relative in
    these runs; the model-only Jacobian, which feeds the learnt model's rounding back into
    every trial, about 1e-4)."""
    for k, v in got.items():
        w = want[k]
        assert v.shape == w.shape and v.dtype == w.dtype, k
        if v.dtype.kind == "f" and not k.endswith("targets"):
            np.testing.assert_allclose(v, w, rtol=1e-3, atol=1e-4, err_msg=k)
        else:
            np.testing.assert_array_equal(v, w, err_msg=k)


# lm and the shared program (naive, hybrid, hybrid_once, model) in the default suite: two
# compilations; the other variants, the batches and the pose task in the slow one.
FAST = ("lm-hybrid", "naive-hybrid", "integrated-hybrid", "integrated-model")


@pytest.mark.parametrize("name", [n if n in FAST else pytest.param(n, marks=pytest.mark.slow)
                                  for n, _ in golden._configs("planar")])
def test_planar_run_is_bitwise_the_golden_run(want, name):
    _check(_entry("planar", name, "run"), want)


# Through the fused kernel: the shared program of the learning variants (one compilation).
@pytest.mark.parametrize("name", ["naive-hybrid", "integrated-hybrid", "integrated-model"])
def test_planar_fused_run_moves_as_the_golden_run(want, name):
    _check_close(_entry("planar", name, "run", fused=True), want)


@pytest.mark.slow
@pytest.mark.parametrize("entry", ["loop", "vmap"])
@pytest.mark.parametrize("name", ["naive-hybrid", "integrated-hybrid"])
def test_planar_fused_batches_move_as_the_golden_batches(want, name, entry):
    _check_close(_entry("planar", name, entry, fused=True), want)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["naive-hybrid", "integrated-hybrid", "naive-tool"])
def test_pose_fused_run_moves_as_the_golden_run(want, name):
    _check_close(_entry("pose", name, "run", fused=True), want)


@pytest.mark.slow
@pytest.mark.parametrize("entry", ["loop", "vmap"])
@pytest.mark.parametrize("name", [n for n, _ in golden._configs("planar")])
def test_planar_batches_are_bitwise_the_golden_batches(want, name, entry):
    _check(_entry("planar", name, entry), want)


@pytest.mark.slow
@pytest.mark.parametrize("name, entry", [(n, e) for n, _ in golden._configs("pose") for e in (
    ("run", "loop", "vmap") if n in golden.BATCHED_POSE else ("run",))])
def test_pose_is_bitwise_the_golden_pose(want, name, entry):
    _check(_entry("pose", name, entry), want)


def test_protocol_parts_run_one_run_as_run_does():
    """init, then step until done, then result (the purejaxrl shape), in Python around
    jitted parts: the arrays of runner.run."""
    cfg = reach.ReachConfig(method="lm", n_per_cluster=1, max_moves=12)
    p = protocol.Reach(cfg, runner.execution("loop", fused=False))
    key = jax.random.PRNGKey(3)
    with cfg.precision_scope():
        step, done = jax.jit(p.step), jax.jit(p.done)
        s = jax.jit(p.init)(key, 0.03)
        n = 0
        while not bool(done(s)):
            s, n = step(s), n + 1
        got = jax.jit(p.result)(s, key)
    want = runner.run(p, key, 0.03, fused=False)
    assert n == cfg.n_init + int(np.sum(got.moves))  # one step per movement
    for a, b in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_a_machine_without_a_compiler_runs_the_experiment_on_the_xla_path(monkeypatch, capsys,
                                                                          tmp_path):
    """CXX naming no program and no c++ on the PATH: a learning run (fused by default) says
    why in one line and gives the arrays of lwpr's XLA path bit for bit. (A config of its
    own, so that no earlier test's compiled program answers.)"""
    from jlearn.learners import learner

    if jax.default_backend() != "cpu":
        pytest.skip("the C++ kernel's fallback")
    cfg = dict(golden._configs("planar"))["integrated-hybrid"]
    cfg = dataclasses.replace(cfg, max_moves=29)
    key = jax.random.PRNGKey(11)
    want = reach.run(cfg, key, 0.03, fused=False)
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("PATH", str(tmp_path))
    learner._say.cache_clear()
    capsys.readouterr()
    got = reach.run(cfg, key, 0.03)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "XLA path" in err[0] and "no-such-compiler" in err[0], err
    for a, b in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
