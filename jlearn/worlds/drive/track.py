"""Track layouts from square tiles, their centreline, ground textures and lane lookup.

A circuit is a sequence of tiles (drive-design.md, "World"): straight ``S``, left
corner ``L`` or right corner ``R``. The centreline enters each tile at the middle of
one edge and leaves at the middle of the opposite (straight) or an adjacent edge
(corner: a quarter circle of radius ``tile_size / 2`` about the tile's inner corner).
World coordinates are metres, x east, y north, yaw counter-clockwise from east.

Layouts are static configuration; :func:`build` samples the centreline into a
:class:`Track` of arrays (a pytree shared by every car); :func:`texture` draws the
ground with OpenCV in a :class:`Look` (ground, road, lines) with :class:`Markers`
(named presets in :data:`LOOKS`, :data:`MARKERS`); :func:`locate` is the jittable
nearest-point lookup.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import cv2
import jax.numpy as jnp
import numpy as np

KINDS = ("S", "L", "R")
HEADINGS = {"E": (1, 0), "N": (0, 1), "W": (-1, 0), "S": (0, -1)}
_HEADING_NAMES = {v: k for k, v in HEADINGS.items()}


def _turn(h: tuple[int, int], kind: str) -> tuple[int, int]:
    """Exit heading of a tile entered with grid heading ``h``."""
    if kind == "L":
        return (-h[1], h[0])
    if kind == "R":
        return (h[1], -h[0])
    return h


@dataclasses.dataclass(frozen=True)
class Layout:
    """A closed circuit of tiles, traversed from ``start`` (col, row) entering with ``heading``.

    Tile (col, row) covers [col, col+1] x [row, row+1] tile sizes. The walk must come
    back to the start tile with the start heading and visit no tile twice.
    """

    tiles: tuple[str, ...] = ("S", "R", "S", "R", "S", "R", "S", "R")
    tile_size: float = 1.0
    lane_width: float = 0.5
    start: tuple[int, int] = (1, 0)
    heading: str = "W"

    def __post_init__(self):
        tiles = tuple(self.tiles) if not isinstance(self.tiles, str) else tuple(self.tiles)
        object.__setattr__(self, "tiles", tiles)
        object.__setattr__(self, "start", tuple(int(v) for v in self.start))
        if len(tiles) < 4:
            raise ValueError(f"Layout.tiles needs at least 4 tiles to close, got {tiles!r}")
        for i, k in enumerate(tiles):
            if k not in KINDS:
                raise ValueError(
                    f"Layout.tiles[{i}] is an unknown tile kind {k!r} (known: S, L, R)")
        if not self.tile_size > 0:
            raise ValueError(f"Layout.tile_size must be > 0, got {self.tile_size!r}")
        if not 0 < self.lane_width < self.tile_size:
            raise ValueError(
                f"Layout.lane_width must be in (0, tile_size={self.tile_size}), "
                f"got {self.lane_width!r}")
        if self.heading not in HEADINGS:
            raise ValueError(f"Layout.heading must be one of E, N, W, S, got {self.heading!r}")
        if len(self.start) != 2:
            raise ValueError(f"Layout.start must be (col, row), got {self.start!r}")
        cells, headings = self._walk()
        if len(set(cells)) != len(cells):
            seen, dup = set(), None
            for c in cells:
                if c in seen:
                    dup = c
                    break
                seen.add(c)
            raise ValueError(f"Layout.tiles visit tile {dup} twice: the circuit crosses itself")
        end = (cells[-1][0] + headings[-1][0], cells[-1][1] + headings[-1][1])
        if end != self.start or headings[-1] != HEADINGS[self.heading]:
            raise ValueError(
                f"Layout.tiles do not close the circuit: the walk ends entering tile {end} "
                f"heading {_HEADING_NAMES[headings[-1]]}, not the start {self.start} "
                f"heading {self.heading}")

    def _walk(self):
        """Cells in travel order and the heading on leaving each one."""
        c, h = self.start, HEADINGS[self.heading]
        cells, exits = [], []
        for k in self.tiles:
            cells.append(c)
            h = _turn(h, k)
            exits.append(h)
            c = (c[0] + h[0], c[1] + h[1])
        return cells, exits

    def cells(self) -> tuple[tuple[int, int], ...]:
        """The (col, row) of each tile in travel order."""
        return tuple(self._walk()[0])

    def reversed(self) -> "Layout":
        """The same circuit driven the other way round, starting on the same tile."""
        swap = {"S": "S", "L": "R", "R": "L"}
        cells, exits = self._walk()
        h = exits[0]
        tiles = (swap[self.tiles[0]],) + tuple(swap[k] for k in self.tiles[:0:-1])
        return dataclasses.replace(
            self, tiles=tiles, heading=_HEADING_NAMES[(-h[0], -h[1])])


class Track(NamedTuple):
    """A sampled closed centreline (arclength-uniform, metres); a pytree of arrays.

    ``corner[k]`` is the index (0, 1, ... in travel order) of the corner tile point k
    lies on, -1 on straights; ``curvature`` is signed (+ left); ``extent`` is the tile
    area (xmin, xmax, ymin, ymax), the order matplotlib's ``imshow(extent=)`` takes.
    """

    points: jnp.ndarray  # (P, 2)
    tangents: jnp.ndarray  # (P, 2) unit
    s: jnp.ndarray  # (P,) arclength of each point, s[0] = 0
    length: jnp.ndarray  # () total length
    corner: jnp.ndarray  # (P,) int32
    curvature: jnp.ndarray  # (P,)
    half_width: jnp.ndarray  # () lane_width / 2
    tile_size: jnp.ndarray  # ()
    extent: jnp.ndarray  # (4,)


def _segments(lay: Layout):
    """Analytic pieces: (entry point, entry heading unit, kind, length) per tile."""
    ts = lay.tile_size
    cells, exits = lay._walk()
    h = np.array(HEADINGS[lay.heading], float)
    out = []
    for cell, k, ex in zip(cells, lay.tiles, exits):
        centre = (np.array(cell, float) + 0.5) * ts
        entry = centre - h * ts / 2
        length = ts if k == "S" else 0.5 * math.pi * ts / 2
        out.append((entry, h.copy(), k, length))
        h = np.array(ex, float)
    return out


def build(lay: Layout, n_points: int = 2048) -> Track:
    """Sample the layout's centreline at ``n_points`` arclength-uniform points.

    The default count is fixed so that tracks of different layouts share shapes.
    """
    if int(n_points) < 16:
        raise ValueError(f"build: n_points must be >= 16, got {n_points!r}")
    segs = _segments(lay)
    lengths = np.array([s[3] for s in segs])
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    total = float(lengths.sum())
    s = np.arange(n_points) * total / n_points
    seg = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(segs) - 1)
    u = s - starts[seg]
    pts = np.zeros((n_points, 2))
    tan = np.zeros((n_points, 2))
    curv = np.zeros(n_points)
    corner_id = np.cumsum([k != "S" for _, _, k, _ in segs]) - 1
    corner = np.full(n_points, -1, np.int32)
    r = lay.tile_size / 2
    for i, (entry, h, k, _) in enumerate(segs):
        m = seg == i
        if not m.any():
            continue
        ui = u[m]
        if k == "S":
            pts[m] = entry + ui[:, None] * h
            tan[m] = h
            continue
        sign = 1.0 if k == "L" else -1.0
        normal = sign * np.array([-h[1], h[0]])  # towards the arc centre
        c = entry + r * normal
        th0 = math.atan2(entry[1] - c[1], entry[0] - c[0])
        th = th0 + sign * ui / r
        pts[m] = c + r * np.stack([np.cos(th), np.sin(th)], -1)
        tan[m] = sign * np.stack([-np.sin(th), np.cos(th)], -1)
        curv[m] = sign / r
        corner[m] = corner_id[i]
    cells = np.array(lay._walk()[0], float)
    ts = lay.tile_size
    extent = np.array([cells[:, 0].min() * ts, (cells[:, 0].max() + 1) * ts,
                       cells[:, 1].min() * ts, (cells[:, 1].max() + 1) * ts])
    f = jnp.asarray
    return Track(points=f(pts), tangents=f(tan), s=f(s), length=f(total),
                 corner=jnp.asarray(corner, jnp.int32), curvature=f(curv),
                 half_width=f(lay.lane_width / 2), tile_size=f(float(ts)), extent=f(extent))


def corner_ends(trk: Track, max_corners: int = 32) -> np.ndarray:
    """(max_corners,) arclength just past the last sample of each corner, in travel order
    (one sample spacing beyond it, wrapped); NaN in the slots of absent corners."""
    cid = np.asarray(trk.corner)
    s = np.asarray(trk.s, float)
    length = float(trk.length)
    ends = np.flatnonzero((cid >= 0) & (np.roll(cid, -1) != cid))
    if ends.size > max_corners:
        raise ValueError(f"corner_ends: a track with {ends.size} corners exceeds "
                         f"max_corners={max_corners}")
    out = np.full(max_corners, np.nan)
    for i in ends:
        out[cid[i]] = (s[i] + length / cid.size) % length
    return out


def n_corners(trk: Track) -> int:
    """Number of corner tiles (Python int; not for use under jit)."""
    return int(np.max(np.asarray(trk.corner))) + 1


def locate(trk: Track, xy) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Signed cross-track error (m, + left of the direction of travel), arclength s, nearest index.

    Nearest sample by brute force (fixed shape, jittable, vmappable over ``xy``), then
    the offset is projected on that sample's tangent and normal (exact to
    O(spacing^2 * curvature)); on an arc the along-track part is divided by
    1 - curvature * cross so that s is the centreline arclength of the foot point.
    """
    xy = jnp.asarray(xy, trk.points.dtype)
    d = trk.points - xy
    idx = jnp.argmin(jnp.sum(d * d, axis=-1))
    t = trk.tangents[idx]
    r = xy - trk.points[idx]
    cross = t[0] * r[1] - t[1] * r[0]
    # along-track offset at the car's distance from the arc centre, scaled to the centreline
    scale = jnp.maximum(1.0 - trk.curvature[idx] * cross, 0.1)
    s = jnp.mod(trk.s[idx] + (t[0] * r[0] + t[1] * r[1]) / scale, trk.length)
    return cross, s, idx


def point_at(trk: Track, s) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Centreline point and unit tangent at arclength ``s`` (wrapped), linear between samples."""
    p = trk.points.shape[0]
    ds = trk.length / p
    q = jnp.mod(s, trk.length) / ds
    i0 = jnp.floor(q).astype(jnp.int32) % p
    i1 = (i0 + 1) % p
    a = q - jnp.floor(q)
    pt = (1 - a) * trk.points[i0] + a * trk.points[i1]
    tg = (1 - a) * trk.tangents[i0] + a * trk.tangents[i1]
    return pt, tg / jnp.linalg.norm(tg)


def pose_at(trk: Track, s, offset=0.0) -> jnp.ndarray:
    """Pose (x, y, yaw) on the centreline at arclength ``s``, shifted ``offset`` m to the left."""
    pt, tg = point_at(trk, s)
    n = jnp.stack([-tg[1], tg[0]])
    xy = pt + offset * n
    return jnp.stack([xy[0], xy[1], jnp.arctan2(tg[1], tg[0])])


# Named layouts. "chapter": a 6 x 6 m rectangle with four right corners (clockwise),
# as the chapter's Fig. 7 circuit of four corners (six corners = 1.5 laps).
layouts: dict[str, Layout] = {
    "chapter": Layout(tiles=tuple("SSSR" + "SSSSR" * 3 + "S"), start=(3, 0), heading="W"),
    # 3 x 3 m, four corners, 7.1 m a lap: fast runs (CI).
    "small": Layout(tiles=tuple("SRSRSRSR"), start=(1, 0), heading="W"),
    # 6 x 6 m with a notch: five right corners and one left (an S-bend).
    "notch": Layout(tiles=tuple("SSSRSSSSRSRLSSRSSSRS"), start=(3, 0), heading="W"),
    # 5 x 5 m with two U-turns (corners back to back) and two left corners.
    "hairpin": Layout(tiles=tuple("SSSRSSSRRSLSLSRRSSSR"), start=(3, 0), heading="W"),
}


class Ground(NamedTuple):
    """Top-down ground texture. Pixel (col u, row v) has its centre at world
    x = origin[0] + (u + 0.5) / px_per_m, y = origin[1] - (v + 0.5) / px_per_m;
    ``fill`` is the grey level of the ground beyond the image."""

    image: np.ndarray  # (H, W) uint8
    px_per_m: float
    origin: tuple[float, float]  # world (x, y) of the image's top-left corner
    fill: float

    @property
    def meta(self) -> "GroundMeta":
        return GroundMeta(float(self.px_per_m), tuple(map(float, self.origin)), float(self.fill))

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(left, right, bottom, top) in metres for ``imshow(image, extent=...)``."""
        h, w = self.image.shape
        x0, y1 = self.origin
        return (x0, x0 + w / self.px_per_m, y1 - h / self.px_per_m, y1)


class GroundMeta(NamedTuple):
    """What a renderer needs besides the pixels (see :class:`Ground`)."""

    px_per_m: float
    origin: tuple[float, float]
    fill: float


def world_to_pixel(meta, xy) -> np.ndarray:
    """World metres (..., 2) -> texture pixel coordinates (u, v), pixel centres at integers."""
    xy = np.asarray(xy, float)
    u = (xy[..., 0] - meta.origin[0]) * meta.px_per_m - 0.5
    v = (meta.origin[1] - xy[..., 1]) * meta.px_per_m - 0.5
    return np.stack([u, v], -1)


def world_to_pixel_matrix(meta) -> np.ndarray:
    """3 x 3 affine map of homogeneous world (x, y, 1) to texture pixels (u, v, 1)."""
    k = meta.px_per_m
    return np.array([[k, 0.0, -meta.origin[0] * k - 0.5],
                     [0.0, -k, meta.origin[1] * k - 0.5],
                     [0.0, 0.0, 1.0]])


def _noise(rng, shape, sigma_px):
    """Zero-mean unit-std Gaussian-blurred noise."""
    n = rng.standard_normal(shape).astype(np.float32)
    if sigma_px > 0:
        n = cv2.GaussianBlur(n, (0, 0), sigma_px)
    return n / max(float(n.std()), 1e-6)


def _blotches(rng, shape, scale_px):
    """Smooth low-frequency field (unit std) of feature size ``scale_px``."""
    h, w = shape
    sh = (max(2, int(h / scale_px) + 2), max(2, int(w / scale_px) + 2))
    n = rng.standard_normal(sh).astype(np.float32)
    n = cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC)
    return n / max(float(n.std()), 1e-6)


def _mask(h, w, draw) -> np.ndarray:
    """Anti-aliased coverage in [0, 1] of what ``draw(mask8)`` paints (OpenCV AA needs uint8)."""
    m = np.zeros((h, w), np.uint8)
    draw(m)
    return m.astype(np.float32) / 255.0


def _fixed(pts_px, shift=4):
    return np.round(pts_px * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)


def _polyline_mask(h, w, pts_px, thickness_px, closed=True):
    return _mask(h, w, lambda m: cv2.polylines(
        m, [_fixed(pts_px)], closed, 255, max(1, int(round(thickness_px))), cv2.LINE_AA, 4))


def _blend(img, alpha, value):
    return img * (1 - alpha) + value * alpha


@dataclasses.dataclass(frozen=True)
class Look:
    """How the ground and the road look (drive-design.md, "World"); grey levels 0-255.

    ``ground``: ``"carpet"`` (fine pile noise, soft blotches, a seam every tile) or
    ``"grass"`` (fine and coarse noise, blotches). ``road``: ``"dark"`` (a lane-wide band
    of ``road_level`` with fine noise, optional white edge lines) or ``"gravel"`` (a light
    band whose edges wander by ``edge_wander`` m). ``markers``: whether road-side
    markers are drawn. Amplitudes are standard deviations in grey levels. The ground
    beyond the texture is at ``ground_level``.
    """

    ground: str = "carpet"
    ground_level: float = 110.0
    ground_noise: float = 9.0
    ground_coarse: float = 0.0  # grass only: noise of ~3 px grain
    ground_blotch: float = 6.0
    seam: float = 14.0  # carpet only: darkening of the tile seams
    road: str = "dark"
    road_level: float = 62.0
    road_noise: float = 5.0
    road_blotch: float = 0.0  # gravel only
    edge_wander: float = 0.0  # gravel only, m
    lines: bool = True  # dark road only: white edge lines
    line_level: float = 225.0
    markers: bool = True

    def __post_init__(self):
        if self.ground not in ("carpet", "grass"):
            raise ValueError(f"Look.ground must be 'carpet' or 'grass', got {self.ground!r}")
        if self.road not in ("dark", "gravel"):
            raise ValueError(f"Look.road must be 'dark' or 'gravel', got {self.road!r}")
        for name in ("ground_level", "road_level", "line_level"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 255):
                raise ValueError(f"Look.{name} must be a grey level in [0, 255], got {v!r}")
        for name in ("ground_noise", "ground_coarse", "ground_blotch", "seam", "road_noise",
                     "road_blotch", "edge_wander"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"Look.{name} must be a finite number >= 0, got {v!r}")


@dataclasses.dataclass(frozen=True)
class Markers:
    """Road-side markers on both sides of the road, one pair every ``spacing`` m.

    ``kind``: ``"block"`` (rectangles ``size`` m long, 6 cm wide), ``"disc"`` (discs of
    radius ``size``) or ``"none"``; ``gap``: m between the road edge and the marker.
    """

    kind: str = "block"
    spacing: float = 0.25
    size: float = 0.10
    level: float = 235.0
    gap: float = 0.03

    def __post_init__(self):
        if self.kind not in ("block", "disc", "none"):
            raise ValueError(
                f"Markers.kind must be 'block', 'disc' or 'none', got {self.kind!r}")
        for name in ("spacing", "size", "gap"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"Markers.{name} must be > 0, got {v!r}")
        if not (isinstance(self.level, (int, float)) and 0 <= self.level <= 255):
            raise ValueError(f"Markers.level must be a grey level in [0, 255], got {self.level!r}")

    def reach(self) -> float:
        """How far (m) beyond the road edge the markers extend."""
        if self.kind == "none":
            return 0.0
        return self.gap + (0.06 if self.kind == "block" else 2 * self.size)


# Named looks: "indoor" (the chapter's carpet circuit), "outdoor" (gravel between
# grass, no lines or markers), "asphalt" (a dark road with edge lines on grass).
LOOKS: dict[str, Look] = {
    "indoor": Look(),
    "outdoor": Look(ground="grass", ground_level=85.0, ground_noise=22.0, ground_coarse=12.0,
                    ground_blotch=10.0, seam=0.0, road="gravel", road_level=150.0,
                    road_noise=16.0, road_blotch=8.0, edge_wander=0.025, lines=False,
                    markers=False),
    "asphalt": Look(ground="grass", ground_level=95.0, ground_noise=18.0, ground_coarse=10.0,
                    ground_blotch=10.0, seam=0.0, road="dark", road_level=55.0, road_noise=7.0,
                    lines=True, line_level=215.0, markers=True),
}
# Named markers: "a" white kerb blocks every 25 cm, "b" (the changed markers) dark discs
# every 40 cm, "none".
MARKERS: dict[str, Markers] = {
    "a": Markers(),
    "b": Markers(kind="disc", spacing=0.40, size=0.035, level=20.0, gap=0.06),
    "none": Markers(kind="none"),
}


def texture(trk: Track, look="indoor", markers="a", px_per_m: float = 200.0,
            seed: int = 0, margin: float = 2.0, line_width: float = 0.03,
            size_m: tuple[float, float] | None = None) -> Ground:
    """Draw the ground (drive-design.md, "World") with OpenCV; a uint8 grey image.

    ``look``: a :class:`Look` or a name in :data:`LOOKS` (``"indoor"``: carpet tiles, a
    dark road of the lane width with white edge lines and road-side markers;
    ``"outdoor"``: a light gravel road with ragged edges between grass-like borders, no
    lines or markers). ``markers``: a :class:`Markers` or a name in :data:`MARKERS`
    (``"a"`` white kerb blocks, ``"b"`` dark discs at another spacing, the changed
    markers, ``"none"``). ``margin`` metres of ground surround the tile area so that the
    camera sees ground, not the border. ``size_m`` (width, height) fixes the image to
    that many metres from the top-left corner of the margin (for textures of one shape
    across layouts); it must hold the tile area and its margin.
    """
    if isinstance(look, str):
        if look not in LOOKS:
            raise ValueError(f"texture: look must be a Look or one of {sorted(LOOKS)}, "
                             f"got {look!r}")
        look = LOOKS[look]
    if not isinstance(look, Look):
        raise ValueError(f"texture: look must be a Look or a name, got {look!r}")
    if isinstance(markers, str):
        if markers not in MARKERS:
            raise ValueError(f"texture: markers must be a Markers or one of {sorted(MARKERS)}, "
                             f"got {markers!r}")
        markers = MARKERS[markers]
    if not isinstance(markers, Markers):
        raise ValueError(f"texture: markers must be a Markers or a name, got {markers!r}")
    if not px_per_m > 0:
        raise ValueError(f"texture: px_per_m must be > 0, got {px_per_m!r}")
    rng = np.random.default_rng(seed)
    ext = np.asarray(trk.extent, float)
    x0, y1 = ext[0] - margin, ext[3] + margin
    need = (ext[1] - ext[0] + 2 * margin, ext[3] - ext[2] + 2 * margin)
    if size_m is not None:
        if len(size_m) != 2 or size_m[0] < need[0] - 1e-9 or size_m[1] < need[1] - 1e-9:
            raise ValueError(f"texture: size_m={size_m!r} does not hold the track and its "
                             f"margin, {need[0]:g} x {need[1]:g} m")
        need = (float(size_m[0]), float(size_m[1]))
    w = int(math.ceil(need[0] * px_per_m))
    h = int(math.ceil(need[1] * px_per_m))
    pts = np.asarray(trk.points, float)
    tan = np.asarray(trk.tangents, float)
    nrm = np.stack([-tan[:, 1], tan[:, 0]], -1)
    hw = float(trk.half_width)
    ts = float(trk.tile_size)
    meta = GroundMeta(float(px_per_m), (float(x0), float(y1)), 0.0)
    px = lambda xy: world_to_pixel(meta, xy)  # noqa: E731

    fill = float(look.ground_level)
    if look.ground == "carpet":
        img = (fill + look.ground_noise * _noise(rng, (h, w), 1.2)
               + look.ground_blotch * _blotches(rng, (h, w), 0.4 * px_per_m))
        # carpet-tile seams every tile
        seam = np.zeros((h, w), np.float32)
        for xs in np.arange(math.floor(x0 / ts), math.ceil((x0 + w / px_per_m) / ts) + 1) * ts:
            u = (xs - x0) * px_per_m - 0.5
            cv2.line(seam, (int(round(u)), 0), (int(round(u)), h - 1), 1.0, 2)
        for ys in np.arange(math.floor((y1 - h / px_per_m) / ts), math.ceil(y1 / ts) + 1) * ts:
            v = (y1 - ys) * px_per_m - 0.5
            cv2.line(seam, (0, int(round(v))), (w - 1, int(round(v))), 1.0, 2)
        img = (img - look.seam * seam).astype(np.float32)
    else:
        img = (fill + look.ground_noise * _noise(rng, (h, w), 0.6)
               + look.ground_coarse * _noise(rng, (h, w), 3.0)
               + look.ground_blotch * _blotches(rng, (h, w), 0.5 * px_per_m))
    if look.road == "dark":
        road = _polyline_mask(h, w, px(pts), 2 * hw * px_per_m)
        road_tex = look.road_level + look.road_noise * _noise(rng, (h, w), 0.8)
        img = _blend(img, road, road_tex)
        if look.lines:
            for side in (-1.0, 1.0):
                line = _polyline_mask(h, w, px(pts + side * (hw - line_width / 2) * nrm),
                                      line_width * px_per_m)
                img = _blend(img, line, look.line_level)
    else:
        centre = np.full((h, w), 255, np.uint8)
        shift = 4
        p = np.round(px(pts) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(centre, [p], True, 0, 1, cv2.LINE_8, shift)
        dist = cv2.distanceTransform(centre, cv2.DIST_L2, 5) / px_per_m
        edge = hw + look.edge_wander * _blotches(rng, (h, w), 0.15 * px_per_m)
        road = np.clip((edge - dist) * px_per_m / 3.0 + 0.5, 0.0, 1.0)
        gravel = (look.road_level + look.road_noise * _noise(rng, (h, w), 1.0)
                  + look.road_blotch * _blotches(rng, (h, w), 0.3 * px_per_m))
        img = img * (1 - road) + gravel * road
    if look.markers and markers.kind != "none":
        img = _blend(img, _marker_mask(h, w, px, pts, tan, nrm, hw, float(trk.length),
                                       markers, px_per_m), markers.level)
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return Ground(image=img, px_per_m=float(px_per_m), origin=(float(x0), float(y1)), fill=fill)


def _marker_mask(h, w, px, pts, tan, nrm, hw, length, mk: Markers, px_per_m):
    """Coverage of the road-side markers: a pair every ``mk.spacing`` m of centreline."""
    polys, discs = [], []
    n_mk = max(1, int(round(length / mk.spacing)))
    for s0 in np.arange(n_mk) * (length / n_mk):
        i = int(round(s0 / length * len(pts))) % len(pts)
        for side in (-1.0, 1.0):
            if mk.kind == "block":
                c = pts[i] + side * (hw + mk.gap + 0.03) * nrm[i]
                a, b = tan[i] * mk.size / 2, nrm[i] * 0.03
                polys.append(_fixed(px(np.array([c - a - b, c + a - b, c + a + b, c - a + b]))))
            else:
                c = pts[i] + side * (hw + mk.gap + mk.size) * nrm[i]
                discs.append(tuple(int(v) for v in np.round(px(c) * 16)))
    if mk.kind == "block":
        return _mask(h, w, lambda m: cv2.fillPoly(m, polys, 255, cv2.LINE_AA, 4))
    r16 = int(round(mk.size * px_per_m * 16))
    return _mask(h, w, lambda m: [cv2.circle(m, c, r16, 255, -1, cv2.LINE_AA, 4) for c in discs])
