"""Arms simulated with MJX: tip position, tool pose, joint handling (reach-protocol.md, "The arm").

An arm is data: any MJCF whose joints are all hinges and which has a tip
(tool) site. `load` compiles it once (`mjx.put_model`), looks up the site
and the joint handling once, and returns an `Arm`. The functions below take
ONE configuration `q` (n_joints,); callers batch with `jax.vmap`. All of
them read the site from one `mjx.kinematics` pass (`kinematics`).

Two packaged models: planar3 (the planar protocol: `fk`, `jacobian` and
`measure` give the tip's x-y; lengths in decimetres) and kuka_lwr (a 7-DoF
arm with the KUKA LWR 4+ structure, metres: `position`, `orientation`,
`pose`, `pose_jacobian`, `measure_pose`, `pose_error`).

Joint handling (protocol defaults, `wrap="all"`): every joint without an
MJCF range is continuous and wrapped into (-pi, pi]; with `wrap="first"`
only joint 1 is, and joints 2.. are unbounded. A joint that the MJCF limits
is clipped to its MJCF range; `limits` clips joints 2.. to +-limits instead.

A pose is the 6-vector [p, rot_scale * log(ref_R^T R)]: the site position
p, and the rotation vector (jlearn.worlds.pose) of the site orientation R relative
to a reference orientation ref_R, scaled by rot_scale (length units per
radian) so that both halves share one unit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import math
import os
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jlearn.worlds import pose as so3

# What mujoco.mjx prints on import when its optional Warp backend is not installed.
_NO_WARP = re.compile(r"Failed to import (mujoco_)?warp: No module named '(warp|mujoco_warp)'")


def _import_mjx():
    """mujoco.mjx, imported with exactly its "no Warp installed" lines dropped from stdout
    (anything else it prints passes, a Warp that fails to load included)."""
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            from mujoco import mjx
    finally:
        for line in buf.getvalue().splitlines(keepends=True):
            if not _NO_WARP.fullmatch(line.strip()):
                sys.stdout.write(line)
    return mjx


mjx = _import_mjx()

MODELS_DIR = Path(__file__).resolve().parent / "models"
DEFAULT_SITES = ("tip", "tool")  # tip_site=None takes the first of these the model has


def packaged_models() -> tuple[str, ...]:
    """Names of the MJCF models shipped in jlearn/worlds/models."""
    return tuple(sorted(p.stem for p in MODELS_DIR.glob("*.xml")))


@dataclasses.dataclass(frozen=True, eq=False)
class Arm:
    """A compiled arm: the mjx.Model plus static ids looked up once.

    A pytree whose leaves are the MJX model, a template mjx.Data and the
    numbers of its geometry (reach, body and site offsets); ids and joint
    handling are static metadata. So it can be closed over or passed through
    jit/vmap, and arms that differ only in geometry (tool_offset,
    link_lengths) share one compiled program and can be swapped under jit
    (`select`). Hashable and comparable by its source, geometry and joint
    handling (concrete values), so it can also sit in a static config.
    """

    model: mjx.Model
    data: mjx.Data
    source: str  # the MJCF text the arm was compiled from
    tip_site: str
    tip_id: int
    n_joints: int
    joint_names: tuple[str, ...]
    wraps: tuple[bool, ...]  # joint wrapped into (-pi, pi]
    lower: tuple[float, ...]  # clip bounds of the other joints (+-inf: free)
    upper: tuple[float, ...]
    limits: float | None
    wrap: str  # "all" | "first": which unlimited joints are continuous
    on_chain: tuple[bool, ...]  # joint moves the tip (its body is an ancestor of the tip's)
    dtype: str  # float dtype of the compiled model (follows jax_enable_x64)
    reach: float  # sum of link lengths
    geometry: tuple[float, ...]  # every body's and site's offset in its parent frame, as loaded

    def _key(self):
        return (self.source, self.tip_site, self.limits, self.wrap, self.dtype, self.geometry)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, Arm) and self._key() == other._key()

    def __repr__(self):
        return (
            f"Arm(n_joints={self.n_joints}, tip_site={self.tip_site!r}, "
            f"limits={self.limits}, wrap={self.wrap!r}, reach={self.reach}, dtype={self.dtype})"
        )


jax.tree_util.register_dataclass(
    Arm,
    data_fields=["model", "data", "reach", "geometry"],
    meta_fields=[
        "source", "tip_site", "tip_id", "n_joints", "joint_names", "wraps",
        "lower", "upper", "limits", "wrap", "on_chain", "dtype",
    ],
)


def _read_source(name: str | os.PathLike) -> str:
    """MJCF text of a packaged model name or of a file path."""
    s = str(name)
    packaged = MODELS_DIR / f"{s}.xml"
    if os.sep not in s and not s.endswith(".xml") and packaged.is_file():
        return packaged.read_text()
    p = Path(s)
    if p.is_file():
        return p.read_text()
    raise ValueError(
        f"arm model {s!r} is neither a packaged model {packaged_models()} "
        "nor an existing MJCF file"
    )


def _chain_joints(mj: mujoco.MjModel, tip_id: int) -> list[int]:
    """Joints whose body is the tip site's body or one of its ancestors, root first."""
    bodies, b = set(), int(mj.site_bodyid[tip_id])
    while b > 0:
        bodies.add(b)
        b = int(mj.body_parentid[b])
    return [j for j in range(mj.njnt) if int(mj.jnt_bodyid[j]) in bodies]


def _reach(mj: mujoco.MjModel, tip_id: int) -> float:
    """Sum of link lengths: joint anchors to the tip at qpos0 (chain length)."""
    d = mujoco.MjData(mj)
    mujoco.mj_kinematics(mj, d)
    pts = [d.xanchor[j] for j in _chain_joints(mj, tip_id)] + [d.site_xpos[tip_id]]
    return float(sum(np.linalg.norm(b - a) for a, b in zip(pts[:-1], pts[1:])))


def _finite_number(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x)


def _check_tool_offset(tool_offset):
    """None, a finite float, or 3 finite floats (as a tuple); else ValueError."""
    if tool_offset is None:
        return None
    if _finite_number(tool_offset):
        return float(tool_offset)
    try:
        v = tuple(tool_offset)
    except TypeError:
        v = ()
    if len(v) != 3 or not all(_finite_number(c) for c in v):
        raise ValueError(
            f"tool_offset must be None, a finite float or 3 finite floats, got {tool_offset!r}")
    return tuple(float(c) for c in v)


def _check_link_lengths(link_lengths) -> tuple[tuple[str, float], ...]:
    if link_lengths is None:
        return ()
    if not isinstance(link_lengths, Mapping):
        raise ValueError(f"link_lengths must be None or a mapping body name -> length, got {link_lengths!r}")
    out = []
    for k, v in link_lengths.items():
        if not isinstance(k, str) or not _finite_number(v) or v < 0:
            raise ValueError(f"link_lengths[{k!r}] must be a finite length >= 0, got {v!r}")
        out.append((k, float(v)))
    return tuple(sorted(out))


def _along(pos: np.ndarray, length: float, what: str) -> np.ndarray:
    """`length` along the direction of the MJCF offset `pos` (which must be nonzero)."""
    n = float(np.linalg.norm(pos))
    if n == 0.0:
        raise ValueError(f"{what} has a zero offset in the MJCF: no direction to set a length along")
    return np.asarray(pos, np.float64) * (length / n)


WRAPS = ("all", "first")


def load(name: str | os.PathLike = "planar3", limits: float | None = None,
         tip_site: str | None = None, wrap: str = "all",
         tool_offset: float | tuple[float, float, float] | None = None,
         link_lengths: Mapping[str, float] | None = None) -> Arm:
    """Compile an arm from a packaged model name or an MJCF path.

    tip_site: the site whose position / pose the arm reports; None takes
    the first of DEFAULT_SITES ("tip", "tool") that the model has.
    wrap: "all" (every joint without an MJCF range is continuous, wrapped
    into (-pi, pi]) or "first" (joint 1 only; joints 2.. unbounded).
    limits: None, or a positive float: joints 2.. clipped to +-limits (radians).
    A joint with an MJCF range is clipped to it unless `limits` overrides it.
    tool_offset: None (the MJCF as written), a float d (the site moved to
    distance d from its body's origin, along its MJCF offset: kuka_lwr's tool
    d metres along the flange z), or a 3-vector (the site's position in its
    body frame). link_lengths: {body name: l}, each body moved to distance l
    from its parent, along its MJCF offset (kuka_lwr: link2, link4, link6,
    flange are d1, d3, d5, d7). The resolved geometry is part of the Arm's
    identity: arms loaded with different offsets compare unequal.
    Raises ValueError naming a bad limits, wrap, tool_offset or link_lengths
    value, a missing site or body, or a non-hinge joint, before anything
    compiles in JAX.
    """
    if wrap not in WRAPS:
        raise ValueError(f"wrap must be one of {WRAPS}, got {wrap!r}")
    if limits is not None:
        if not _finite_number(limits) or limits <= 0:
            raise ValueError(f"limits must be None or a positive finite float, got {limits!r}")
        limits = float(limits)
    if tip_site is not None and not isinstance(tip_site, str):
        raise ValueError(f"tip_site must be None or a site name, got {tip_site!r}")
    tool_offset = _check_tool_offset(tool_offset)
    lengths = _check_link_lengths(link_lengths)
    source = _read_source(name)
    try:
        mj = mujoco.MjModel.from_xml_string(source)
    except Exception as e:  # mujoco raises a bare ValueError/Exception on bad XML
        raise ValueError(f"cannot compile MJCF {name!r}: {e}") from e

    jnames = tuple(mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
                   for j in range(mj.njnt))
    if mj.njnt == 0:
        raise ValueError(f"arm model {name!r} has no joints")
    for j in range(mj.njnt):
        if mj.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            kind = mujoco.mjtJoint(mj.jnt_type[j]).name
            raise ValueError(
                f"arm model {name!r}: joint {jnames[j]!r} is {kind}, only hinge joints are supported"
            )
    sites = tuple(mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_SITE, s) for s in range(mj.nsite))
    if tip_site is None:
        tip_site = next((s for s in DEFAULT_SITES if s in sites), None)
        if tip_site is None:
            raise ValueError(
                f"arm model {name!r} has no site named 'tip' or 'tool' (sites: {sites}); "
                "pass tip_site")
    tip_id = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, tip_site)
    if tip_id < 0:
        raise ValueError(f"arm model {name!r} has no site named {tip_site!r} (sites: {sites})")

    # geometry changes, applied to the compiled model before it goes to MJX
    for body, length in lengths:
        b = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, body)
        if b <= 0:
            bodies = tuple(mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, mj.nbody))
            raise ValueError(f"link_lengths: arm model {name!r} has no body {body!r} (bodies: {bodies})")
        mj.body_pos[b] = _along(mj.body_pos[b], length, f"link_lengths: body {body!r}")
    if isinstance(tool_offset, float):
        mj.site_pos[tip_id] = _along(mj.site_pos[tip_id], tool_offset, f"tool_offset: site {tip_site!r}")
    elif tool_offset is not None:
        mj.site_pos[tip_id] = tool_offset

    n = mj.njnt
    wraps, lower, upper = [], [], []
    for j in range(n):
        mj_limited = bool(mj.jnt_limited[j])
        if j == 0:
            w = not mj_limited
            lo, hi = (mj.jnt_range[j] if mj_limited else (-math.inf, math.inf))
        elif limits is not None:
            w, lo, hi = False, -limits, limits
        elif mj_limited:
            w, (lo, hi) = False, mj.jnt_range[j]
        else:
            w, lo, hi = wrap == "all", -math.inf, math.inf
        wraps.append(w)
        lower.append(float(lo))
        upper.append(float(hi))

    mx = mjx.put_model(mj, impl="jax")
    dx = mjx.make_data(mx, impl="jax")
    dtype = str(jnp.asarray(dx.qpos).dtype)
    return Arm(
        model=mx, data=dx, source=source, tip_site=tip_site, tip_id=int(tip_id),
        n_joints=n, joint_names=jnames, wraps=tuple(wraps), lower=tuple(lower),
        upper=tuple(upper), limits=limits, wrap=wrap,
        on_chain=tuple(j in _chain_joints(mj, tip_id) for j in range(n)),
        dtype=dtype, reach=_reach(mj, tip_id),
        geometry=tuple(float(c) for c in np.concatenate([mj.body_pos.ravel(), mj.site_pos.ravel()])),
    )


def select(pred, if_true: Arm, if_false: Arm) -> Arm:
    """The arm `if_true` where the (traced) boolean pred holds, else `if_false`.

    For a geometry change in the middle of a compiled run (a tool or link
    swapped at target k): both arms must come from one source, site and
    joint handling (they differ in tool_offset / link_lengths only).
    """
    if jax.tree_util.tree_structure(if_true) != jax.tree_util.tree_structure(if_false):
        raise ValueError(
            f"select needs two arms of one source, site and joint handling, got {if_true!r} and {if_false!r}")
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), if_true, if_false)


def keyframe(arm: Arm, name: str = "home") -> tuple[float, ...] | None:
    """The joint angles (rad) of the arm's MJCF keyframe `name`; None where it has none."""
    mj = mujoco.MjModel.from_xml_string(arm.source)
    k = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_KEY, name)
    return None if k < 0 else tuple(float(v) for v in mj.key_qpos[k])


def n_joints(arm: Arm) -> int:
    """Number of (hinge) joints = length of q."""
    return arm.n_joints


def reach_radius(arm: Arm) -> float:
    """Sum of link lengths (a Python float, for validating targets)."""
    return arm.reach


class Kinematics(NamedTuple):
    """The tip site in one configuration (world frame)."""

    pos: jax.Array  # (3,) site position
    rot: jax.Array  # (3, 3) site orientation: columns are the site's axes
    jac_pos: jax.Array  # (3, n) d pos / d q
    jac_rot: jax.Array  # (3, n) angular velocity per unit joint velocity


def check_q(arm: Arm, q) -> jax.Array:
    """q as an array of shape (n_joints,); ValueError naming the shape otherwise."""
    q = jnp.asarray(q)
    if q.shape != (arm.n_joints,):
        raise ValueError(
            f"q must have shape ({arm.n_joints},) for this arm (one configuration; vmap for "
            f"batches), got {q.shape}")
    return q


def arm_constant(fn=None, *, static_argnames=()):
    """jit `fn(arm, ...)` with a concrete Arm as a static argument (its numbers
    compile in as constants); an Arm whose leaves are traced (passed through an
    outer jit, or from `select`) runs `fn` inline in the caller's trace.

    Why: with the model as traced parameters, XLA's compile of a vmapped
    kuka_lwr kinematics pass did not finish in 4 minutes (2 busy CPU cores);
    with the model as constants it took 20-30 s.
    """
    if fn is None:
        return lambda f: arm_constant(f, static_argnames=static_argnames)
    static = jax.jit(fn, static_argnums=0, static_argnames=static_argnames)

    @functools.wraps(fn)
    def call(arm, *args, **kwargs):
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(arm))
        return fn(arm, *args, **kwargs) if traced else static(arm, *args, **kwargs)

    return call


def _kinematics(arm: Arm, q: jax.Array) -> Kinematics:
    """One mjx.kinematics pass: the tip site's position, orientation and Jacobians.

    For a hinge j with world axis a_j through anchor p_j, d pos / d q_j =
    a_j x (pos - p_j) and the site turns at angular velocity a_j per unit
    q_j (the geometric Jacobian, as mj_jacSite); joints not on the tip's
    chain have zero columns. Cheaper to compile than autodiff through the
    kinematics, and equal to it.
    """
    q = check_q(arm, q)
    d = arm.data.replace(qpos=q.astype(arm.data.qpos.dtype))
    d = mjx.kinematics(arm.model, d)
    pos = d.site_xpos[arm.tip_id]
    rot = d.site_xmat[arm.tip_id].reshape(3, 3)
    on = jnp.asarray(arm.on_chain)[:, None]
    jp = jnp.where(on, jnp.cross(d.xaxis, pos[None, :] - d.xanchor), 0.0)  # (n, 3)
    jr = jnp.where(on, d.xaxis, 0.0)
    return Kinematics(pos, rot, jp.T, jr.T)


kinematics = arm_constant(_kinematics)


@jax.jit
def fk(arm: Arm, q: jax.Array) -> jax.Array:
    """Tip site x-y position (2,) for joint angles q (the planar protocol)."""
    return _kinematics(arm, q).pos[:2]


@jax.jit
def jacobian(arm: Arm, q: jax.Array) -> jax.Array:
    """Exact d(x, y)/dq (2, n_joints) of the tip (rows of `kinematics`' jac_pos)."""
    return _kinematics(arm, q).jac_pos[:2]


@arm_constant
def position(arm: Arm, q: jax.Array) -> jax.Array:
    """Tip site position (3,) in the world frame."""
    return _kinematics(arm, q).pos


@arm_constant
def orientation(arm: Arm, q: jax.Array) -> jax.Array:
    """Tip site orientation (3, 3): rotation from the site frame to the world frame."""
    return _kinematics(arm, q).rot


def _check_ref(ref_R) -> jax.Array:
    ref_R = jnp.asarray(ref_R)
    if ref_R.shape != (3, 3):
        raise ValueError(f"ref_R must be a (3, 3) rotation matrix, got shape {ref_R.shape}")
    return ref_R


def _check_scale(rot_scale) -> jax.Array:
    rot_scale = jnp.asarray(rot_scale)
    if rot_scale.shape != ():
        raise ValueError(f"rot_scale must be a scalar (length units per radian), got shape {rot_scale.shape}")
    return rot_scale


def pose_of(pos: jax.Array, rot: jax.Array, ref_R: jax.Array, rot_scale) -> jax.Array:
    """The pose 6-vector [pos, rot_scale * log(ref_R^T rot)] of a known site frame."""
    ref_R, rot_scale = _check_ref(ref_R), _check_scale(rot_scale)
    r = so3.log(ref_R.T.astype(rot.dtype) @ rot)
    return jnp.concatenate([pos, rot_scale.astype(pos.dtype) * r])


@arm_constant
def pose(arm: Arm, q: jax.Array, ref_R: jax.Array, rot_scale) -> jax.Array:
    """Tip site pose (6,): position, then rot_scale * the rotation vector of
    the site orientation relative to ref_R (ref_R and rot_scale traced)."""
    k = _kinematics(arm, q)
    return pose_of(k.pos, k.rot, ref_R, rot_scale)


@arm_constant
def pose_jacobian(arm: Arm, q: jax.Array, ref_R: jax.Array, rot_scale) -> jax.Array:
    """Exact d pose / d q (6, n_joints).

    Position rows: jac_pos. Rotation rows: with r = log(ref_R^T R), a joint
    velocity turns the site at w = jac_rot dq in the world frame, i.e. at
    ref_R^T w in the reference frame, a left increment of ref_R^T R; so
    dr = log_jacobian(r) ref_R^T jac_rot dq (jlearn.worlds.pose.log_jacobian),
    times rot_scale.
    """
    k = _kinematics(arm, q)
    ref_R, rot_scale = _check_ref(ref_R).astype(k.rot.dtype), _check_scale(rot_scale)
    r = so3.log(ref_R.T @ k.rot)
    jr = rot_scale.astype(k.rot.dtype) * (so3.log_jacobian(r) @ ref_R.T @ k.jac_rot)
    return jnp.concatenate([k.jac_pos, jr], axis=0)


def add_noise(x: jax.Array, key: jax.Array, sigma) -> jax.Array:
    """The measurement noise model: x + N(0, sigma^2 I), independent per coordinate.

    For callers that already hold the true tip position (one MJX pass per
    movement); add_noise(fk(arm, q), key, sigma) == measure(arm, q, key, sigma).
    """
    x = jnp.asarray(x)
    return x + jnp.asarray(sigma, x.dtype) * jax.random.normal(key, x.shape, x.dtype)


@jax.jit
def measure(arm: Arm, q: jax.Array, key: jax.Array, sigma) -> jax.Array:
    """A measurement: tip position + N(0, sigma^2 I) (protocol, "The arm"); sigma traced."""
    return add_noise(fk(arm, q), key, sigma)


def add_pose_noise(pos: jax.Array, rot: jax.Array, key: jax.Array, sigma_p, sigma_r):
    """The pose noise model: (pos + N(0, sigma_p^2 I), exp(sigma_r n) rot), n ~ N(0, I3).

    Position and orientation noise are independent. The orientation is
    turned by a random rotation whose rotation vector has std sigma_r
    (radians) per world axis: an isotropic perturbation, the same in law
    as turning in the site frame; its angle has mean sigma_r sqrt(8/pi).
    """
    kp, kr = jax.random.split(key)
    pos = jnp.asarray(pos)
    n = jax.random.normal(kr, (3,), pos.dtype)
    turn = so3.exp(jnp.asarray(sigma_r, pos.dtype) * n)
    return add_noise(pos, kp, sigma_p), turn @ rot


@arm_constant
def measure_pose(arm: Arm, q: jax.Array, key: jax.Array, sigma_p, sigma_r,
                 ref_R: jax.Array, rot_scale) -> jax.Array:
    """A pose measurement (6,): pose_of(add_pose_noise(site frame)); sigmas traced."""
    k = _kinematics(arm, q)
    p, R = add_pose_noise(k.pos, k.rot, key, sigma_p, sigma_r)
    return pose_of(p, R, ref_R, rot_scale)


def orientation_of(x: jax.Array, ref_R: jax.Array, rot_scale) -> jax.Array:
    """The orientation (3, 3) that a pose 6-vector encodes: ref_R exp(x[3:] / rot_scale)."""
    x = jnp.asarray(x)
    ref_R, rot_scale = _check_ref(ref_R), _check_scale(rot_scale)
    return ref_R.astype(x.dtype) @ so3.exp(x[3:] / rot_scale.astype(x.dtype))


def pose_error(x: jax.Array, x_d: jax.Array, rot_scale):
    """(position error, angle error) between two pose 6-vectors of one reference.

    |p - p_d| in length units, and the angle (radians, [0, pi]) of the
    rotation between the two orientations, exp(r/s)^T exp(r_d/s) (the
    reference cancels). Each has its own tolerance.
    """
    x, x_d = jnp.asarray(x), jnp.asarray(x_d)
    if x.shape[-1:] != (6,) or x_d.shape[-1:] != (6,):
        raise ValueError(f"pose_error takes pose 6-vectors, got shapes {x.shape} and {x_d.shape}")
    s = _check_scale(rot_scale).astype(x.dtype)
    dp = jnp.linalg.norm(x[:3] - x_d[:3])
    ang = so3.relative_angle(so3.exp(x[3:] / s), so3.exp(x_d[3:] / s))
    return dp, ang


@jax.jit
def wrap(arm: Arm, q: jax.Array) -> jax.Array:
    """Continuous joints wrapped into (-pi, pi]; the others clipped to their bounds."""
    q = jnp.asarray(q)
    two_pi = 2 * jnp.pi
    w = jnp.pi - jnp.mod(jnp.pi - q, two_pi)  # in (-pi, pi] up to rounding
    w = jnp.where(w <= -jnp.pi, w + two_pi, w)
    w = jnp.where((q > -jnp.pi) & (q <= jnp.pi), q, w)  # in range: exactly unchanged
    lo = jnp.asarray(arm.lower, q.dtype)
    hi = jnp.asarray(arm.upper, q.dtype)
    return jnp.where(jnp.asarray(arm.wraps), w, jnp.clip(q, lo, hi))
