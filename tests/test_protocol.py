"""jlearn.protocols.reach through jlearn.runner: every method and Jacobian variant of both
tasks gives, bit for bit, the arrays that the two experiments' own state machines gave
before they became one protocol over tasks (tests/data/protocol_golden.npz, written by
`python tests/protocol_golden.py` with that code), through `run` and through `run_batch` in
lockstep and in loops per run; and the protocol's parts (init / step / done / result) run
one run the way `run` does."""

import os

import jax
import numpy as np
import pytest

import protocol_golden as golden
from jlearn import reach, runner
from jlearn.protocols import reach as protocol

GOLDEN = os.path.join(os.path.dirname(__file__), "data", "protocol_golden.npz")


@pytest.fixture(scope="module")
def want():
    with np.load(GOLDEN) as f:
        return dict(f)


def _check(got: dict, want: dict):
    bad = golden.compare(got, {k: want[k] for k in got})
    assert not bad, bad


def _entry(task, name, entry):
    cfg = dict(golden._configs(task))[name]
    mod = reach if task == "planar" else pytest.importorskip("jlearn.reach_pose")
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    sig = golden.SIGMAS[task]
    r = (mod.run(cfg, keys[0], sig[1]) if entry == "run"
         else mod.run_batch(cfg, keys, sig, lanes=entry))
    return {f"{task}/{name}/{entry}/{k}": np.asarray(v) for k, v in r._asdict().items()}


# lm and the shared program (naive, hybrid, hybrid_once, model) in the default suite: two
# compilations; the other variants, the batches and the pose task in the slow one.
FAST = ("lm-hybrid", "naive-hybrid", "integrated-hybrid", "integrated-model")


@pytest.mark.parametrize("name", [n if n in FAST else pytest.param(n, marks=pytest.mark.slow)
                                  for n, _ in golden._configs("planar")])
def test_planar_run_is_bitwise_the_golden_run(want, name):
    _check(_entry("planar", name, "run"), want)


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
    p = protocol.Reach(cfg, runner.execution("loop"))
    key = jax.random.PRNGKey(3)
    with cfg.precision_scope():
        step, done = jax.jit(p.step), jax.jit(p.done)
        s = jax.jit(p.init)(key, 0.03)
        n = 0
        while not bool(done(s)):
            s, n = step(s), n + 1
        got = jax.jit(p.result)(s, key)
    want = runner.run(p, key, 0.03)
    assert n == cfg.n_init + int(np.sum(got.moves))  # one step per movement
    for a, b in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
