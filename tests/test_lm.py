"""jlearn.control.lm against closed forms, NumPy solves and scipy's MINPACK LM."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

from jlearn.control import lm
from jlearn.worlds import arm as A

LINKS = np.array([3.0, 2.5, 2.0])
TRANSFORMS = [pytest.param(jax.jit, id="jit"), pytest.param(lambda f: f, id="eager")]


def rosenbrock(q):
    """Rosenbrock as residuals: |r|^2 = 100 (q2 - q1^2)^2 + (1 - q1)^2, minimum at (1, 1)."""
    return jnp.stack([10.0 * (q[1] - q[0] ** 2), 1.0 - q[0]])


@pytest.fixture(scope="module")
def arm():
    return A.load("planar3")


@pytest.mark.parametrize("damping", ["diag", "levenberg"])
@pytest.mark.parametrize("shape", [(2, 3), (3, 3), (5, 3)])
def test_step_equals_numpy_solve(damping, shape):
    rng = np.random.default_rng(sum(shape))
    J = rng.normal(size=shape)
    r = rng.normal(size=shape[0])
    for lam in (1e-3, 1.0, 10.0):
        A_ = J.T @ J
        D = np.diag(np.diag(A_)) if damping == "diag" else np.eye(shape[1])
        ref = np.linalg.solve(A_ + lam * D, J.T @ r)
        got = np.asarray(lm.step(jnp.asarray(J), jnp.asarray(r), lam, damping))
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    # the two dampings differ (the test can tell them apart)
    a = lm.step(jnp.asarray(J), jnp.asarray(r), 1.0, "diag")
    b = lm.step(jnp.asarray(J), jnp.asarray(r), 1.0, "levenberg")
    assert not np.allclose(np.asarray(a), np.asarray(b))


def test_step_zero_column_stays_finite():
    J = jnp.array([[1.0, 0.0, 2.0], [0.5, 0.0, -1.0]])
    dq = lm.step(J, jnp.array([0.3, -0.2]), 1.0, "diag")
    assert np.all(np.isfinite(np.asarray(dq))) and float(dq[1]) == 0.0


@pytest.mark.parametrize("transform", TRANSFORMS)
def test_propose_and_accept_rules(transform):
    J = jnp.array([[1.0, 0.5, -0.2], [0.0, 1.0, 0.3]])
    s = lm.init(jnp.array([0.1, 0.2, 0.3]), jnp.array([1.0, -2.0]), lam0=1.0)
    assert float(s.cost) == pytest.approx(5.0) and float(s.lam) == 1.0
    q_t = transform(lambda s, J: lm.propose(s, J, "diag"))(s, J)
    np.testing.assert_allclose(np.asarray(q_t - s.q), np.asarray(lm.step(J, s.r, s.lam)), atol=1e-14)

    acc = transform(lm.accept)
    better = jnp.array([0.5, 0.5])
    s1, ok = acc(s, q_t, better)
    assert bool(ok)
    np.testing.assert_array_equal(np.asarray(s1.q), np.asarray(q_t))
    np.testing.assert_array_equal(np.asarray(s1.r), np.asarray(better))
    assert float(s1.cost) == pytest.approx(0.5) and float(s1.lam) == pytest.approx(0.1)

    worse = jnp.array([1.0, 1.0])  # cost 2 > 0.5: rejected, keep the last accepted point
    s2, ok = acc(s1, q_t + 1.0, worse)
    assert not bool(ok)
    np.testing.assert_array_equal(np.asarray(s2.q), np.asarray(s1.q))
    np.testing.assert_array_equal(np.asarray(s2.r), np.asarray(s1.r))
    assert float(s2.cost) == float(s1.cost) and float(s2.lam) == pytest.approx(1.0)

    equal = jnp.array([0.5, -0.5])  # not lower: rejected
    s3, ok = acc(s2, q_t + 2.0, equal)
    assert not bool(ok) and float(s3.lam) == pytest.approx(10.0)


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_nonfinite_trial_is_rejected_without_poisoning(bad):
    s = lm.init(jnp.array([0.1, 0.2, 0.3]), jnp.array([1.0, -2.0]))
    acc = jax.jit(lm.accept)
    for q_t, r_t in [(jnp.array([0.0, 0.0, 0.0]), jnp.array([bad, 0.0])),
                     (jnp.array([bad, 0.0, 0.0]), jnp.array([0.0, 0.0])),
                     (jnp.array([bad, bad, bad]), jnp.array([bad, bad]))]:
        s2, ok = acc(s, q_t, r_t)
        assert not bool(ok)
        for leaf in s2:
            assert np.all(np.isfinite(np.asarray(leaf)))
        np.testing.assert_array_equal(np.asarray(s2.q), np.asarray(s.q))
        assert float(s2.lam) == pytest.approx(10.0)
    # a NaN Jacobian gives a NaN trial, which is rejected too
    q_t = lm.propose(s, jnp.full((2, 3), jnp.nan))
    s3, ok = acc(s, q_t, jnp.array([jnp.nan, jnp.nan]))
    assert not bool(ok) and np.all(np.isfinite(np.asarray(s3.q)))


def test_lambda_stays_finite_after_many_rejections():
    with jax.enable_x64(False):
        s = lm.init(jnp.zeros(3), jnp.ones(2))
        acc = jax.jit(lm.accept)
        for _ in range(60):  # 10^60 would overflow float32
            s, _ = acc(s, jnp.zeros(3), jnp.full(2, 2.0))
        assert np.isfinite(float(s.lam)) and float(s.lam) == pytest.approx(lm.LAM_MAX, rel=1e-6)
        s, ok = acc(s, jnp.ones(3), jnp.full(2, 0.1))
        assert bool(ok) and float(s.lam) == pytest.approx(lm.LAM_MAX / 10, rel=1e-6)


def test_vmap_accept_equals_separate_calls():
    rng = np.random.default_rng(3)
    q = jnp.asarray(rng.normal(size=(6, 3)))
    r = jnp.asarray(rng.normal(size=(6, 2)))
    s = jax.vmap(lm.init)(q, r)
    qt = q + 0.1
    rt = jnp.asarray(rng.normal(size=(6, 2)))
    sb, okb = jax.vmap(lm.accept)(s, qt, rt)
    for i in range(6):
        si, oki = lm.accept(lm.init(q[i], r[i]), qt[i], rt[i])
        assert bool(oki) == bool(okb[i])
        for a, b in zip(si, sb):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b[i]), rtol=1e-14, atol=0)
    assert 0 < int(okb.sum()) < 6  # both branches exercised


def test_fd_probes_and_linear_fd_jacobian_exact():
    rng = np.random.default_rng(4)
    M, b = rng.normal(size=(2, 3)), rng.normal(size=2)
    q = jnp.asarray(rng.normal(size=3))
    h = 0.2
    P = lm.fd_probes(q, h)
    assert P.shape == (3, 3)
    np.testing.assert_allclose(np.asarray(P), np.asarray(q)[None] + h * np.eye(3), atol=1e-15)
    f = lambda x: jnp.asarray(M) @ x + jnp.asarray(b)
    J = lm.fd_jacobian(f(q), jax.vmap(f)(P), h)
    assert J.shape == (2, 3)
    np.testing.assert_allclose(np.asarray(J), M, atol=1e-12)


def test_broyden_secant_condition():
    rng = np.random.default_rng(5)
    J = jnp.asarray(rng.normal(size=(2, 3)))
    dq = jnp.asarray(rng.normal(size=3))
    dx = jnp.asarray(rng.normal(size=2))
    J2 = jax.jit(lm.broyden)(J, dq, dx)
    np.testing.assert_allclose(np.asarray(J2 @ dq), np.asarray(dx), atol=1e-12)
    # minimal change: directions orthogonal to dq are untouched
    v = np.cross(np.asarray(dq), rng.normal(size=3))
    np.testing.assert_allclose(np.asarray(J2) @ v, np.asarray(J) @ v, atol=1e-12)
    # no movement: J unchanged and finite
    J3 = lm.broyden(J, jnp.zeros(3), dx)
    np.testing.assert_array_equal(np.asarray(J3), np.asarray(J))


@pytest.mark.parametrize("damping", ["diag", "levenberg"])
def test_solve_rosenbrock_reaches_scipy_minimum(damping):
    q0 = np.array([-1.2, 1.0])
    ref = least_squares(lambda q: np.asarray(rosenbrock(jnp.asarray(q))), q0, method="lm")
    sol = jax.jit(lambda q0: lm.solve(rosenbrock, q0, damping=damping))(jnp.asarray(q0))
    q, n = sol.q, sol.n_iter
    np.testing.assert_allclose(np.asarray(q), ref.x, atol=1e-6)
    cost = float(jnp.sum(rosenbrock(q) ** 2))
    assert cost <= 2 * ref.cost + 1e-12
    assert float(sol.cost) == pytest.approx(cost, abs=1e-15)
    assert 0 < int(n) < 100
    assert bool(sol.converged) and int(sol.status) in (lm.SMALL_STEP, lm.ZERO_COST)


@pytest.fixture(scope="module")
def arm_solver(arm):
    """lm.solve on x_d - fk(q), compiled once with the target traced."""
    return jax.jit(lambda xd, q0: lm.solve(lambda q: xd - A.fk(arm, q), q0))


@pytest.mark.parametrize(
    "target",
    [(4.0, 3.0), (-2.0, 5.5), (0.5, -6.8), (9.0, 4.0)],  # the last lies outside the reach (7.5)
)
def test_solve_arm_reaches_scipy_minimum(arm, arm_solver, target):
    xd = jnp.asarray(target, jnp.float64)
    q0 = np.array([0.3, 0.9, 0.9])

    def res_np(q):  # MINPACK's lm needs m >= n: pad with a zero residual (same minimiser)
        c = np.cumsum(q)
        x = np.array([(LINKS * np.cos(c)).sum(), (LINKS * np.sin(c)).sum()])
        return np.r_[np.asarray(target) - x, 0.0]

    ref = least_squares(res_np, q0, method="lm")
    sol = arm_solver(xd, jnp.asarray(q0))
    q, n = sol.q, sol.n_iter
    assert bool(sol.converged), lm.STATUS_MESSAGES[int(sol.status)]
    cost = float(jnp.sum((xd - A.fk(arm, q)) ** 2))
    ref_cost = 2 * ref.cost  # scipy's cost is |r|^2 / 2
    closed = (max(math.hypot(*target) - 7.5, 0.0)) ** 2  # distance to the reachable disc
    assert ref_cost == pytest.approx(closed, abs=1e-7)
    assert cost == pytest.approx(closed, abs=1e-7)
    assert cost <= ref_cost + 1e-9
    assert int(n) < 100


def test_composed_lm_loop_on_measured_arm(arm):
    """The pieces as the experiment uses them: n probes + one trial per iteration, noise-free."""
    xd = jnp.array([-3.0, 4.0])
    h = 1e-4
    q0 = jnp.array([0.3, 0.9, 0.9])
    trial = jax.jit(lambda s, x_probe: lm.propose(s, lm.fd_jacobian(xd - s.r, x_probe, h)))
    accept = jax.jit(lm.accept)
    s = lm.init(q0, xd - A.fk(arm, q0))
    n_accepted = 0
    for _ in range(30):  # the arm moves n times (probes), then once (trial)
        x_probe = jnp.stack([A.fk(arm, p) for p in lm.fd_probes(s.q, h)])
        q_t = trial(s, x_probe)
        s, ok = accept(s, q_t, xd - A.fk(arm, q_t))
        n_accepted += int(ok)
        if float(s.cost) < 1e-16:
            break
    assert n_accepted >= 3
    assert float(jnp.sqrt(s.cost)) < 1e-6
    np.testing.assert_allclose(np.asarray(A.fk(arm, s.q)), np.asarray(xd), atol=1e-6)


def test_bad_damping_raises_before_tracing():
    J, r = jnp.ones((2, 3)), jnp.ones(2)
    with pytest.raises(ValueError, match="'lsq'"):
        lm.step(J, r, 1.0, "lsq")
    with pytest.raises(ValueError, match="'Diag'"):
        lm.propose(lm.init(jnp.zeros(3), r), J, damping="Diag")
    with pytest.raises(ValueError, match="'x'"):
        lm.solve(rosenbrock, jnp.zeros(2), damping="x")


def test_solve_status_like_scipy():
    """NaN residuals: NON_FINITE at once (scipy's least_squares refuses a
    non-finite start too); NaN appearing later (probes in a NaN region):
    NON_FINITE with the last finite point kept; a too small max_iter:
    MAX_ITER; a zero residual: ZERO_COST with no iteration."""
    nan_fun = lambda q: jnp.full(2, jnp.nan) * q[0]  # noqa: E731
    with pytest.raises(ValueError):
        least_squares(lambda q: np.asarray(nan_fun(jnp.asarray(q))), np.ones(2), method="lm")
    sol = jax.jit(lambda q0: lm.solve(nan_fun, q0))(jnp.ones(2))
    assert int(sol.status) == lm.NON_FINITE and int(sol.n_iter) == 0
    assert not bool(sol.converged)

    def wall(q):  # finite for q0 < 0.5, NaN beyond (the probes of a step reach it)
        r = rosenbrock(q)
        return jnp.where(q[0] < 0.5, r, jnp.nan)

    sol = lm.solve(wall, jnp.array([-1.2, 1.0]))
    assert int(sol.status) == lm.NON_FINITE
    assert np.all(np.isfinite(np.asarray(sol.q))) and float(sol.q[0]) < 0.5
    assert np.isfinite(float(sol.cost))
    sol = lm.solve(rosenbrock, jnp.array([-1.2, 1.0]), max_iter=3)
    assert int(sol.status) == lm.MAX_ITER and int(sol.n_iter) == 3
    sol = lm.solve(rosenbrock, jnp.array([1.0, 1.0]))
    assert int(sol.status) == lm.ZERO_COST and int(sol.n_iter) == 0
    assert set(lm.STATUS_MESSAGES) == {lm.NON_FINITE, lm.MAX_ITER, lm.SMALL_STEP, lm.ZERO_COST}


BAD_LM = [
    (lambda: lm.step(jnp.ones((2, 3)), jnp.ones(2), -1.0), "lam=-1.0"),
    (lambda: lm.step(jnp.ones((2, 3)), jnp.ones(2), float("nan")), "lam=nan"),
    (lambda: lm.step(jnp.ones((2, 3)), jnp.ones(3), 1.0), r"r has shape \(3,\), expected \(2,\)"),
    (lambda: lm.step(jnp.ones(3), jnp.ones(3), 1.0), r"J has shape \(3,\)"),
    (lambda: lm.step(jnp.ones((2, 3)), jnp.ones(2), jnp.ones(2)), "lam must be a scalar"),
    (lambda: lm.propose(lm.LMState(jnp.zeros(3), jnp.ones(2), jnp.asarray(2.0),
                                   jnp.asarray(-0.5)), jnp.ones((2, 3))), "lam=-0.5"),
    (lambda: lm.propose(lm.init(jnp.zeros(3), jnp.ones(2)), jnp.ones((2, 2))),
     r"J has shape \(2, 2\), expected \(m, 3\)"),
    (lambda: lm.init(jnp.zeros(3), jnp.ones(2), lam0=-1.0), "lam0=-1.0"),
    (lambda: lm.init(jnp.zeros((3, 1)), jnp.ones(2)), "vectors"),
    (lambda: lm.fd_probes(jnp.zeros(3), 0.0), "h=0.0"),
    (lambda: lm.fd_probes(jnp.zeros(3), float("inf")), "h=inf"),
    (lambda: lm.fd_jacobian(jnp.zeros(2), jnp.zeros((3, 2)), 0.0), "h=0.0"),
    (lambda: lm.fd_jacobian(jnp.zeros(2), jnp.zeros((3, 3)), 0.1), "x_probes"),
    (lambda: lm.broyden(jnp.ones((2, 3)), jnp.ones(2), jnp.ones(2)), "dq"),
    (lambda: lm.solve(rosenbrock, jnp.zeros(2), lam0=-1.0), "lam0=-1.0"),
    (lambda: lm.solve(rosenbrock, jnp.zeros(2), max_iter=0), "max_iter=0"),
    (lambda: lm.solve(rosenbrock, jnp.zeros(2), h=0.0), "h=0.0"),
    (lambda: lm.solve(rosenbrock, jnp.zeros(2), tol=-1.0), "tol=-1.0"),
    (lambda: lm.solve(rosenbrock, jnp.zeros((2, 1))), r"q0 has shape \(2, 1\)"),
    (lambda: lm.solve(rosenbrock, jnp.zeros(0)), r"q0 has shape \(0,\), expected \(n,\) with n >= 1"),
    (lambda: lm.solve(lambda q: q[:0], jnp.zeros(2)), r"fun\(q0\) has shape \(0,\)"),
    (lambda: lm.solve(rosenbrock, jnp.zeros(2), max_iter=2**31), "max_iter=2147483648"),
    (lambda: lm.step(jnp.zeros((2, 0)), jnp.zeros(2), 1.0), r"J has shape \(2, 0\), expected"),
]


@pytest.mark.parametrize("case", range(len(BAD_LM)))
def test_invalid_arguments_rejected(case):
    call, pattern = BAD_LM[case]
    with pytest.raises(ValueError, match=pattern):
        call()


def test_traced_arguments_pass():
    """Values are checked only where concrete: a traced lam, h or lam0 passes
    (a negative traced lam is the caller's)."""
    J, r = jnp.array([[1.0, 0.5], [0.0, 2.0]]), jnp.array([0.3, -0.1])
    dq = jax.jit(lambda lam: lm.step(J, r, lam))(0.5)
    np.testing.assert_allclose(np.asarray(dq), np.asarray(lm.step(J, r, 0.5)), rtol=1e-14)
    P = jax.jit(lambda h: lm.fd_probes(jnp.zeros(2), h))(0.1)
    np.testing.assert_allclose(np.asarray(P), 0.1 * np.eye(2), atol=1e-15)
    s = jax.jit(lambda lam0: lm.init(jnp.zeros(2), r, lam0))(2.0)
    assert float(s.lam) == 2.0
