"""Driving worlds drawn per seed from config ranges (drive-design.md, "World").

:class:`WorldRanges` (static, hashable) says what may vary; :func:`draw` turns (ranges,
seed) into a :class:`WorldSpec` of plain host values: the track layout, the ground
and road look, the road-side markers, the frame's lighting, the camera's mounting
jitter, the teacher's noise and the start pose. ``world="chapter"`` (the default)
keeps the chapter's circuit, carpet, markers and camera, so that only the teacher's
noise process and the start pose change with the seed; ``world="random"`` draws every
field. :func:`build` turns a spec into :class:`WorldData` arrays of shapes fixed by
the ranges alone, so that :func:`stack_worlds` can stack worlds of any layouts into
one batch for a vmapped scenario.

Every field is drawn from its own stream ``np.random.default_rng([seed, field])``:
a seed's world depends on (seed, ranges) only, never on which other seeds are drawn
with it or in which order.

Layouts come from a family of rectilinear circuits: a coarse grid whose columns and
rows are blocks of whole tiles (a block of b tiles puts b - 1 straight tiles between
its grid lines), a random simply connected set of its cells, and the boundary of that
set traced through tile centres. Every corner of the boundary is a corner tile,
every other tile on it a straight one, so the circuit is closed and visits no tile
twice (:class:`~jlearn.worlds.drive.track.Layout` checks both again), its corners turn by
the quarter circle of radius tile_size / 2, and :func:`clearance` checks that no two
parts of it come closer than their lanes and markers need.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jlearn.worlds.drive import camera, teacher, track

WORLDS = ("chapter", "random")
TILE_CODES = {"S": 0, "L": 1, "R": 2}  # WorldData.tiles; -1 marks padding
# the stream of each drawn field: np.random.default_rng([seed, FIELDS[name]])
FIELDS = {"layout": 1, "lane": 2, "look": 3, "markers": 4, "texture": 5, "lighting": 6,
          "camera": 7, "teacher": 8, "start": 9, "changed_markers": 10, "changed_road": 11}
CHANGES = ("markers", "road")
_STEPS = {(1, 0): "E", (0, 1): "N", (-1, 0): "W", (0, -1): "S"}


def _pair(v) -> bool:
    return (isinstance(v, tuple) and len(v) == 2
            and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                    and math.isfinite(x) for x in v) and v[0] <= v[1])


@dataclasses.dataclass(frozen=True)
class WorldRanges:
    """What a seed's world may be; every (lo, hi) is a closed range drawn uniformly.

    world: "chapter" (the chapter's fixed world: layout "chapter", look "indoor",
        markers "a", texture seed 0, no camera jitter, neutral lighting, the teacher's
        default noise) or "random" (every field below drawn per seed).
    Layout: max_grid tiles per side of the square the circuit is drawn in (it also
    fixes the texture's shape); tiles (lap length in tiles); corners (corner count);
    straight_tiles (shortest, longest straight piece between two grid lines of the
    coarse grid; a straight between two corners spans one or more pieces);
    directions ("cw", "ccw" the travel directions drawn from); lane_width (m);
    tile_size (m, one for every world: the corner radius is tile_size / 2, which must
    be at least min_turn_radius, the car's turning radius at full lock).
    Texture: looks and markers (names in track.LOOKS / track.MARKERS drawn from);
    level_jitter (grey levels each level of the look moves by, at most); noise_scale
    (factor on the look's noise amplitudes); marker_spacing (m); px_per_m and margin
    (m of ground round the tile area) of the texture.
    Frame: gain, offset (grey levels), gamma of camera.lighting; d_height (m),
    d_pitch_deg: camera mounting jitter.
    Teacher and start: teacher_noise_std (stationary std of the steering noise);
    start_s (m along the centreline from the start tile's entry); start_lateral_std
    (m), start_yaw_std (rad) of Gaussian offsets.
    Shapes: max_corners (corner slots of WorldData); max_tries (draws of a layout
    before giving up on ranges that admit none).
    """

    world: str = "chapter"
    max_grid: int = 6
    tiles: tuple = (8, 36)
    corners: tuple = (4, 12)
    straight_tiles: tuple = (0, 4)
    directions: tuple = ("cw", "ccw")
    lane_width: tuple = (0.4, 0.6)
    tile_size: float = 1.0
    min_turn_radius: float = 0.25 / math.tan(math.radians(30.0))
    looks: tuple = ("indoor", "outdoor", "asphalt")
    markers: tuple = ("a", "b", "none")
    level_jitter: float = 15.0
    noise_scale: tuple = (0.7, 1.4)
    marker_spacing: tuple = (0.2, 0.5)
    px_per_m: float = 200.0
    margin: float = 2.0
    gain: tuple = (0.8, 1.2)
    offset: tuple = (-20.0, 20.0)
    gamma: tuple = (0.8, 1.25)
    d_height: tuple = (-0.02, 0.02)
    d_pitch_deg: tuple = (-2.0, 2.0)
    teacher_noise_std: tuple = (0.03, 0.08)
    start_s: tuple = (0.0, 0.2)
    start_lateral_std: float = 0.02
    start_yaw_std: float = 0.03
    max_corners: int = 32
    max_tries: int = 2000

    def __post_init__(self):
        for name in ("tiles", "corners", "straight_tiles", "lane_width", "noise_scale",
                     "marker_spacing", "gain", "offset", "gamma", "d_height", "d_pitch_deg",
                     "teacher_noise_std", "start_s", "directions", "looks", "markers"):
            v = getattr(self, name)
            if isinstance(v, list):
                object.__setattr__(self, name, tuple(v))

        def bad(name, why):
            raise ValueError(f"WorldRanges.{name}={getattr(self, name)!r}: {why}")

        if self.world not in WORLDS:
            bad("world", f"must be one of {WORLDS}")
        for name in ("max_grid", "max_corners", "max_tries"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 2:
                bad(name, "must be an int >= 2")
        for name in ("tiles", "corners", "straight_tiles"):
            v = getattr(self, name)
            if not (_pair(v) and all(isinstance(x, int) for x in v) and v[0] >= 0):
                bad(name, "must be a (lo, hi) pair of ints, 0 <= lo <= hi")
        if self.corners[0] < 4:
            bad("corners", "a closed rectilinear circuit has at least 4 corners")
        if not any(c % 2 == 0 for c in range(self.corners[0], self.corners[1] + 1)):
            bad("corners", "a rectilinear circuit has an even number of corners")
        if self.corners[0] > self.max_corners:
            bad("corners", f"cannot exceed max_corners={self.max_corners}")
        if self.straight_tiles[0] + 2 > self.max_grid:
            bad("straight_tiles", f"the shortest straight must fit max_grid={self.max_grid}")
        if self.tiles[0] > self.max_grid ** 2:
            bad("tiles", f"a circuit in max_grid={self.max_grid} has at most "
                         f"{self.max_grid ** 2} tiles")
        if not (set(self.directions) <= {"cw", "ccw"} and self.directions):
            bad("directions", "must be a non-empty tuple of 'cw', 'ccw'")
        if not (self.looks and set(self.looks) <= set(track.LOOKS)):
            bad("looks", f"must be a non-empty tuple of names in {sorted(track.LOOKS)}")
        if not (self.markers and set(self.markers) <= set(track.MARKERS)):
            bad("markers", f"must be a non-empty tuple of names in {sorted(track.MARKERS)}")
        for name in ("tile_size", "min_turn_radius", "px_per_m", "margin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, "must be > 0")
        if self.tile_size / 2 < self.min_turn_radius:
            bad("tile_size", f"its corner radius {self.tile_size / 2:g} m is tighter than the "
                             f"car's turning radius min_turn_radius={self.min_turn_radius:g} m")
        for name in ("lane_width", "noise_scale", "marker_spacing", "gain", "gamma",
                     "teacher_noise_std", "start_s", "offset", "d_height", "d_pitch_deg"):
            if not _pair(getattr(self, name)):
                bad(name, "must be a (lo, hi) pair of finite numbers, lo <= hi")
        for name in ("lane_width", "marker_spacing", "gain", "gamma", "noise_scale"):
            if getattr(self, name)[0] <= 0:
                bad(name, "must be > 0")
        if self.teacher_noise_std[0] < 0:
            bad("teacher_noise_std", "must be >= 0")
        reach = marker_reach()
        if self.lane_width[1] / 2 + reach >= self.tile_size / 2:
            bad("lane_width", f"the widest lane with its markers ({reach:g} m beyond the edge) "
                              f"must fit in half a tile, {self.tile_size / 2:g} m")
        for name in ("level_jitter", "start_lateral_std", "start_yaw_std"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                bad(name, "must be a finite number >= 0")
        cam = camera.CameraConfig()
        pitch = (cam.pitch_deg + self.d_pitch_deg[0], cam.pitch_deg + self.d_pitch_deg[1])
        if not (0 < pitch[0] and pitch[1] < 90):
            bad("d_pitch_deg", f"must keep the camera's pitch of {cam.pitch_deg:g} degrees "
                               f"within (0, 90)")
        if cam.height + self.d_height[0] <= 0:
            bad("d_height", f"must keep the camera's height of {cam.height:g} m above the ground")

    @property
    def canvas_m(self) -> float:
        """Side (m) of every world's square ground texture: the grid and its margins."""
        return self.max_grid * self.tile_size + 2 * self.margin

    @property
    def max_tiles(self) -> int:
        """Tile slots of WorldData: a circuit on a max_grid square visits at most all tiles."""
        return self.max_grid ** 2


@dataclasses.dataclass(frozen=True)
class WorldSpec:
    """One seed's world as host values (hashable); :func:`build` makes its arrays.

    gain, offset, gamma, d_height, d_pitch_deg: the frame (camera.View);
    teacher_noise_std: the teacher's steering noise; start_s, start_lateral, start_yaw:
    the start pose as arclength from the start tile's entry, offset to the left of the
    centreline (m) and heading offset (rad).
    """

    seed: int
    layout: track.Layout
    look: track.Look
    markers: track.Markers
    texture_seed: int
    gain: float = 1.0
    offset: float = 0.0
    gamma: float = 1.0
    d_height: float = 0.0
    d_pitch_deg: float = 0.0
    teacher_noise_std: float = 0.05
    start_s: float = 0.0
    start_lateral: float = 0.0
    start_yaw: float = 0.0


class WorldData(NamedTuple):
    """The arrays of a world (leading batch axis after :func:`stack_worlds`).

    image (H, W) uint8 ground texture, H = W = canvas_m * px_per_m for every world;
    meta: track.GroundMeta of arrays (px_per_m, origin (x, y), fill) for camera.render;
    trk / trk_rev: the centreline driven as drawn / the other way round (build's fixed
    sample count); corner_end / corner_end_rev (max_corners,): arclength where each
    corner ends in travel order, NaN in unused slots; n_corners ();
    tiles (max_tiles,) TILE_CODES in travel order, -1 past the lap; cells (max_tiles, 2)
    (col, row) of each tile, -1 past the lap; tile_mask (max_tiles,) the used slots;
    lane_width (); view: camera.View (mounting jitter and lighting);
    teacher_noise_std (); start (3,) = (start_s, start_lateral, start_yaw); seed ().
    """

    image: jnp.ndarray
    meta: track.GroundMeta
    trk: track.Track
    trk_rev: track.Track
    corner_end: jnp.ndarray
    corner_end_rev: jnp.ndarray
    n_corners: jnp.ndarray
    tiles: jnp.ndarray
    cells: jnp.ndarray
    tile_mask: jnp.ndarray
    lane_width: jnp.ndarray
    view: camera.View
    teacher_noise_std: jnp.ndarray
    start: jnp.ndarray
    seed: jnp.ndarray


def _rng(seed: int, field: str) -> np.random.Generator:
    return np.random.default_rng([seed, FIELDS[field]])


def _uniform(rng, lo_hi) -> float:
    lo, hi = lo_hi
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


# --------------------------------------------------------------------------
# Layouts
# --------------------------------------------------------------------------


def _blocks(rng, lo: int, hi: int, total: int) -> list[int]:
    """Block widths (tiles) in [lo, hi] whose sum is at most ``total``: a block count,
    then a random share of the spare tiles added to blocks of width lo, one at a time."""
    n = int(rng.integers(1, total // lo + 1))
    w = np.full(n, lo)
    for _ in range(int(rng.integers(0, total - n * lo + 1))):
        room = np.flatnonzero(w < hi)
        if room.size == 0:
            break
        w[room[int(rng.integers(room.size))]] += 1
    return [int(v) for v in w]


def _grow(rng, nx: int, ny: int, k: int) -> set:
    """k coarse cells grown from a random one by adding random 4-neighbours."""
    cells = {(int(rng.integers(nx)), int(rng.integers(ny)))}
    while len(cells) < k:
        front = sorted({(c[0] + dx, c[1] + dy) for c in cells
                        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))}
                       - cells)
        front = [c for c in front if 0 <= c[0] < nx and 0 <= c[1] < ny]
        cells.add(front[int(rng.integers(len(front)))])
    return cells


def boundary(cells) -> list | None:
    """Corner vertices, counter-clockwise, of a set of unit squares; None unless its
    boundary is one simple cycle (no hole, no two squares meeting at a point only)."""
    edges = set()
    for i, j in cells:
        for e in (((i, j), (i + 1, j)), ((i + 1, j), (i + 1, j + 1)),
                  ((i + 1, j + 1), (i, j + 1)), ((i, j + 1), (i, j))):
            if (e[1], e[0]) in edges:
                edges.discard((e[1], e[0]))
            else:
                edges.add(e)
    nxt = {}
    for a, b in edges:
        if a in nxt:
            return None  # a vertex the boundary passes twice
        nxt[a] = b
    v0 = min(nxt)
    loop, v = [v0], nxt[v0]
    while v != v0:
        loop.append(v)
        v = nxt[v]
    if len(loop) != len(edges):
        return None  # more than one boundary: a hole
    n = len(loop)
    keep = []
    for k in range(n):
        a, b, c = loop[k - 1], loop[k], loop[(k + 1) % n]
        if (b[0] - a[0], b[1] - a[1]) != (c[0] - b[0], c[1] - b[1]):
            keep.append(b)
    return keep


def _circuit(corners_xy, direction: str, rng) -> track.Layout:
    """Tiles of the circuit through the tile cells ``corners_xy`` (counter-clockwise)."""
    cells = []
    n = len(corners_xy)
    for k in range(n):
        a, b = np.array(corners_xy[k]), np.array(corners_xy[(k + 1) % n])
        d = np.sign(b - a)
        for t in range(int(np.abs(b - a).sum())):
            cells.append(tuple(int(v) for v in a + t * d))
    if direction == "cw":
        cells = cells[::-1]
    m = len(cells)
    step = [(cells[(i + 1) % m][0] - cells[i][0], cells[(i + 1) % m][1] - cells[i][1])
            for i in range(m)]
    kinds = []
    for i in range(m):
        hin, hout = step[i - 1], step[i]
        if hin == hout:
            kinds.append("S")
        else:
            kinds.append("L" if (-hin[1], hin[0]) == hout else "R")
    straights = [i for i, k in enumerate(kinds) if k == "S"]
    i0 = straights[int(rng.integers(len(straights)))] if straights else 0
    return track.Layout(tiles=tuple(kinds[i0:] + kinds[:i0]), start=cells[i0],
                        heading=_STEPS[step[i0 - 1]])


def clearance(trk: track.Track, stride: int = 4) -> float:
    """Least distance (m) between centreline points more than a U-turn apart along the
    circuit (arclength pi tile_size / 2 either way); inf if there are no such pairs."""
    p = np.asarray(trk.points, float)[::stride]
    s = np.asarray(trk.s, float)[::stride]
    length = float(trk.length)
    ds = np.abs(s[:, None] - s[None, :])
    ds = np.minimum(ds, length - ds)
    far = ds > math.pi * float(trk.tile_size) / 2 + 1e-9
    if not far.any():
        return math.inf
    d = np.linalg.norm(p[:, None] - p[None, :], axis=-1)
    return float(d[far].min())


def straight_runs(lay: track.Layout) -> list[int]:
    """Lengths (tiles) of the straights between consecutive corners, in travel order."""
    t = lay.tiles
    first = next(i for i, k in enumerate(t) if k != "S")
    runs, n = [], 0
    for k in t[first + 1:] + t[:first + 1]:
        if k == "S":
            n += 1
        else:
            runs.append(n)
            n = 0
    return runs


def marker_reach() -> float:
    """The farthest any named markers reach beyond the road edge (m)."""
    return max(m.reach() for m in track.MARKERS.values())


def draw_layout(ranges: WorldRanges, seed: int, lane_width: float,
                field: str = "layout") -> track.Layout:
    """A random circuit within the ranges, from the seed's ``field`` stream.

    The corner count is drawn first, uniformly over the even counts in range (a
    rectilinear circuit has 4 + 2 k corners), so that circuits of many corners are as
    common as rectangles; a count that max_tries / (number of counts) draws do not
    reach gives way to the next in a random order of the others (the grid and the
    straights may not admit it). Rejected and drawn again: another corner count or a tile
    count out of range, boundaries that are not one simple cycle, and circuits whose
    parts come closer than their lanes and the widest markers need,
    lane_width + 2 marker_reach() (:func:`clearance`)."""
    rng = _rng(seed, field)
    reach = marker_reach()
    g = ranges.max_grid
    lo, hi = ranges.straight_tiles[0] + 1, ranges.straight_tiles[1] + 1
    need = lane_width + 2 * reach
    counts = [c for c in range(ranges.corners[0], ranges.corners[1] + 1) if c % 2 == 0]
    if not counts:
        raise ValueError(f"draw_layout: corners={ranges.corners!r} holds no even count")
    order = [int(c) for c in rng.permutation(counts)]
    per = max(1, ranges.max_tries // len(counts))
    for t in range(per * len(counts)):
        target = order[t // per]
        xs, ys = _blocks(rng, lo, hi, g - 1), _blocks(rng, lo, hi, g - 1)
        k = int(rng.integers(1, len(xs) * len(ys) + 1))
        direction = ranges.directions[int(rng.integers(len(ranges.directions)))]
        verts = boundary(_grow(rng, len(xs), len(ys), k))
        if verts is None or len(verts) != target:
            continue
        gx, gy = np.concatenate([[0], np.cumsum(xs)]), np.concatenate([[0], np.cumsum(ys)])
        corners_xy = [(int(gx[a]), int(gy[b])) for a, b in verts]
        lay = _circuit(corners_xy, direction, rng)
        if not ranges.tiles[0] <= len(lay.tiles) <= ranges.tiles[1]:
            continue
        lay = dataclasses.replace(lay, tile_size=float(ranges.tile_size),
                                  lane_width=float(lane_width))
        if clearance(track.build(lay, 512)) < need * 1.05:
            continue
        return lay
    raise ValueError(f"draw_layout: no circuit within {ranges!r} after {ranges.max_tries} "
                     f"draws (seed {seed})")


# --------------------------------------------------------------------------
# A seed's world
# --------------------------------------------------------------------------


def _look(rng, ranges: WorldRanges) -> track.Look:
    base = track.LOOKS[ranges.looks[int(rng.integers(len(ranges.looks)))]]
    j = ranges.level_jitter
    lvl = lambda v: float(np.clip(v + rng.uniform(-j, j), 0.0, 255.0))  # noqa: E731
    f = _uniform(rng, ranges.noise_scale)
    return dataclasses.replace(
        base, ground_level=lvl(base.ground_level), road_level=lvl(base.road_level),
        line_level=lvl(base.line_level), ground_noise=base.ground_noise * f,
        ground_coarse=base.ground_coarse * f, ground_blotch=base.ground_blotch * f,
        road_noise=base.road_noise * f, road_blotch=base.road_blotch * f)


def _markers(rng, ranges: WorldRanges) -> track.Markers:
    base = track.MARKERS[ranges.markers[int(rng.integers(len(ranges.markers)))]]
    if base.kind == "none":
        return base
    return dataclasses.replace(base, spacing=_uniform(rng, ranges.marker_spacing))


def _check_seed(seed):
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"worlds: a seed must be an int >= 0, got {seed!r}")
    return int(seed)


def draw(ranges: WorldRanges, seed: int) -> WorldSpec:
    """The world of ``seed``: a pure function of (ranges, seed), each field from its stream."""
    if not isinstance(ranges, WorldRanges):
        raise ValueError(f"draw: ranges must be a WorldRanges, got {ranges!r}")
    seed = _check_seed(seed)
    r = _rng(seed, "start")
    start = dict(start_s=_uniform(r, ranges.start_s),
                 start_lateral=float(ranges.start_lateral_std * r.standard_normal()),
                 start_yaw=float(ranges.start_yaw_std * r.standard_normal()))
    if ranges.world == "chapter":
        return WorldSpec(seed=seed, layout=track.layouts["chapter"], look=track.LOOKS["indoor"],
                         markers=track.MARKERS["a"], texture_seed=0,
                         teacher_noise_std=teacher.TeacherConfig().noise_std, **start)
    lane = _uniform(_rng(seed, "lane"), ranges.lane_width)
    markers = _markers(_rng(seed, "markers"), ranges)
    lay = draw_layout(ranges, seed, lane)
    r = _rng(seed, "lighting")
    light = dict(gain=_uniform(r, ranges.gain), offset=_uniform(r, ranges.offset),
                 gamma=_uniform(r, ranges.gamma))
    r = _rng(seed, "camera")
    cam = dict(d_height=_uniform(r, ranges.d_height), d_pitch_deg=_uniform(r, ranges.d_pitch_deg))
    tex_seed = int(_rng(seed, "texture").integers(2 ** 31))
    return WorldSpec(seed=seed, layout=lay, look=_look(_rng(seed, "look"), ranges),
                     markers=markers, texture_seed=tex_seed,
                     teacher_noise_std=_uniform(_rng(seed, "teacher"), ranges.teacher_noise_std),
                     **light, **cam, **start)


def changed(spec: WorldSpec, ranges: WorldRanges, what: str) -> WorldSpec:
    """The seed's world with the road-side markers or the road changed, for the
    generalisation phases (drive-design.md, "Scenario"); everything else is kept.

    ``world="chapter"``: markers "b" / the "notch" layout, as the chapter's phases.
    ``world="random"``: markers of another kind (spacing drawn again), or another
    circuit of the same lane width, each from its own stream of the seed.
    """
    if what not in CHANGES:
        raise ValueError(f"changed: what must be one of {CHANGES}, got {what!r}")
    if ranges.world == "chapter":
        if what == "markers":
            return dataclasses.replace(spec, markers=track.MARKERS["b"])
        lay = track.layouts["notch"]
        return dataclasses.replace(spec, layout=dataclasses.replace(
            lay, lane_width=spec.layout.lane_width))
    if what == "markers":
        names = [m for m in ranges.markers if track.MARKERS[m].kind != spec.markers.kind]
        names = names or [m for m in sorted(track.MARKERS)
                          if track.MARKERS[m].kind != spec.markers.kind]
        rng = _rng(spec.seed, "changed_markers")
        base = track.MARKERS[names[int(rng.integers(len(names)))]]
        if base.kind != "none":
            base = dataclasses.replace(base, spacing=_uniform(rng, ranges.marker_spacing))
        return dataclasses.replace(spec, markers=base)
    return dataclasses.replace(spec, layout=draw_layout(ranges, spec.seed, spec.layout.lane_width,
                                                        field="changed_road"))


def draw_many(ranges: WorldRanges, seeds) -> list[WorldSpec]:
    """The worlds of several seeds (each as :func:`draw` gives it alone)."""
    return [draw(ranges, s) for s in seeds]


def ground(spec: WorldSpec, ranges: WorldRanges) -> track.Ground:
    """The world's ground texture (uint8, canvas_m square), drawn from the layout as
    given so that both directions drive over the same ground."""
    return _texture(spec.layout, spec.look, spec.markers, spec.texture_seed,
                    float(ranges.px_per_m), float(ranges.margin), float(ranges.canvas_m))


@functools.lru_cache(maxsize=4)
def _texture(lay, look, markers, seed, px_per_m, margin, side) -> track.Ground:
    """Textures drawn once for worlds that share them (every seed of world="chapter")."""
    g = track.texture(track.build(lay), look=look, markers=markers, px_per_m=px_per_m,
                      seed=seed, margin=margin, size_m=(side, side))
    g.image.setflags(write=False)
    return g


def build(spec: WorldSpec, ranges: WorldRanges, dtype=None) -> WorldData:
    """Arrays of one world, of shapes fixed by ``ranges`` (floats in ``dtype``, default
    JAX's float)."""
    lay = spec.layout
    if len(lay.tiles) > ranges.max_tiles:
        raise ValueError(f"build: layout of {len(lay.tiles)} tiles exceeds max_tiles="
                         f"{ranges.max_tiles} of the ranges")
    cells = np.array(lay.cells())
    span = (cells.max(0) - cells.min(0) + 1) * lay.tile_size
    if span.max() > ranges.max_grid * ranges.tile_size + 1e-9:
        raise ValueError(f"build: layout spans {span.tolist()} m, more than the ranges' "
                         f"max_grid {ranges.max_grid} tiles of {ranges.tile_size} m")
    f = np.dtype(jnp.zeros((), dtype).dtype)
    g = ground(spec, ranges)
    # converted on the host (NumPy), then put on the device: no JAX op runs per world
    fa = lambda v: jnp.asarray(np.asarray(v, f))  # noqa: E731

    def arrays(t: track.Track) -> track.Track:
        return track.Track(*(fa(a) if np.issubdtype(np.asarray(a).dtype, np.floating)
                             else jnp.asarray(np.asarray(a)) for a in t))

    trk, rev = track.build(lay), track.build(lay.reversed())
    n = ranges.max_tiles
    tiles = np.full(n, -1, np.int32)
    tiles[:len(lay.tiles)] = [TILE_CODES[k] for k in lay.tiles]
    cpad = np.full((n, 2), -1, np.int32)
    cpad[:len(cells)] = cells
    view = camera.View(*(fa(v) for v in (spec.d_height, spec.d_pitch_deg, spec.gain,
                                         spec.offset, spec.gamma)))
    meta = track.GroundMeta(fa(g.px_per_m), (fa(g.origin[0]), fa(g.origin[1])), fa(g.fill))
    return WorldData(
        image=jnp.asarray(g.image), meta=meta, trk=arrays(trk), trk_rev=arrays(rev),
        corner_end=fa(track.corner_ends(trk, ranges.max_corners)),
        corner_end_rev=fa(track.corner_ends(rev, ranges.max_corners)),
        n_corners=jnp.asarray(np.int32(track.n_corners(trk))),
        tiles=jnp.asarray(tiles), cells=jnp.asarray(cpad), tile_mask=jnp.asarray(tiles >= 0),
        lane_width=fa(lay.lane_width), view=view, teacher_noise_std=fa(spec.teacher_noise_std),
        start=fa([spec.start_s, spec.start_lateral, spec.start_yaw]),
        seed=jnp.asarray(np.int32(spec.seed)))


def stack_worlds(worlds) -> WorldData:
    """One batched WorldData (leading axis = world) of worlds built with one ranges."""
    worlds = list(worlds)
    if not worlds or not all(isinstance(w, WorldData) for w in worlds):
        raise ValueError("stack_worlds: needs a non-empty list of WorldData")
    shapes = [jax.tree_util.tree_map(jnp.shape, w) for w in worlds]
    for i, s in enumerate(shapes[1:], 1):
        if s != shapes[0]:
            raise ValueError(f"stack_worlds: world {i} has shapes {s}, world 0 {shapes[0]} "
                             f"(build every world with the same ranges)")
    # stacked on the host: jnp.stack would compile once per leaf shape
    return jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack([np.asarray(x) for x in a])),
                                  *worlds)


def build_many(ranges: WorldRanges, seeds, dtype=None) -> WorldData:
    """The batched worlds of ``seeds``, in the order given."""
    return stack_worlds([build(s, ranges, dtype) for s in draw_many(ranges, seeds)])


def start_pose(world: WorldData, trk: track.Track | None = None) -> jnp.ndarray:
    """The start pose (x, y, yaw) of one world on ``trk`` (default the drawn direction):
    start_s along, start_lateral to the left of the centreline, yaw offset start_yaw."""
    trk = world.trk if trk is None else trk
    p = track.pose_at(trk, world.start[0], world.start[1])
    return p.at[2].add(world.start[2])
