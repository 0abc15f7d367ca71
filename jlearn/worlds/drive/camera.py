"""The car's pinhole camera: ground-to-image homography and rendering of the ground texture.

drive-design.md, "World": height 0.20 m, pitched down 20 degrees, 90 degrees
horizontal field of view, 128 x 128 grey, bilinear sampling of the ground texture
through the homography, optional supersampling, sky above the horizon.

Frames: world x east, y north, z up; the car pose (x, y, yaw) is its rear axle; the
camera sits ``forward`` metres ahead of it. Camera axes (OpenCV): x right, y down,
z along the optical axis. Image pixel (u, v) = (column, row), pixel centres at
integers, principal point at the image centre.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Static camera parameters; validated before anything compiles."""

    height: float = 0.20  # m above the ground
    pitch_deg: float = 20.0  # optical axis below the horizontal
    hfov_deg: float = 90.0  # horizontal field of view (square pixels, square image)
    size: int = 128  # output image is size x size
    supersample: int = 1  # samples per pixel along each axis, averaged
    sky: float = 190.0  # grey level above the horizon
    forward: float = 0.10  # m, camera ahead of the car's reference point

    def __post_init__(self):
        if not (isinstance(self.height, (int, float)) and self.height > 0):
            raise ValueError(f"CameraConfig.height must be > 0 m, got {self.height!r}")
        if not (isinstance(self.pitch_deg, (int, float)) and 0 < self.pitch_deg < 90):
            raise ValueError(
                f"CameraConfig.pitch_deg must be in (0, 90) degrees, got {self.pitch_deg!r}")
        if not (isinstance(self.hfov_deg, (int, float)) and 0 < self.hfov_deg < 170):
            raise ValueError(
                f"CameraConfig.hfov_deg must be in (0, 170) degrees, got {self.hfov_deg!r}")
        if not (isinstance(self.size, int) and self.size >= 8):
            raise ValueError(f"CameraConfig.size must be an int >= 8, got {self.size!r}")
        if not (isinstance(self.supersample, int) and self.supersample >= 1):
            raise ValueError(
                f"CameraConfig.supersample must be an int >= 1, got {self.supersample!r}")
        if not (isinstance(self.sky, (int, float)) and 0 <= self.sky <= 255):
            raise ValueError(f"CameraConfig.sky must be a grey level in [0, 255], got {self.sky!r}")
        if not (isinstance(self.forward, (int, float)) and math.isfinite(self.forward)):
            raise ValueError(f"CameraConfig.forward must be a finite number, got {self.forward!r}")

    @property
    def focal_px(self) -> float:
        """Focal length in pixels: (size / 2) / tan(hfov / 2)."""
        return (self.size / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def horizon_row(self) -> float:
        """Image row of the horizon: c - f tan(pitch) (rows above it see sky)."""
        return (self.size - 1) / 2 - self.focal_px * math.tan(math.radians(self.pitch_deg))


class View(NamedTuple):
    """Per-world camera parameters, traced so that one compiled render serves every world.

    d_height (m) and d_pitch_deg are added to the config's mounting height and pitch;
    gain, offset (grey levels) and gamma set the frame's lighting and contrast
    (:func:`lighting`). :func:`neutral_view` leaves the frame as the config renders it.
    """

    d_height: jnp.ndarray
    d_pitch_deg: jnp.ndarray
    gain: jnp.ndarray
    offset: jnp.ndarray
    gamma: jnp.ndarray


def neutral_view(dtype=None) -> View:
    """No mounting jitter, unit gain, zero offset, gamma 1."""
    z, o = jnp.zeros((), dtype), jnp.ones((), dtype)
    return View(z, z, o, z, o)


def lighting(view: View, img, xp=jnp):
    """Grey levels after the frame's lighting: clip(gain 255 (x / 255)^gamma + offset, 0, 255).

    Written as gain x (x / 255)^(gamma - 1) so that gamma = 1 leaves x exactly; x = 0
    stays 0 for any gamma.
    """
    x = img
    pos = x > 0
    base = xp.where(pos, x, 255.0) / 255.0
    y = view.gain * x * xp.where(pos, base ** (view.gamma - 1.0), 0.0) + view.offset
    return xp.clip(y, 0.0, 255.0)


# Float32 products at full precision: a GPU's default (TF32, 10 mantissa bits) moves texture
# coordinates of about 1000 px by a pixel and the grey levels by several.
HIGHEST = jax.lax.Precision.HIGHEST


def _mm(xp, a, b):
    """a @ b; with xp = jnp at HIGHEST precision (NumPy computes in full precision)."""
    return a @ b if xp is np else jnp.matmul(a, b, precision=HIGHEST)


def _intrinsics_inv(cam: CameraConfig, xp):
    f = cam.focal_px
    c = (cam.size - 1) / 2
    return xp.array([[1 / f, 0.0, -c / f], [0.0, 1 / f, -c / f], [0.0, 0.0, 1.0]])


def _image_to_world(cam: CameraConfig, pose, xp, view: View | None = None):
    """3 x 3 map of homogeneous image pixels to homogeneous ground metres.

    A pixel's ray d = R^T K^-1 (u, v, 1) from the camera centre C meets z = 0 at
    C + (h / -d_z) d, i.e. (h d_x - C_x d_z, h d_y - C_y d_z, -d_z) up to scale; the
    third coordinate is > 0 exactly for rays below the horizon (not normalised, so
    its sign tells ground from sky). ``view`` adds its height and pitch jitter.
    """
    x, y, yaw = pose[0], pose[1], pose[2]
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    p = math.radians(cam.pitch_deg)
    cp, sp = math.cos(p), math.sin(p)
    h = cam.height
    if view is not None:
        # cos and sin of (pitch + d) by the addition formulas: d = 0 gives the same numbers
        dp = view.d_pitch_deg * (math.pi / 180)
        cd, sd = xp.cos(dp), xp.sin(dp)
        cp, sp = cp * cd - sp * sd, sp * cd + cp * sd
        h = h + view.d_height
    zero = 0.0 * cy
    fwd = xp.stack([cy, sy, zero])
    left = xp.stack([-sy, cy, zero])
    up = xp.stack([zero, zero, zero + 1.0])
    z_c = cp * fwd - sp * up
    x_c = -left
    y_c = -sp * fwd - cp * up
    rt = xp.stack([x_c, y_c, z_c], axis=1)  # columns: camera axes in world = R^T
    cxw = x + cam.forward * cy
    cyw = y + cam.forward * sy
    lift = xp.stack([xp.stack([zero + h, zero, -cxw]),
                     xp.stack([zero, zero + h, -cyw]),
                     xp.stack([zero, zero, zero - 1.0])])
    return _mm(xp, _mm(xp, lift, rt), _intrinsics_inv(cam, xp))


def homography(cam: CameraConfig, pose, ground, xp=jnp, view: View | None = None):
    """Image pixel (u, v, 1) -> ground texture pixel (homogeneous) for the car at ``pose``.

    ``ground`` is a :class:`~jlearn.worlds.drive.track.Ground` or its ``meta``. The third
    homogeneous coordinate is > 0 below the horizon (see :func:`_image_to_world`).
    ``xp=np`` gives a float64 NumPy matrix (for OpenCV). ``view``: mounting jitter.
    """
    k = ground.px_per_m
    x0, y1 = ground.origin[0], ground.origin[1]
    a = xp.asarray([[k, 0.0, -x0 * k - 0.5], [0.0, -k, y1 * k - 0.5], [0.0, 0.0, 1.0]])
    return _mm(xp, a, _image_to_world(cam, pose, xp, view))


def _sample_grid(cam: CameraConfig, dtype):
    """Homogeneous pixel coordinates of the (supersampled) sample points, (3, n*n)."""
    k = cam.supersample
    n = cam.size * k
    g = (jnp.arange(n, dtype=dtype) + 0.5) / k - 0.5  # sub-pixel centres in image pixels
    u, v = jnp.meshgrid(g, g)
    return jnp.stack([u.ravel(), v.ravel(), jnp.ones(n * n, dtype)])


def render(cam: CameraConfig, ground_image, ground_meta, pose, view: View | None = None):
    """Camera image (size, size) of grey levels 0-255 (dtype of ``ground_image``).

    Bilinear sampling of the texture through :func:`homography`, the ground beyond the
    texture at ``ground_meta.fill``, ``cam.sky`` above the horizon, ``supersample``^2
    samples averaged per pixel. Pure and jittable; vmap over ``pose`` to render many
    cars from one shared texture, or over (texture, meta, pose, view) for many worlds.
    ``view`` (traced): mounting jitter, then :func:`lighting` of the averaged frame;
    None renders the config's camera as it is. An integer texture (the drawn worlds'
    uint8) is read as it is stored and only the taps are converted, so a frame touches
    4 x size^2 texels of it, never the whole texture.
    """
    img = jnp.asarray(ground_image)
    dtype = img.dtype if jnp.issubdtype(img.dtype, jnp.floating) else jnp.float32
    hgt, wid = img.shape
    pose = jnp.asarray(pose, dtype) if not isinstance(pose, tuple) else jnp.stack(
        [jnp.asarray(p, dtype) for p in pose])
    if view is not None:
        view = View(*(jnp.asarray(v, dtype) for v in view))
    hm = homography(cam, pose, ground_meta, view=view).astype(dtype)
    q = jnp.matmul(hm, _sample_grid(cam, dtype), precision=HIGHEST)
    w = q[2]
    sky = w <= 0
    w_safe = jnp.where(sky, 1.0, w)
    big = jnp.asarray(4.0 * (hgt + wid), dtype)
    tu = jnp.clip(q[0] / w_safe, -big, big)
    tv = jnp.clip(q[1] / w_safe, -big, big)
    u0 = jnp.floor(tu)
    v0 = jnp.floor(tv)
    fu = tu - u0
    fv = tv - v0
    u0 = u0.astype(jnp.int32)
    v0 = v0.astype(jnp.int32)
    flat = img.ravel()
    fill = jnp.asarray(ground_meta.fill, dtype)

    def tap(du, dv):
        uu, vv = u0 + du, v0 + dv
        inside = (uu >= 0) & (uu < wid) & (vv >= 0) & (vv < hgt)
        val = flat[jnp.clip(vv, 0, hgt - 1) * wid + jnp.clip(uu, 0, wid - 1)].astype(dtype)
        return jnp.where(inside, val, fill)

    out = ((1 - fu) * (1 - fv) * tap(0, 0) + fu * (1 - fv) * tap(1, 0)
           + (1 - fu) * fv * tap(0, 1) + fu * fv * tap(1, 1))
    out = jnp.where(sky, jnp.asarray(cam.sky, dtype), out)
    k, n = cam.supersample, cam.size
    out = out.reshape(n, k, n, k).mean(axis=(1, 3))
    return out if view is None else lighting(view, out)


def render_cv(cam: CameraConfig, ground, pose, view: View | None = None) -> np.ndarray:
    """Reference rendering with OpenCV ``warpPerspective`` (bilinear, constant border), float64.

    Same geometry as :func:`render`: at ``supersample`` k the view is warped at k times
    the size and averaged over k x k blocks; sky where the ray points above the horizon.
    ``view``: a camera moved by its jitter, then :func:`lighting` in float64.
    """
    if view is not None:
        view = View(*(float(v) for v in view))
        cam = dataclasses.replace(cam, height=cam.height + view.d_height,
                                  pitch_deg=cam.pitch_deg + view.d_pitch_deg)
    k, n = cam.supersample, cam.size
    hm = homography(cam, np.asarray(pose, float), ground, xp=np)
    scale = np.array([[1 / k, 0, 0.5 / k - 0.5], [0, 1 / k, 0.5 / k - 0.5], [0, 0, 1.0]])
    hk = hm @ scale
    src = np.asarray(ground.image, np.float32)
    warped = cv2.warpPerspective(src, hk, (n * k, n * k),
                                 flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=float(ground.fill))
    g = np.arange(n * k)
    u, v = np.meshgrid(g, g)
    w = hk[2, 0] * u + hk[2, 1] * v + hk[2, 2]
    warped = np.where(w <= 0, cam.sky, warped.astype(np.float64))
    out = warped.reshape(n, k, n, k).mean(axis=(1, 3))
    return out if view is None else lighting(view, out, xp=np)
