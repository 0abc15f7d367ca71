"""Float64 NumPy reference of the pose protocol (docs/reach_pose.md, jlearn.reach_pose).

One run of lm or naive movement by movement, and the damped least-squares oracle, written
from the document: the 7-DoF arm's kinematics as a closed-form product of joint rotations
(the chain of jlearn/worlds/models/kuka_lwr.xml) with its geometric Jacobian, rotation vectors by
scipy, the pose noise model, eq. 5's damped system, accept / reject, forward differences,
the per-target rules of each method, the hardware change of the tool and LWPR from
tests/lwpr_reference.py. It shares no code with jlearn; only the random draws (initial
box, target clusters, noise) are taken with the same JAX keys, so that both see the same
numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from lwpr_reference import RefLWPR
from reach_reference import LAM_MAX, LAM_MIN, new_model

# kuka_lwr.xml: per joint the offset of its body from the previous one (m) and its axis.
OFFSETS = np.array([[0, 0, 0], [0, 0, 0.31], [0, 0, 0], [0, 0, 0.40], [0, 0, 0],
                    [0, 0, 0.39], [0, 0, 0]], float)
AXES = np.array([[0, 0, 1], [0, 1, 0]] * 3 + [[0, 0, 1]], float)
FLANGE = 0.078  # link7 to flange along z
TOOL = 0.10  # flange to the tool site along z
LIMITS = np.deg2rad([170, 120, 170, 120, 170, 120, 170])
N = 7


def rotvec_exp(r):
    return Rotation.from_rotvec(np.asarray(r, float)).as_matrix()


def rotvec_log(R):
    return Rotation.from_matrix(R).as_rotvec()


def angle_between(Ra, Rb):
    return float(np.linalg.norm(rotvec_log(Ra.T @ Rb)))


def site(q, tool=TOOL):
    """(position, orientation, jac_pos, jac_rot) of the tool site: each body turns about
    its axis after its offset; column i of the geometric Jacobian is z_i x (p - o_i) and
    z_i, z_i the joint's axis and o_i its origin in the world."""
    R, p = np.eye(3), np.zeros(3)
    origins, axes = [], []
    for off, ax, qi in zip(OFFSETS, AXES, np.asarray(q, float)):
        p = p + R @ off
        origins.append(p)
        axes.append(R @ ax)
        R = R @ rotvec_exp(ax * qi)
    p = p + R @ np.array([0.0, 0.0, FLANGE + tool])
    jr = np.array(axes).T
    jp = np.array([np.cross(z, p - o) for z, o in zip(axes, origins)]).T
    return p, R, jp, jr


def clip(q):
    """Every joint of the LWR is limited: clipped to its range."""
    return np.clip(np.asarray(q, float), -LIMITS, LIMITS)


def pose_of(p, R, ref_R, s):
    return np.concatenate([p, s * rotvec_log(ref_R.T @ R)])


def errors(x, x_d, s):
    """(|p - p_d|, angle between the orientations the two 6-vectors encode)."""
    return (float(np.linalg.norm(x[:3] - x_d[:3])),
            angle_between(rotvec_exp(x[3:] / s), rotvec_exp(x_d[3:] / s)))


def draws(cfg, key):
    """The run's random numbers with the protocol's key folds: the initial set, the
    targets' configurations (clusters interleaved: t = i C + c) and the noise of a
    movement (pre: the initial set's i-th, main: the run's m-th)."""
    C, P = len(cfg.cluster_angles), cfg.n_per_cluster
    k_init, k_targets, k_noise = (jax.random.fold_in(key, i) for i in range(3))
    u = np.asarray(jax.random.uniform(jax.random.fold_in(k_init, 0), (cfg.n_init, N),
                                      jnp.float64, -1.0, 1.0))
    q_init = np.asarray(cfg.init_center) + cfg.init_halfwidth * u
    k1, k2, k3 = jax.random.split(k_targets, 3)
    centres = np.asarray(cfg.init_center) + cfg.cluster_jitter * np.asarray(
        jax.random.uniform(k1, (C, N), jnp.float64, -1.0, 1.0))
    centres[:, 0] = np.deg2rad(cfg.cluster_angles)
    pts = centres[:, None, :] + cfg.cluster_halfwidth * np.asarray(
        jax.random.uniform(k2, (C, P, N), jnp.float64, -1.0, 1.0))
    if cfg.singular:
        pts[:, :, 5] = cfg.singular_angle * np.asarray(
            jax.random.uniform(k3, (C, P), jnp.float64, -1.0, 1.0))
    q_targets = clip(pts).swapaxes(0, 1).reshape(P * C, N)

    def noise(k):
        kp, kr = jax.random.split(k)
        return (np.asarray(jax.random.normal(kp, (3,), jnp.float64)),
                np.asarray(jax.random.normal(kr, (3,), jnp.float64)))

    k_pre = jax.random.fold_in(k_init, 1)
    return (q_init, q_targets, lambda i: noise(jax.random.fold_in(k_pre, i)),
            lambda m: noise(jax.random.fold_in(k_noise, m)))


def targets(cfg, key):
    """(desired poses (T, 6), their configurations (T, 7), ref_R)."""
    ref_R = site(clip(cfg.init_center))[1]
    _, q_t, _, _ = draws(cfg, key)
    x = np.array([pose_of(*site(q)[:2], ref_R, cfg.rot_scale) for q in q_t])
    return x, q_t, ref_R


def tool_at(cfg, t):
    """The tool offset of the arm in place at target t (the change from change_at on)."""
    return cfg.change_value if cfg.change == "tool" and t >= cfg.change_at else TOOL


def dls_step(q, x_d, ref_R, s, damping, max_step=0.5):
    """One damped least-squares step with the nominal arm's exact Jacobian (jlearn.control.ik)."""
    p, R, jp, jr = site(q)
    R_d = ref_R @ rotvec_exp(x_d[3:] / s)
    e = np.concatenate([x_d[:3] - p, s * rotvec_log(R_d @ R.T)])
    J = np.vstack([jp, s * jr])
    dq = J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), e)
    n = np.linalg.norm(dq)
    return clip(q + dq * min(1.0, max_step / max(n, np.finfo(float).tiny)))


def oracle(cfg, x_targets, ref_R):
    """Per target in order from the last solution (first from init_center): DLS steps
    until within tolerance on the nominal arm or oracle_iterations; (iterations (the cap
    if never), reached on the arm in place, its position and angle errors there)."""
    s, q = cfg.rot_scale, clip(cfg.init_center)
    out = {k: [] for k in ("iters", "reached", "pos_error", "ang_error")}

    def within(q, x_d, tool=TOOL):
        dp, ang = errors(pose_of(*site(q, tool)[:2], ref_R, s), x_d, s)
        return dp <= cfg.tol and ang <= cfg.tol_angle, dp, ang

    for t, x_d in enumerate(x_targets):
        i, ok = 0, within(q, x_d)[0]
        while i < cfg.oracle_iterations and not ok:
            q, i = dls_step(q, x_d, ref_R, s, cfg.oracle_damping), i + 1
            ok = within(q, x_d)[0]
        ok_t, dp, ang = within(q, x_d, tool_at(cfg, t))
        out["iters"].append(i if ok else cfg.oracle_iterations)
        out["reached"].append(ok_t)
        out["pos_error"].append(dp)
        out["ang_error"].append(ang)
    return {k: np.asarray(v) for k, v in out.items()}


def readiness(model: RefLWPR, x):
    """min over outputs of the largest trustworthy RF activation at x."""
    xn = np.asarray(x, float) / model.norm_in
    per = [max((np.exp(-0.5 * model.q_of(rf, xn)) for rf in model.subs[o] if rf.trust),
               default=0.0) for o in range(model.n_out)]
    return min(per)


def run(cfg, key, sigma):
    """One run of lm or naive: per-target arrays as jlearn.reach_pose.PoseResult's fields
    moves, probes, pos_error, ang_error, true_pos_error, true_ang_error, reached,
    n_updates, n_rfs, q_final, targets, q_targets, and the oracle's."""
    assert cfg.method in ("lm", "naive"), cfg.method
    s = cfg.rot_scale
    x_targets, q_targets, ref_R = targets(cfg, key)
    q_init, _, pre, noise = draws(cfg, key)
    learns = cfg.method == "naive"
    model = new_model(cfg) if learns else None
    n_upd = 0

    def measure(q, tool, eps):
        p, R = site(q, tool)[:2]
        n_p, n_r = eps
        x = pose_of(p + sigma * n_p, rotvec_exp(sigma / s * n_r) @ R, ref_R, s)
        return x, pose_of(p, R, ref_R, s)

    for i, qi in enumerate(q_init):
        q_arm = clip(qi)
        x_arm, _ = measure(q_arm, TOOL, pre(i))
        if learns:
            model.update(x_arm, q_arm)
            n_upd += 1
    m = 0
    keys = ("moves", "probes", "pos_error", "ang_error", "true_pos_error", "true_ang_error",
            "reached", "n_updates", "n_rfs", "q_final")
    out = {k: [] for k in keys}
    for t, x_d in enumerate(x_targets):
        tool = tool_at(cfg, t)
        q_acc, r_acc = q_arm.copy(), x_d - x_arm
        cost, lam = r_acc @ r_acc, cfg.lam0
        dp, ang = errors(x_arm, x_d, s)
        phase, q0 = ("init" if dp <= cfg.tol and ang <= cfg.tol_angle else 0), q_arm.copy()
        if learns and readiness(model, x_d) > cfg.w_cut:
            phase, q0 = "init", clip(model.predict(x_d, cfg.cutoff)[0])
        J, probes = np.zeros((6, N)), np.zeros((N, 6))
        moves = n_probes = 0
        while True:
            if phase == "init":
                q = q0
            elif phase == "trial":
                A = J.T @ J
                d = np.diag(A)
                d = np.maximum(d, np.finfo(float).eps * max(d.max(), 1.0))
                q = q_acc + np.linalg.solve(A + lam * np.diag(d), J.T @ r_acc)
            else:
                q = q_acc + cfg.fd_h * np.eye(N)[phase]
                n_probes += 1
            q = clip(q)
            x, x_true = measure(q, tool, noise(m))
            m += 1
            moves += 1
            if learns:
                model.update(x, q)
                n_upd += 1
            r = x_d - x
            x_acc = x_d - r_acc
            if phase == "init":
                q_acc, r_acc, cost, lam, phase = q, r, r @ r, cfg.lam0, 0
            elif phase == "trial":
                c = r @ r
                if np.isfinite(c) and c < cost:
                    q_acc, r_acc, cost, lam, phase = q, r, c, max(lam / 10, LAM_MIN), 0
                else:
                    lam = min(lam * 10, LAM_MAX)
            else:
                probes[phase] = x
                if phase == N - 1:
                    J = (probes - x_acc[None, :]).T / cfg.fd_h
                    phase = "trial"
                else:
                    phase += 1
            dp, ang = errors(x, x_d, s)
            ok = dp <= cfg.tol and ang <= cfg.tol_angle
            if ok or moves >= cfg.max_moves:
                tdp, tang = errors(x_true, x_d, s)
                for k, v in zip(keys, (moves, n_probes, dp, ang, tdp, tang, ok, n_upd,
                                       int(model.num_rfs().sum()) if learns else 0, q)):
                    out[k].append(v)
                q_arm, x_arm = q, x
                break
    res = {k: np.asarray(v) for k, v in out.items()}
    res.update(targets=x_targets, q_targets=q_targets)
    res.update({f"oracle_{k}": v for k, v in oracle(cfg, x_targets, ref_R).items()})
    return res
