"""Driving by demonstration: the chapter's scenario (sections 3.2 and 4.2) as data.

One frame of the online loop (drive-design.md; architecture.md, "How data
flows"): car pose -> `camera.render` -> `gist.gist` -> `pca.project` ->
`learner.predict` -> the executed command chosen by the operator's mode ->
`learner.update` while manual (demonstration and corrections) -> `car.step`.
The learner is any of `jlearn.learners.learner` (DriveConfig.learner: "lwpr", the
default, or "mlp"); the scenario calls that interface only. A phase is a
`lax.scan` over frames (in chunks of `chunk` frames, so that every phase
reuses one compiled program), vmapped over seeds when more than one seed runs.

Worlds (DriveConfig.world, a `worlds.WorldRanges`): "chapter" (the default)
drives every seed on the scenario's layouts and textures, a seed changing
only the teacher's noise process and the start pose; "random" draws one
world per seed (`worlds.draw`: layout, textures, markers, lighting, camera
jitter, teacher noise, start pose), stacks them (`worlds.stack_worlds`) and
runs all seeds in one compiled program vmapped over the stacked worlds. A
seed's world and its results do not depend on which other seeds run with it.

Before the scenario, the teacher drives one lap clockwise and one lap
counter-clockwise; the PCA basis of their Gist vectors is fitted once and
frozen (chapter section 3.2). From the same frames: norm_in = the range of
the first component (one shared scale for every dimension) and init_D =
-2 ln(w_ref) / d2_med, d2_med the median squared distance between the
normalised PCA vectors (drive-design.md, "Learning and mode switching").

`run_experiment` returns the frame records and the per-phase metric rows;
the outside (jlearn.results, jlearn.report.drive) writes files and figures.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jlearn.learners import learner as _learner
from jlearn.learners import lwpr, mlp
from jlearn.learners.lwpr import fused as _fused
from jlearn.report.drive import metrics
from jlearn.runner import lanes as _lanes
from jlearn.worlds import gist as _gist
from jlearn.worlds import pca
from jlearn.worlds.drive import camera, car, operator, teacher, track
from jlearn.worlds.drive import worlds as _worlds
from jlearn.worlds.drive.operator import AUTONOMOUS, OperatorConfig

MAX_CORNERS = 32  # corner slots of a world (fixed shape; layouts have fewer)
PLACES = ("auto", "start")
LEARNERS = ("lwpr", "mlp")


# --------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Phase:
    """One phase of a scenario.

    laps: length in laps of the phase's track (rounded up to whole chunks).
    direction: "cw" drives the layout as given, "ccw" its reverse.
    demo_corners: the teacher drives through this many corners, then lets
        go as soon as the system reports it is ready (0: autonomous from
        the first frame).
    learn: demonstration and correction frames train LWPR (False: an
        evaluation with learning off; the operator still intervenes).
    layout: a name in `track.layouts`; None = the scenario's layout.
    look, markers: the ground texture (`track.texture`).
    With world="random" (DriveConfig.world) a phase drives the seed's own
    world: `layout` not None means the seed's changed road and `markers`
    other than "a" its changed markers (`worlds.changed`); `look` must be
    "indoor" (the seed's drawn look); "cw" is the drawn travel direction;
    `laps` counts laps of the training layout's length (DriveConfig.layout),
    so that every seed's phase has the same number of frames.
    place: "auto" continues where the last phase ended (turning the car
        round on the spot when the direction changes, starting at the
        track's start when the layout changes); "start" starts at the
        track's start.
    """

    name: str
    laps: float
    direction: str = "cw"
    demo_corners: int = 0
    learn: bool = True
    layout: str | None = None
    look: str = "indoor"
    markers: str = "a"
    place: str = "auto"

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Phase.name must be a non-empty string, got {self.name!r}")
        if not (isinstance(self.laps, (int, float)) and math.isfinite(self.laps) and self.laps > 0):
            raise ValueError(f"Phase.laps must be > 0, got {self.laps!r}")
        if self.direction not in ("cw", "ccw"):
            raise ValueError(f"Phase.direction must be 'cw' or 'ccw', got {self.direction!r}")
        if isinstance(self.demo_corners, bool) or not isinstance(self.demo_corners, int) \
                or self.demo_corners < 0:
            raise ValueError(f"Phase.demo_corners must be an int >= 0, got {self.demo_corners!r}")
        if not isinstance(self.learn, bool):
            raise ValueError(f"Phase.learn must be a bool, got {self.learn!r}")
        if self.layout is not None and self.layout not in track.layouts:
            raise ValueError(f"Phase.layout must be one of {sorted(track.layouts)} or None, "
                             f"got {self.layout!r}")
        if self.look not in ("indoor", "outdoor"):
            raise ValueError(f"Phase.look must be 'indoor' or 'outdoor', got {self.look!r}")
        if self.markers not in ("a", "b", "none"):
            raise ValueError(f"Phase.markers must be 'a', 'b' or 'none', got {self.markers!r}")
        if self.place not in PLACES:
            raise ValueError(f"Phase.place must be one of {PLACES}, got {self.place!r}")


# The chapter's scenario (section 4.2.1, Figs. 7-10), with the evaluation
# phases of drive-design.md: demonstrate six corners then five clockwise laps
# in all; turn round, three corners counter-clockwise then four laps in all;
# changed road-side markers, then a changed road, with learning off; then the
# original track in both directions, learning off (forgetting shows there).
CHAPTER_PHASES = (
    Phase("cw", laps=5.0, direction="cw", demo_corners=6),
    Phase("ccw", laps=4.0, direction="ccw", demo_corners=3),
    Phase("markers", laps=2.0, direction="ccw", learn=False, markers="b"),
    Phase("road", laps=2.0, direction="cw", learn=False, layout="notch"),
    Phase("recheck_cw", laps=1.0, direction="cw", learn=False, place="start"),
    Phase("recheck_ccw", laps=1.0, direction="ccw", learn=False),
)


def drive_lwpr(n_in: int = 32) -> lwpr.LWPRConfig:
    """The scenario's LWPR settings (drive-design.md, "Learning and mode switching").

    One output (steering); diag_only, no meta, w_gen 0.2. norm_in and init_D
    are stand-ins: `fit_perception` sets both from the teacher-lap data.
    """
    return lwpr.LWPRConfig(n_in=n_in, n_out=1, max_rfs=200, norm_in=1.0, norm_out=1.0,
                           init_D=25.0, init_alpha=50.0, w_gen=0.2, diag_only=True, meta=False,
                           max_proj=8, update_D=True)


def drive_mlp(n_in: int = 32) -> mlp.MLPConfig:
    """The scenario's network learner (learner="mlp"): n_in = pca_dim, one output
    (steering), the network defaults of `mlp.MLPConfig` otherwise. norm_in and
    radius are stand-ins: `learner_config` sets norm_in as LWPR's (the range of
    the first component) and radius = 1 / sqrt(init_D), the width of a fresh
    LWPR RF, so that the operator's w_cut means the same for both learners."""
    return mlp.MLPConfig(n_in=n_in, n_out=1)


# The Gist's sample steps per scale (gist.GistConfig.sample_steps): the driving loop's
# features from a third of the arithmetic of every pixel's, within 4 % of them.
GIST_STEPS = (2, 2, 4, 4)

# The LWPR learner's execution: the fused per-sample kernel (`lwpr.fused`), equal to lwpr's
# XLA path up to rounding, where it takes the model (`fused.too_wide`: on a CPU the C++
# kernel, up to 64 PCA inputs; not the chapter's 256, where its update is the slower; where
# it does not, the learner runs lwpr's XLA path and says why in one line). On one
# core (benchmarks/drive_frame.py, PCA 32, 200 slots, float32) it predicts in 0.012 ms and
# learns in 0.032 ms against 0.108 and 0.207 ms for XLA_EXECUTION, a manual frame 0.84 ms of
# CPU against 1.12. XLA_EXECUTION: lwpr's XLA path (`learner_config(..., fused=False)`),
# computing every slot (learn_chunk=0), which beats gathering them where the wide RFs overlap
# (~80% of them take part in an update).
LWPR_EXECUTION = lwpr.Execution(learn_chunk=0, fused=True)
XLA_EXECUTION = lwpr.Execution(learn_chunk=0)


@dataclasses.dataclass(frozen=True)
class DriveConfig:
    """Every default of drive-design.md; static (hashable).

    World: `layout` (training track), texture resolution `px_per_m` and
    `texture_seed`, `car` (speed, wheelbase, lock, dt = 1 / rate: 30 Hz),
    `camera`, `teacher` (pure pursuit with lag and noise; its wheelbase,
    lock and dt must equal the car's), `gist`; `world` (`worlds.WorldRanges`:
    "chapter", the default, or "random" worlds drawn per seed; the ranges'
    own px_per_m sets the random worlds' textures, and the PCA basis is always
    fitted on `layout`). Learning: `pca_dim` (32, the default; 256 is the
    chapter's, `DriveConfig.chapter()`), `w_ref` (init_D from data),
    `learner` ("lwpr" or "mlp"), `lwpr` (LWPR's LWPRConfig: its n_in and n_out
    are set from pca_dim and the one steering output, its norm_in and init_D
    from the data), `mlp` (the network's MLPConfig, `drive_mlp`: n_in, n_out
    set as LWPR's, norm_in and radius from the data), `pred_cutoff` (LWPR's
    prediction cutoff).
    Operator and readiness: `operator`. Protocol: `phases`, `laps_scale` (every
    phase's laps times this: 0.5 for a quick look at the whole protocol), `pca_laps`
    (teacher laps per direction for the PCA basis), start pose jitter per
    seed (`start_s`, `jitter_s`, `jitter_lat`, `jitter_yaw`), `chunk`
    (frames per compiled scan).
    """

    layout: str = "chapter"
    px_per_m: float = 200.0
    texture_seed: int = 0
    car: car.CarConfig = dataclasses.field(default_factory=car.CarConfig)
    camera: camera.CameraConfig = dataclasses.field(default_factory=camera.CameraConfig)
    teacher: teacher.TeacherConfig = dataclasses.field(default_factory=teacher.TeacherConfig)
    gist: _gist.GistConfig = dataclasses.field(default_factory=lambda: _gist.GistConfig(
        sample_steps=GIST_STEPS))
    operator: OperatorConfig = dataclasses.field(default_factory=OperatorConfig)
    pca_dim: int = 32
    pca_laps: float = 1.0
    w_ref: float = 0.02
    lwpr: lwpr.LWPRConfig = dataclasses.field(default_factory=drive_lwpr)
    learner: str = "lwpr"
    mlp: mlp.MLPConfig = dataclasses.field(default_factory=drive_mlp)
    world: _worlds.WorldRanges = dataclasses.field(default_factory=_worlds.WorldRanges)
    pred_cutoff: float = 0.001
    phases: tuple = CHAPTER_PHASES
    laps_scale: float = 1.0
    start_s: float = 0.0
    jitter_s: float = 0.2
    jitter_lat: float = 0.02
    jitter_yaw: float = 0.03
    chunk: int = 150

    def __post_init__(self):
        def bad(name, why):
            raise ValueError(f"DriveConfig.{name}={getattr(self, name)!r}: {why}")

        if self.layout not in track.layouts:
            bad("layout", f"must be one of {sorted(track.layouts)}")
        if not (isinstance(self.px_per_m, (int, float)) and self.px_per_m > 0):
            bad("px_per_m", "must be > 0")
        for name, typ in (("car", car.CarConfig), ("camera", camera.CameraConfig),
                          ("teacher", teacher.TeacherConfig), ("gist", _gist.GistConfig),
                          ("operator", OperatorConfig)):
            if not isinstance(getattr(self, name), typ):
                bad(name, f"must be a {typ.__name__}")
        for name in ("wheelbase", "max_steer_deg", "dt"):
            if not math.isclose(getattr(self.car, name), getattr(self.teacher, name), rel_tol=1e-9):
                bad("teacher", f"teacher.{name}={getattr(self.teacher, name)!r} must equal "
                               f"car.{name}={getattr(self.car, name)!r}")
        n_feat = _gist.n_features(self.gist)
        if isinstance(self.pca_dim, bool) or not isinstance(self.pca_dim, int) \
                or not 1 <= self.pca_dim <= n_feat:
            bad("pca_dim", f"must be an int in [1, {n_feat}] (Gist features)")
        if not (isinstance(self.pca_laps, (int, float)) and self.pca_laps > 0):
            bad("pca_laps", "must be > 0")
        if not (isinstance(self.w_ref, (int, float)) and 0 < self.w_ref < 1):
            bad("w_ref", "must be in (0, 1)")
        if not isinstance(self.lwpr, lwpr.LWPRConfig):
            bad("lwpr", "must be an LWPRConfig")
        if (self.lwpr.n_in, self.lwpr.n_out) != (self.pca_dim, 1):
            try:
                lc = dataclasses.replace(self.lwpr, n_in=self.pca_dim, n_out=1)
            except ValueError as e:
                bad("lwpr", f"with n_in=pca_dim={self.pca_dim}: {e}")
            object.__setattr__(self, "lwpr", lc)
        if self.learner not in LEARNERS:
            bad("learner", f"must be one of {LEARNERS}")
        if not isinstance(self.mlp, mlp.MLPConfig):
            bad("mlp", "must be an mlp.MLPConfig")
        if (self.mlp.n_in, self.mlp.n_out) != (self.pca_dim, 1):
            try:
                mc = dataclasses.replace(self.mlp, n_in=self.pca_dim, n_out=1, norm_in=1.0,
                                         norm_out=1.0)
            except ValueError as e:
                bad("mlp", f"with n_in=pca_dim={self.pca_dim}: {e}")
            object.__setattr__(self, "mlp", mc)
        if not isinstance(self.world, _worlds.WorldRanges):
            bad("world", "must be a worlds.WorldRanges")
        if not (isinstance(self.pred_cutoff, (int, float)) and 0 <= self.pred_cutoff < 1):
            bad("pred_cutoff", "must be in [0, 1)")
        if not isinstance(self.phases, tuple) or not self.phases \
                or not all(isinstance(p, Phase) for p in self.phases):
            bad("phases", "must be a non-empty tuple of Phase")
        names = [p.name for p in self.phases]
        if len(set(names)) != len(names):
            bad("phases", "phase names must be unique")
        for name in ("start_s", "jitter_s", "jitter_lat", "jitter_yaw"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)) or (name != "start_s" and v < 0):
                bad(name, "must be a finite number (>= 0 for a jitter)")
        if isinstance(self.chunk, bool) or not isinstance(self.chunk, int) or self.chunk < 1:
            bad("chunk", "must be an int >= 1")
        if isinstance(self.laps_scale, bool) or not isinstance(self.laps_scale, (int, float)) \
                or not (math.isfinite(self.laps_scale) and self.laps_scale > 0):
            bad("laps_scale", "must be a number > 0")
        if self.random_worlds:
            for p in self.phases:
                if p.look != "indoor":
                    bad("phases", f"phase {p.name!r}: look={p.look!r}; with world=random a "
                                  "phase drives the seed's drawn look ('indoor')")
                if p.layout is not None and p.markers != "a":
                    bad("phases", f"phase {p.name!r} changes both the road and the markers; "
                                  "with world=random a phase changes one of them")
            if self.world.max_corners != MAX_CORNERS:
                bad("world", f"world.max_corners={self.world.max_corners} must equal "
                             f"MAX_CORNERS={MAX_CORNERS}")

    @property
    def random_worlds(self) -> bool:
        """One drawn world per seed (world.world == "random")."""
        return self.world.world == "random"

    @property
    def dt(self) -> float:
        return self.car.dt

    @classmethod
    def chapter(cls, **kw) -> "DriveConfig":
        """The chapter's variant: PCA to 256 dimensions (experiment=drive_chapter)."""
        return cls(**{"pca_dim": 256, **kw})

    def phase_laps(self, ph: Phase) -> float:
        """The laps phase `ph` drives: its own times laps_scale."""
        return ph.laps * self.laps_scale

    def lap_frames(self, length: float, laps: float) -> int:
        """Frames for `laps` laps of a track `length` m long, rounded up to whole chunks."""
        n = laps * length / (self.car.speed * self.dt)
        return int(math.ceil(n / self.chunk)) * self.chunk


# --------------------------------------------------------------------------
# World data (pytrees of arrays shared by every car)
# --------------------------------------------------------------------------


class World(NamedTuple):
    """A track in one driving direction with its ground texture.

    image (H, W) grey (float, or uint8 for drawn worlds); meta:
    `track.GroundMeta` of arrays; trk: the sampled centreline in the travel
    direction; corner_end (MAX_CORNERS,) arclength where each corner ends in
    travel order (NaN: no corner); view: the frame's `camera.View` (None: the
    config's camera as it is); noise_std: the teacher's steering noise (None:
    teacher.noise_std). Drawn worlds set both (`drawn_world`).
    """

    image: jnp.ndarray
    meta: track.GroundMeta
    trk: track.Track
    corner_end: jnp.ndarray
    view: camera.View | None = None
    noise_std: jnp.ndarray | None = None


class Carry(NamedTuple):
    """Per-car loop state: the car, the teacher, the learner's model, the
    operator, and progress bookkeeping (s at the last frame, progress in m
    since the phase started, arclength s0 where it started), the PRNG key."""

    car: car.CarState
    teacher: teacher.TeacherState
    model: object
    op: operator.OperatorState
    s_prev: jnp.ndarray
    progress: jnp.ndarray
    s0: jnp.ndarray
    key: jnp.ndarray


class Perception(NamedTuple):
    """The frozen PCA basis (fit on the teacher laps)."""

    pca: pca.PCA


def _float():
    return jnp.zeros(()).dtype


def corner_ends(trk: track.Track) -> np.ndarray:
    """(MAX_CORNERS,) arclength of the last sample of each corner, + one spacing (NaN padded)."""
    cid = np.asarray(trk.corner)
    s = np.asarray(trk.s, float)
    ds = float(trk.length) / cid.size
    out = np.full(MAX_CORNERS, np.nan)
    nxt = np.roll(cid, -1)
    ends = np.flatnonzero((cid >= 0) & (nxt != cid))
    if ends.size > MAX_CORNERS:
        raise ValueError(f"a layout with {ends.size} corners exceeds MAX_CORNERS={MAX_CORNERS}")
    for i in ends:
        out[cid[i]] = (s[i] + ds) % float(trk.length)
    return out


def _layout(cfg: DriveConfig, ph: Phase) -> track.Layout:
    lay = track.layouts[ph.layout or cfg.layout]
    return lay.reversed() if ph.direction == "ccw" else lay


@functools.lru_cache(maxsize=8)
def _ground(lay: track.Layout, look: str, markers: str, px_per_m: float, seed: int) -> track.Ground:
    """Texture of a layout; drawn from its clockwise (given) orientation so
    that both directions drive over the same ground."""
    return track.texture(track.build(lay), look=look, markers=markers, px_per_m=px_per_m, seed=seed)


def make_worlds(cfg: DriveConfig, phases: bool = True) -> dict:
    """{phase name: World} plus 'pca_cw' / 'pca_ccw' (training track, given
    look), textures padded to one shape so that every phase shares a compile
    (phases=False: the two PCA worlds alone)."""
    specs = {}
    base = track.layouts[cfg.layout]
    specs["pca_cw"] = (base, base, "indoor", "a")
    specs["pca_ccw"] = (base.reversed(), base, "indoor", "a")
    for ph in (cfg.phases if phases else ()):
        lay0 = track.layouts[ph.layout or cfg.layout]
        specs[ph.name] = (_layout(cfg, ph), lay0, ph.look, ph.markers)
    grounds = {k: _ground(lay0, look, mk, float(cfg.px_per_m), int(cfg.texture_seed))
               for k, (_, lay0, look, mk) in specs.items()}
    H = max(g.image.shape[0] for g in grounds.values())
    W = max(g.image.shape[1] for g in grounds.values())
    f = _float()
    worlds = {}
    for k, (lay, _, _, _) in specs.items():
        g = grounds[k]
        img = np.full((H, W), g.fill, np.float64)
        img[:g.image.shape[0], :g.image.shape[1]] = g.image
        trk = track.build(lay)
        trk = jax.tree_util.tree_map(lambda a: jnp.asarray(a, f) if jnp.issubdtype(
            jnp.asarray(a).dtype, jnp.floating) else jnp.asarray(a), trk)
        meta = track.GroundMeta(jnp.asarray(g.px_per_m, f),
                                (jnp.asarray(g.origin[0], f), jnp.asarray(g.origin[1], f)),
                                jnp.asarray(g.fill, f))
        worlds[k] = World(jnp.asarray(img, f), meta, trk, jnp.asarray(corner_ends(trk), f))
    return worlds


def ground_of(cfg: DriveConfig, ph: Phase, seed: int = 0) -> track.Ground:
    """The (unpadded) ground texture a phase drives on (for figures); with
    world="random" the one of world `seed`."""
    if cfg.random_worlds:
        return _worlds.ground(phase_spec(cfg, ph, seed), cfg.world)
    lay0 = track.layouts[ph.layout or cfg.layout]
    return _ground(lay0, ph.look, ph.markers, float(cfg.px_per_m), int(cfg.texture_seed))


def _variant(ph: Phase) -> str:
    """Which of a drawn world's versions a phase drives: "base", "markers" or "road"."""
    return "road" if ph.layout is not None else ("markers" if ph.markers != "a" else "base")


def phase_spec(cfg: DriveConfig, ph: Phase, seed: int) -> _worlds.WorldSpec:
    """The drawn world (world="random") that phase `ph` of seed `seed` drives."""
    spec = _worlds.draw(cfg.world, seed)
    v = _variant(ph)
    return spec if v == "base" else _worlds.changed(spec, cfg.world, v)


def drawn_world(data: _worlds.WorldData, direction: str) -> World:
    """The scenario's World of a built (or stacked) drawn world in a travel direction:
    "cw" as drawn, "ccw" reversed; with its View and teacher noise."""
    rev = direction == "ccw"
    return World(image=data.image, meta=data.meta, trk=data.trk_rev if rev else data.trk,
                 corner_end=data.corner_end_rev if rev else data.corner_end, view=data.view,
                 noise_std=data.teacher_noise_std)


def make_drawn_worlds(cfg: DriveConfig, seed_ids) -> tuple:
    """({variant: stacked WorldData}, per-seed facts) of the seeds' drawn worlds
    (world="random"): each variant the phases need, built per seed and stacked."""
    f = _float()
    base = [_worlds.draw(cfg.world, int(s)) for s in seed_ids]
    specs = {"base": base}
    for ph in cfg.phases:
        v = _variant(ph)
        if v not in specs:
            specs[v] = [_worlds.changed(sp, cfg.world, v) for sp in base]
    data = {v: _worlds.stack_worlds([_worlds.build(sp, cfg.world, f) for sp in sps])
            for v, sps in specs.items()}
    facts = []
    for i, sp in enumerate(base):
        lay = sp.layout
        d = dict(seed=int(sp.seed), tiles=len(lay.tiles), corners=sum(k != "S" for k in lay.tiles),
                 left_corners=sum(k == "L" for k in lay.tiles), lane_width=float(lay.lane_width),
                 ground=sp.look.ground, road=sp.look.road, markers=sp.markers.kind,
                 gain=sp.gain, offset=sp.offset, gamma=sp.gamma, d_height=sp.d_height,
                 d_pitch_deg=sp.d_pitch_deg, teacher_noise_std=sp.teacher_noise_std)
        if "markers" in specs:
            d["changed_markers"] = specs["markers"][i].markers.kind
        if "road" in specs:
            d["changed_road_tiles"] = len(specs["road"][i].layout.tiles)
        facts.append(d)
    return data, facts


# --------------------------------------------------------------------------
# The online loop: one frame
# --------------------------------------------------------------------------


def _wrap(d, L):
    return jnp.mod(d + L / 2, L) - L / 2


def corners_done(world: World, s0, progress):
    """Corners completed after driving `progress` m from arclength s0:
    corner k ends d_k = (end_k - s0) mod L ahead; passed floor((p - d_k)/L) + 1 times."""
    L = world.trk.length
    valid = ~jnp.isnan(world.corner_end)
    d = jnp.mod(jnp.where(valid, world.corner_end, 0.0) - s0, L)
    n = jnp.floor((progress - d) / L) + 1.0
    return jnp.sum(jnp.where(valid & (progress >= d), n, 0.0)).astype(jnp.int32)


def perceive(cfg: DriveConfig, world: World, per: Perception, pose):
    """Camera image -> Gist -> PCA vector of one car."""
    img = camera.render(cfg.camera, world.image, world.meta, pose, view=world.view)
    return pca.project(per.pca, _gist.gist(cfg.gist, img))


def frame(cfg: DriveConfig, lc, world: World, per: Perception, c: Carry, demo_corners, learn):
    """One frame of the online loop for one car; returns (carry, record).

    `lc` is the learner's config (`learner_config`). The operator decides
    this frame's mode from the current pose (corners completed, cross-track
    error) and the system's readiness (`learner.readiness` above w_cut and
    the confidence under conf_max); autonomous frames execute the learner's
    prediction, the others the teacher's command, which then trains the
    learner when `learn`.
    """
    pose = car.pose(c.car)
    z = perceive(cfg, world, per, pose)
    y, conf = _learner.predict(lc, c.model, z)
    w_max = _learner.readiness(lc, c.model, z)
    is_ready = operator.ready(cfg.operator, w_max, conf[0])
    u_pred = jnp.clip(y[0], -1.0, 1.0)

    key, k_teach = jax.random.split(c.key)
    t_state, u_teach = teacher.step(cfg.teacher, c.teacher, world.trk, c.car, k_teach,
                                    noise_std=world.noise_std)

    ct, s, _ = track.locate(world.trk, pose[:2])
    L = world.trk.length
    progress = c.progress + _wrap(s - c.s_prev, L)
    corners = corners_done(world, c.s0, progress)

    op = operator.step(cfg.operator, c.op, cross_track=ct, half_lane=world.trk.half_width,
                       dt=cfg.dt, demo_done=corners >= demo_corners, is_ready=is_ready)
    auto = op.mode == AUTONOMOUS
    u_exec = jnp.where(auto, u_pred, u_teach)
    train = (~auto) & learn
    ls = jax.lax.cond(train, lambda st: _learner.update(lc, st, z, u_teach[None])[0],
                      lambda st: st, c.model)
    new_car = car.step(cfg.car, c.car, u_exec)

    rec = dict(x=pose[0], y=pose[1], yaw=pose[2], cross_track=ct, progress=progress / L,
               corners=corners, mode=op.mode, released=op.released, ready=is_ready,
               u_teacher=u_teach, u_pred=u_pred, conf=conf[0], pred_valid=conf[0] < 1e19,
               u_exec=u_exec, trained=train, w_max=w_max, n_rfs=_learner.size(lc, ls))
    return Carry(new_car, t_state, ls, op, s, progress, c.s0, key), rec


def _scan(cfg, lc, n, world, per, carry, demo_corners, learn):
    def body(cc, _):
        return frame(cfg, lc, world, per, cc, demo_corners, learn)

    return jax.lax.scan(body, carry, None, length=n)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def run_chunk(cfg, lc, n, world, per, carry, demo_corners, learn):
    """`n` frames of one car (jitted; cfg, lc, n static)."""
    return _scan(cfg, lc, n, world, per, carry, demo_corners, learn)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def run_chunk_batch(cfg, lc, n, world, per, carry, demo_corners, learn):
    """`n` frames of a batch of cars (carry with a leading axis), one shared world."""
    f = lambda cc: _scan(cfg, lc, n, world, per, cc, demo_corners, learn)  # noqa: E731
    return jax.vmap(f)(carry)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def run_chunk_worlds(cfg, lc, n, world, per, carry, demo_corners, learn):
    """`n` frames of a batch of cars, each in its own world (world and carry
    with a leading axis: one compiled program for every seed's world)."""
    f = lambda w, cc: _scan(cfg, lc, n, w, per, cc, demo_corners, learn)  # noqa: E731
    return jax.vmap(f)(world, carry)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def run_chunk_loop(cfg, lc, n, own_worlds, world, per, carry, demo_corners, learn):
    """`n` frames of a batch of cars, each car in its own loop (`jax.lax.map` over the
    cars, jlearn.runner.lanes' "loop"): a car's learner update runs only on its training frames
    and its Gist on its own frame, where lanes in lockstep compute both for every car.
    own_worlds: world has a leading axis (one per car), else the cars share it."""
    if own_worlds:
        return jax.lax.map(lambda wc: _scan(cfg, lc, n, wc[0], per, wc[1], demo_corners,
                                            learn), (world, carry))
    return jax.lax.map(lambda cc: _scan(cfg, lc, n, world, per, cc, demo_corners, learn),
                       carry)


def _part(tree, i: int, size: int):
    return jax.tree_util.tree_map(lambda a: a[i * size:(i + 1) * size], tree)


def _pad_to(tree, total: int):
    """Leading axis padded to `total` by repeating the last entry."""
    def pad(a):
        extra = total - a.shape[0]
        return a if extra == 0 else jnp.concatenate([a, jnp.repeat(a[-1:], extra, axis=0)])
    return jax.tree_util.tree_map(pad, tree)


# --------------------------------------------------------------------------
# Teacher laps and the frozen PCA basis
# --------------------------------------------------------------------------


def _teacher_scan(cfg, n, world, car0, t0, key):
    """Teacher drives n frames; returns the Gist vectors and poses."""

    def body(st, _):
        cs, ts, k = st
        k, kt = jax.random.split(k)
        pose = car.pose(cs)
        img = camera.render(cfg.camera, world.image, world.meta, pose)
        g = _gist.gist(cfg.gist, img)
        ts, u = teacher.step(cfg.teacher, ts, world.trk, cs, kt)
        return (car.step(cfg.car, cs, u), ts, k), (g, pose)

    _, (G, P) = jax.lax.scan(body, (car0, t0, key), None, length=n)
    return G, P


_teacher_scan_jit = jax.jit(_teacher_scan, static_argnums=(0, 1))


def teacher_laps(cfg: DriveConfig, worlds: dict, key):
    """Gist vectors (n, n_features) of the teacher's laps in both directions."""
    f = _float()
    out = []
    for i, name in enumerate(("pca_cw", "pca_ccw")):
        w = worlds[name]
        n = cfg.lap_frames(float(w.trk.length), cfg.pca_laps)
        c0 = car.from_pose(track.pose_at(w.trk, jnp.asarray(cfg.start_s, f)))
        G, _ = _teacher_scan_jit(cfg, n, w, c0, teacher.init(cfg.teacher, f),
                                 jax.random.fold_in(key, i))
        out.append(G)
    return jnp.concatenate(out, axis=0)


def median_sq_dist(Z, max_rows: int = 2000) -> float:
    """Median squared Euclidean distance over distinct pairs of rows of Z (NumPy)."""
    Z = np.asarray(Z, np.float64)
    if Z.shape[0] > max_rows:
        Z = Z[np.linspace(0, Z.shape[0] - 1, max_rows).astype(int)]
    sq = np.sum(Z * Z, axis=1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * Z @ Z.T, 0.0)
    iu = np.triu_indices(Z.shape[0], k=1)
    return float(np.median(d2[iu]))


def fit_perception(cfg: DriveConfig, G):
    """(Perception, LWPRConfig, info) from the teacher-lap Gist vectors G.

    norm_in = range of the first principal component (one shared scale);
    init_D = -2 ln(w_ref) / d2_med over the normalised PCA vectors, so that
    a point at the median distance activates a fresh RF with w = w_ref.
    """
    p = pca.fit(G, cfg.pca_dim)
    Z = np.asarray(jax.vmap(lambda g: pca.project(p, g))(G), np.float64)
    norm_in = float(Z[:, 0].max() - Z[:, 0].min())
    if not norm_in > 0:
        raise ValueError("fit_perception: the first principal component has zero range")
    d2 = median_sq_dist(Z / norm_in)
    init_D = -2.0 * math.log(cfg.w_ref) / d2
    lcfg = dataclasses.replace(cfg.lwpr, norm_in=norm_in, init_D=init_D)
    info = dict(norm_in=norm_in, d2_med=d2, init_D=init_D, n_pca_frames=int(G.shape[0]),
                explained=float(np.sum(np.asarray(p.variances)) /
                                np.sum(np.var(np.asarray(G, np.float64), axis=0, ddof=1))))
    return Perception(p), lcfg, info


# --------------------------------------------------------------------------
# Phases
# --------------------------------------------------------------------------


def start_pose(cfg: DriveConfig, world: World, key):
    """Pose at the track's start with the seed's jitter (along, across, heading)."""
    f = _float()
    k1, k2, k3 = jax.random.split(key, 3)
    s = cfg.start_s + cfg.jitter_s * jax.random.uniform(k1, (), f)
    lat = cfg.jitter_lat * jax.random.normal(k2, (), f)
    p = track.pose_at(world.trk, s, lat)
    return p.at[2].add(cfg.jitter_yaw * jax.random.normal(k3, (), f))


def turn_pose(world: World, pose):
    """The car placed on the lane centre where it is, heading along `world`'s travel direction."""
    _, s, _ = track.locate(world.trk, pose[:2])
    return track.pose_at(world.trk, s)


def phase_carry(cfg: DriveConfig, ph: Phase, world: World, pose, ls, key):
    """Carry at a phase start: given pose, fresh teacher and operator, progress 0."""
    f = _float()
    _, s, _ = track.locate(world.trk, pose[:2])
    return Carry(car=car.from_pose(pose), teacher=teacher.init(cfg.teacher, f), model=ls,
                 op=operator.init(ph.demo_corners == 0), s_prev=s,
                 progress=jnp.zeros((), f), s0=s, key=key)


def _placement(prev: Phase | None, ph: Phase, cfg: DriveConfig) -> str:
    if prev is None or ph.place == "start" or (ph.layout or cfg.layout) != (prev.layout or cfg.layout):
        return "start"
    return "turn" if ph.direction != prev.direction else "continue"


def run_phase(cfg, lc, world, per, carry, ph: Phase, batched, log=None, n=None,
              lanes: str = "auto"):
    """Run one phase of `n` frames (default: ph.laps of world's track) in chunks;
    returns (carry, records {field: (B?, T)}). batched: False (one car), True
    (cars sharing `world`) or "worlds" (world with a leading axis, one per car).
    lanes (jlearn.runner.lanes): how a batch advances, "vmap" (lockstep) or "loop" (each car
    in its own loop; on a CPU the cars split into one group per core, each group's
    chunks dispatched from a host thread of its own); "auto" loops on a single CPU
    device. A car's numbers do not depend on its group or the mode beyond rounding."""
    n = cfg.lap_frames(float(world.trk.length), cfg.phase_laps(ph)) if n is None else n
    demo = jnp.asarray(ph.demo_corners, jnp.int32)
    learn = jnp.asarray(ph.learn)
    chunks = n // cfg.chunk
    own = batched == "worlds"
    mode = _lanes.resolve(lanes, True) if batched else None
    if not batched:
        fn = run_chunk
    elif mode == "vmap":
        fn = run_chunk_worlds if own else run_chunk_batch
    else:
        def fn(c_, l_, n_, w, p, cc, d, le):
            return run_chunk_loop(c_, l_, n_, own, w, p, cc, d, le)
    B = jax.tree_util.tree_leaves(carry)[0].shape[0] if batched else 1
    parts = _lanes.host_parts(mode, B) if mode == "loop" else 1
    size = -(-B // parts)
    if parts > 1:
        carry = _pad_to(carry, size * parts)
        if own:
            world = _pad_to(world, size * parts)
    groups = [(_part(world, i, size) if own else world, _part(carry, i, size))
              for i in range(parts)] if parts > 1 else [(world, carry)]
    t0 = time.time()
    done = [0] * parts
    lock = threading.Lock()
    x64 = bool(jax.config.jax_enable_x64)  # a thread-local setting: the workers take the caller's

    def advance(i, w, c, k0):
        with jax.enable_x64(x64):
            return _advance(i, w, c, k0)

    def _advance(i, w, c, k0):
        recs = []
        for k in range(k0, chunks):
            c, r = fn(cfg, lc, cfg.chunk, w, per, c, demo, learn)
            recs.append(jax.tree_util.tree_map(np.asarray, r))
            with lock:
                done[i] = k + 1
                low = min(done)
                if log is not None and i == 0 and (k + 1) % max(1, chunks // 4) == 0:
                    log(f"  {ph.name}: {low * cfg.chunk}/{n} frames, {time.time() - t0:.0f} s")
        return c, recs

    if parts == 1:
        outs = [advance(0, *groups[0], 0)]
    else:
        # the first chunk of group 0 compiles the program before the threads start, and
        # runs beside them (dispatched without waiting for its result)
        c0, r0 = fn(cfg, lc, cfg.chunk, groups[0][0], per, groups[0][1], demo, learn)
        starts = [(groups[0][0], c0, 1)] + [(w, c, 0) for w, c in groups[1:]]
        with ThreadPoolExecutor(parts) as pool:
            outs = list(pool.map(lambda a: advance(a[0], *a[1]), enumerate(starts)))
        outs[0] = (outs[0][0], [jax.tree_util.tree_map(np.asarray, r0)] + outs[0][1])
    axis = 1 if batched else 0
    recs = [{k: np.concatenate([r[k] for r in o[1]], axis=axis) for k in o[1][0]}
            for o in outs]
    rec = {k: np.concatenate([r[k] for r in recs], axis=0)[:B] for k in recs[0]} \
        if parts > 1 else recs[0]
    carry = outs[0][0] if parts == 1 else jax.tree_util.tree_map(
        lambda *a: jnp.concatenate(a)[:B], *[o[0] for o in outs])
    return carry, rec


def learner_config(cfg: DriveConfig, lcfg: lwpr.LWPRConfig, fused: bool = True):
    """The learner of the scenario (cfg.learner) with its data-set scales: LWPR's
    fitted LWPRConfig with the prediction cutoff (fused: through the fused kernel,
    LWPR_EXECUTION, which the learner itself replaces by lwpr's XLA path, with one line
    saying why, where the backend's kernel does not take the model, e.g. the chapter's 256
    inputs; else lwpr's XLA path, XLA_EXECUTION), or the network with LWPR's norm_in and radius = 1 / sqrt(init_D)
    (`drive_mlp`)."""
    if not isinstance(fused, bool):
        raise ValueError(f"learner_config: fused={fused!r} must be a bool")
    if cfg.learner == "lwpr":
        return _learner.LWPRLearner(lcfg, cutoff=cfg.pred_cutoff,
                                    execution=LWPR_EXECUTION if fused else XLA_EXECUTION)
    return dataclasses.replace(cfg.mlp, norm_in=float(lcfg.norm_in),
                               radius=1.0 / math.sqrt(float(lcfg.init_D)))


MODEL_STREAM = 0x6D6F64  # fold_in(key, MODEL_STREAM): the stream of the learners' init keys


def seed_keys(key, seed_ids):
    """(run keys, model keys) of seeds `seed_ids`: seed i's keys are fold_in(., i), the
    same at any batch size; run keys from the second half of split(key), model keys
    (the learner's init) from fold_in(key, MODEL_STREAM)."""
    _, k_run = jax.random.split(key)
    k_model = jax.random.fold_in(key, MODEL_STREAM)
    ids = jnp.asarray(seed_ids)
    return (jax.vmap(lambda i: jax.random.fold_in(k_run, i))(ids),
            jax.vmap(lambda i: jax.random.fold_in(k_model, i))(ids))


def training_length(cfg: DriveConfig) -> float:
    """Lap length (m) of the training layout: a phase's laps with world="random"."""
    return float(track.build(track.layouts[cfg.layout]).length)


def run_scenario(cfg: DriveConfig, key=None, seeds: int = 1, log=None, first_seed: int = 0,
                 lanes: str = "auto", fused: bool = True):
    """The whole protocol: teacher laps -> PCA -> phases, for seeds first_seed,
    ..., first_seed + seeds - 1; lanes: how several seeds advance (`run_phase`);
    fused: LWPR through the fused kernel, else lwpr's XLA path (`learner_config`).
    Returns a dict with 'phases' {name: records
    (seeds, T) per field}, 'starts' {name: Carry at the phase's first frame},
    'lwpr_cfg' (the fitted LWPRConfig), 'learner_cfg', 'learner_state' (at the
    end), 'perception', 'worlds', 'seed_ids', 'world_facts' (world="random":
    one dict per seed; else None), 'info' (PCA facts), 'timing', 'lwpr_path' (what LWPR
    ran through: "fused", "xla" where the kernel does not take the model; None: the MLP)."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"run_scenario: seeds must be an int >= 1, got {seeds!r}")
    if isinstance(first_seed, bool) or not isinstance(first_seed, int) or first_seed < 0:
        raise ValueError(f"run_scenario: first_seed must be an int >= 0, got {first_seed!r}")
    if not isinstance(fused, bool):
        raise ValueError(f"run_scenario: fused={fused!r} must be a bool")
    _lanes.check(lanes)
    key = jax.random.PRNGKey(0) if key is None else key
    log = log or (lambda *_: None)
    t_start = time.time()
    drawn = cfg.random_worlds
    seed_ids = list(range(first_seed, first_seed + seeds))
    worlds = make_worlds(cfg, phases=not drawn)
    facts = None
    if drawn:
        t = time.time()
        data, facts = make_drawn_worlds(cfg, seed_ids)
        for ph in cfg.phases:
            worlds[ph.name] = drawn_world(data[_variant(ph)], ph.direction)
        log(f"{seeds} world(s) drawn and built in {time.time() - t:.0f} s")
    k_pca, _ = jax.random.split(key)
    t = time.time()
    G = teacher_laps(cfg, worlds, k_pca)
    per, lcfg, info = fit_perception(cfg, G)
    lc = learner_config(cfg, lcfg, fused)
    info["t_pca_s"] = time.time() - t
    log(f"PCA from {G.shape[0]} teacher frames: norm_in {info['norm_in']:.4g}, "
        f"d2_med {info['d2_med']:.4g}, init_D {info['init_D']:.4g} ({info['t_pca_s']:.0f} s)")
    batched = "worlds" if drawn else seeds > 1
    keys, mkeys = seed_keys(key, seed_ids)  # seed i: same keys at any batch size
    ls = jax.vmap(lambda k: _learner.init(lc, k))(mkeys)
    if not batched:
        ls = jax.tree_util.tree_map(lambda a: a[0], ls)
    n_fixed = training_length(cfg) if drawn else None
    out, starts, prev, carry = {}, {}, None, None
    timing = {}
    for pi, ph in enumerate(cfg.phases):
        world = worlds[ph.name]
        how = _placement(prev, ph, cfg)
        pk = jax.vmap(lambda k: jax.random.fold_in(k, pi))(keys)
        if how == "start":
            if drawn:
                poses = jax.vmap(_worlds.start_pose)(data[_variant(ph)], world.trk)
            else:
                poses = jax.vmap(lambda k: start_pose(cfg, world, k))(pk)
        else:
            poses = car.pose(carry.car) if batched else car.pose(carry.car)[None]
            if how == "turn":
                poses = (jax.vmap(turn_pose)(world, poses) if drawn
                         else jax.vmap(lambda p: turn_pose(world, p))(poses))
        lsb = ls if batched else jax.tree_util.tree_map(lambda a: a[None], ls)
        if drawn:
            cb = jax.vmap(lambda w, p, l, k: phase_carry(cfg, ph, w, p, l, k))(world, poses,
                                                                              lsb, pk)
        else:
            cb = jax.vmap(lambda p, l, k: phase_carry(cfg, ph, world, p, l, k))(poses, lsb, pk)
        carry = cb if batched else jax.tree_util.tree_map(lambda a: a[0], cb)
        starts[ph.name] = carry
        t = time.time()
        n = cfg.lap_frames(n_fixed, cfg.phase_laps(ph)) if drawn else None
        carry, rec = run_phase(cfg, lc, world, per, carry, ph, batched, log, n=n, lanes=lanes)
        timing[ph.name] = time.time() - t
        if not batched:
            rec = {k: v[None] for k, v in rec.items()}
        out[ph.name] = rec
        ls = carry.model
        log(f"phase {ph.name}: {rec['mode'].shape[1]} frames in {timing[ph.name]:.0f} s, "
            f"model size {rec['n_rfs'][:, -1].tolist()}")
        prev = ph
    timing["total"] = time.time() - t_start
    path = None if cfg.learner != "lwpr" else (
        "fused" if isinstance(ls, _fused.KState) else "xla")
    return dict(phases=out, lwpr_cfg=lcfg, learner_cfg=lc, info=info, timing=timing,
                worlds=worlds, learner_state=ls, perception=per, starts=starts,
                seed_ids=seed_ids, world_facts=facts, lwpr_path=path)


# --------------------------------------------------------------------------
# Experiment: the scenario's arrays and metrics
# --------------------------------------------------------------------------


def phase_tables(cfg: DriveConfig, records: dict, lane_widths: dict, seed_ids=None) -> list:
    """Metric rows (one per phase and seed) of frame records {phase: {field: (seeds, T)}};
    lane_widths {phase: m, or one width per seed}; seed_ids: the seeds' numbers
    (default 0, 1, ...)."""
    rows = []
    for ph in cfg.phases:
        rec = records[ph.name]
        lw = lane_widths[ph.name]
        for sd in range(rec["mode"].shape[0]):
            r1 = {k: v[sd] for k, v in rec.items()}
            w = float(lw[sd]) if isinstance(lw, (list, tuple, np.ndarray)) else float(lw)
            rows.append(metrics.phase_metrics(r1, dt=cfg.dt, lane_width=w, name=ph.name,
                                              seed=sd if seed_ids is None else int(seed_ids[sd])))
    return rows


def mean_rows(rows: list, cfg: DriveConfig) -> list:
    """One row per phase: the mean over seeds of every metric."""
    out = []
    for ph in cfg.phases:
        sel = [r for r in rows if r["phase"] == ph.name]
        m = {"phase": ph.name, "seed": "mean"}
        for k, _ in metrics.COLUMNS[2:]:
            vals = np.asarray([r[k] for r in sel], float)
            # a metric undefined in every seed (NaN) stays NaN
            m[k] = float(np.nanmean(vals)) if np.any(~np.isnan(vals)) else float("nan")
        out.append(m)
    return out


def phase_frames(cfg: DriveConfig) -> dict:
    """{phase: frames} the scenario records for each phase (its shapes, without running)."""
    if cfg.random_worlds:
        n = training_length(cfg)
        return {ph.name: cfg.lap_frames(n, cfg.phase_laps(ph)) for ph in cfg.phases}
    return {ph.name: cfg.lap_frames(float(track.build(_layout(cfg, ph)).length),
                                    cfg.phase_laps(ph))
            for ph in cfg.phases}


def lane_widths(cfg: DriveConfig, worlds: dict) -> dict:
    """{phase: lane width (m)} of the worlds a scenario drove; with world="random" a
    list, one width per seed."""
    out = {}
    for ph in cfg.phases:
        hw = np.asarray(worlds[ph.name].trk.half_width, float)
        out[ph.name] = (2.0 * hw).tolist() if hw.ndim else 2.0 * float(hw)
    return out


def run_experiment(cfg: DriveConfig, seeds: int = 1, key=None, log=print,
                   first_seed: int = 0, lanes: str = "auto", fused: bool = True) -> dict:
    """Run the scenario (`run_scenario`); returns its frame records and metrics, writes nothing.

    'records' {phase: {field: (seeds, T)}}, 'rows' (per phase and seed), 'mean_rows'
    (per phase, over seeds), 'claims' (`metrics.claims`), 'lane_widths', 'lwpr_cfg',
    'learner_cfg', 'seed_ids', 'world_facts', 'info' (PCA facts), 'timing', 'lwpr_path',
    'frames' {phase: T}.
    """
    res = run_scenario(cfg, key=key, seeds=seeds, log=log, first_seed=first_seed, lanes=lanes,
                       fused=fused)
    widths = lane_widths(cfg, res["worlds"])
    rows = phase_tables(cfg, res["phases"], widths, res["seed_ids"])
    return dict(records=res["phases"], rows=rows, mean_rows=mean_rows(rows, cfg),
                claims=metrics.claims(rows), lane_widths=widths, lwpr_cfg=res["lwpr_cfg"],
                learner_cfg=res["learner_cfg"], info=res["info"], timing=res["timing"],
                seeds=seeds, seed_ids=res["seed_ids"], world_facts=res["world_facts"],
                lwpr_path=res["lwpr_path"],
                frames={ph: int(rec["mode"].shape[1]) for ph, rec in res["phases"].items()})
