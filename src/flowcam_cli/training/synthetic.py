"""Synthetic scenes with exact ground truth: a small numpy ray-caster.

Used by the tests, the bundled example video, on-the-fly training data (thousands of random
scenes, one per seed) and the benchmarks. Rendering is numpy only; OpenCV is used only to
write files.

Conventions (DESIGN.md §5)
--------------------------
- **World frame**: metres, **y axis pointing down** (along gravity), x and z horizontal. The
  floor / ground is the plane y = 0 and everything above it has y < 0. With this choice a
  level camera looking along +z has the identity rotation.
- **Camera axes**: OpenCV, x right, y down, z forward.
- **Poses**: `world_from_cam` (frame, 4, 4) float64 maps camera coordinates to world
  coordinates, X_world = R @ X_cam + t.
- **Intrinsics**: K (3, 3) in pixels at (height, width); pixel (row i, col j) has its centre at
  (x = j + 0.5, y = i + 0.5), and the ray of pixel (i, j) goes through K^-1 [j + 0.5, i + 0.5, 1].
- **Depth** is **z-depth**: the camera-frame z of the first surface hit along the pixel-centre
  ray (not the distance along the ray). It is exact for the analytic geometry (float64 ray
  casting, stored as float32), finite and > 0 for every pixel: each scene is closed (room walls,
  or a ground plane inside a far backdrop sphere).
- **Textures** are solid (3-D, world-space) procedural textures, so a surface point has the same
  colour in every view: equal-amplitude multi-octave value noise (a random 32^3 lattice table,
  decorrelated per octave and per scene by random rotations and offsets), per-object colour
  palettes, noise spots, stripes and checks. They are band-limited per pixel: each octave fades
  out as its lattice cell shrinks below ~3 pixels of the pixel's footprint on the surface (from
  z-depth and surface slant), so there is no visible texture aliasing at any resolution. That
  fade is the only view dependence (it changes slowly with distance; negligible between nearby
  frames).
- **Shading** is Lambertian from one fixed directional light plus ambient, with no shadows and
  no specular term, so brightness constancy holds between frames.
- **Scenes** (`make_scene`): "room" (inside of a long box with furniture along the walls) and
  "ground" (a ground plane with objects inside a far backdrop sphere), each with a central object
  on a pedestal. Cameras (`make_trajectory`) move only inside the scene's free region, which no
  object but the central one enters, and keep away from the central object.

Shapes use the vocabulary `frame`, `height`, `width`, `point`, `xyz=3`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from flowcam_cli.errors import ConfigError, ExportError

TRAJECTORY_KINDS = ("forward", "orbit", "pan", "shake", "static")
SCENE_KINDS = ("room", "ground")

_EPS_T = 1e-4  # smallest accepted hit parameter (metres of camera z)
_LACUNARITY = 2.4  # frequency ratio between noise octaves (2.4 rather than 2: fewer octaves, faster)
_MAX_OCTAVES = 12
_LATTICE = 32  # the value-noise lattice repeats every 32 cells (hidden by per-octave rotations)
# An octave has full weight while its lattice cell covers >= 2**_FADE_FULL pixels and fades out
# linearly in log2 until the cell covers 2**(_FADE_FULL - 1) pixels (2.8 px -> 1.4 px). Measured
# against 4x4 supersampling of the same texture at 192x144 (seed 0, both scenes): 0.4-0.6 grey
# levels mean difference away from silhouettes, 95th percentile <= 2 (with the fade half an
# octave finer: 0.6-1.0 and up to 3.3, mostly on grazing floors), so the texture needs no
# supersampling.
_FADE_FULL = 1.5
_NOISE_STD = 0.4  # standard deviation of one octave of _value_noise (measured)
_REFERENCE_OCTAVES = 5  # the noise sum has unit variance with this many octaves present
_AMBIENT = 0.62
_DIFFUSE = 0.38


# ----------------------------------------------------------------------------------------------
# Scene description
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Material:
    """Procedural solid texture parameters of one surface.

    palette: (colour=3, rgb=3) in [0, 1]: two base colours mixed by noise, and an accent
        colour used by the pattern and by noise spots.
    base_freq: noise lattice cells per metre of the lowest octave.
    pattern: 0 none, 1 stripes (warped by noise), 2 checks (axis-aligned 3-D checkerboard).
    pattern_freq: stripe / check cycles per metre; pattern_dir: (xyz=3) unit stripe normal.
    """

    palette: np.ndarray
    base_freq: float
    offset: np.ndarray
    pattern: int = 0
    pattern_freq: float = 1.0
    pattern_dir: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    pattern_strength: float = 0.0
    gain: float = 1.2
    spots: float = 0.4


@dataclass(frozen=True, eq=False)
class Primitive:
    """One analytic surface.

    kind: "sphere" (size = radius in every entry), "box" (size = half extents in the local
        frame), "cylinder" (axis = local y; size = (radius, half height, radius)) or "plane"
        (through `center` with normal `rotation @ (0, -1, 0)`; visible from the side the normal
        points to; size unused).
    center: (xyz=3) world position; rotation: (3, 3) world_from_local.
    inside: the camera is inside (room box, backdrop sphere): the far hit is the visible one and
        normals point inwards.
    materials: one material index, or six for a box, one per face (-x, +x, -y, +y, -z, +z).
    """

    kind: str
    center: np.ndarray
    rotation: np.ndarray
    size: np.ndarray
    materials: tuple[int, ...]
    inside: bool = False


@dataclass(frozen=True, eq=False)
class Scene:
    """A randomised scene: primitives, materials, light, and where cameras may go.

    center: (xyz=3) the central object's centre, the orbit target.
    free_half: (2,) half sizes in x and z of the rectangle around `center` in which cameras may
        move; no object but the central one reaches within 0.3 m of it.
    keep_out: cameras stay at least this far (horizontally) from `center`.
    eye_height: typical camera y (negative: above the floor); y_range: allowed camera y range.
    octave_rotation: (octave, 3, 3) and octave_offset: (octave, xyz=3): per-scene decorrelation
        of the noise octaves (so every seed has different textures).
    """

    kind: str
    seed: int
    primitives: tuple[Primitive, ...]
    materials: tuple[Material, ...]
    light_dir: np.ndarray
    center: np.ndarray
    free_half: np.ndarray
    keep_out: float
    eye_height: float
    y_range: tuple[float, float]
    octave_rotation: np.ndarray
    octave_offset: np.ndarray


@dataclass
class SyntheticSequence:
    """A rendered sequence with exact ground truth.

    images: (frame, height, width, 3) uint8 RGB.
    depth: (frame, height, width) float32 z-depth, > 0 everywhere.
    world_from_cam: (frame, 4, 4) float64, OpenCV camera axes.
    intrinsics: (3, 3) float64 pixels at (height, width).
    kind, scene, seed, fps, supersample, motion_scale: how it was made (`render_sequence`).
    """

    images: np.ndarray
    depth: np.ndarray
    world_from_cam: np.ndarray
    intrinsics: np.ndarray
    kind: str
    scene: str
    seed: int
    fps: float
    supersample: int = 1
    motion_scale: float = 1.0

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])


# ----------------------------------------------------------------------------------------------
# Small rotation helpers
# ----------------------------------------------------------------------------------------------


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_ypr(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """world_from_cam rotation of a camera with heading `yaw` (about world y; 0 looks along +z,
    pi/2 along +x), `pitch` (positive looks up) and `roll` (about the optical axis)."""
    return _rot_y(yaw) @ _rot_x(pitch) @ _rot_z(roll)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """world_from_cam rotation of a level (roll-free) camera at `eye` looking at `target`."""
    z = target - eye
    z = z / np.linalg.norm(z)
    down = np.array([0.0, 1.0, 0.0])
    x = np.cross(down, z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _se3(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> np.ndarray:
    """(3, 3) pinhole K with horizontal field of view `fov_deg`, square pixels, principal point at
    the image centre (width / 2, height / 2) in the pixel-centre convention."""
    fx = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# Random scenes
# ----------------------------------------------------------------------------------------------


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    h = (h % 1.0) * 6.0
    i = int(h) % 6
    f = h - int(h)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def _palette(rng: np.random.Generator, hue: float | None = None, sat=(0.3, 0.8), val=(0.35, 0.95)) -> np.ndarray:
    """(colour=3, rgb=3): two related base colours and a contrasting accent."""
    h = rng.uniform() if hue is None else hue
    c0 = _hsv(h, rng.uniform(*sat), rng.uniform(*val))
    c1 = _hsv(h + rng.uniform(-0.15, 0.15), rng.uniform(*sat), rng.uniform(*val))
    c2 = _hsv(h + rng.uniform(0.25, 0.75), rng.uniform(0.4, 0.9), rng.uniform(0.3, 1.0))
    return np.stack([c0, c1, c2])


def _material(rng: np.random.Generator, base_freq, pattern_freq=(1.0, 4.0), patterns=(0, 1, 2), pattern_dir=None,
              **palette_kw) -> Material:
    """A random material; `base_freq` and `pattern_freq` are (low, high) ranges."""
    pattern = int(rng.choice(patterns))
    if pattern_dir is None:
        pattern_dir = rng.standard_normal(3)
    pattern_dir = np.asarray(pattern_dir, float)
    return Material(
        palette=_palette(rng, **palette_kw),
        base_freq=float(rng.uniform(*base_freq)),
        offset=rng.uniform(-100.0, 100.0, 3),
        pattern=pattern,
        pattern_freq=float(rng.uniform(*pattern_freq)),
        pattern_dir=pattern_dir / np.linalg.norm(pattern_dir),
        pattern_strength=float(rng.uniform(0.35, 0.8)) if pattern else 0.0,
        gain=float(rng.uniform(0.9, 1.6)),
        spots=float(rng.uniform(0.2, 0.7)),
    )


class _Builder:
    """Collects primitives and materials while a scene is generated."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.primitives: list[Primitive] = []
        self.materials: list[Material] = []

    def material(self, m: Material) -> int:
        self.materials.append(m)
        return len(self.materials) - 1

    def add(self, kind, center, size, materials, rotation=None, inside=False) -> None:
        rotation = np.eye(3) if rotation is None else np.asarray(rotation, float)
        mats = (materials,) if isinstance(materials, int) else tuple(materials)
        self.primitives.append(
            Primitive(kind, np.asarray(center, float), rotation, np.asarray(size, float), mats, inside)
        )

    def object_material(self, base_freq=(0.8, 2.5)) -> int:
        return self.material(_material(self.rng, base_freq, pattern_freq=(1.5, 6.0)))

    def try_object(self, x: float, z: float, max_radius: float, max_height: float, free_half: np.ndarray,
                   margin: float) -> bool:
        """Draw a random solid standing on the floor at (x, z); add it (and its materials) only if
        its footprint stays `margin` away from the free rectangle. Returns whether it was added."""
        rng = self.rng
        kind = str(rng.choice(["box", "box", "sphere", "cylinder"]))
        rotation = np.eye(3)
        if kind == "sphere":
            r = rng.uniform(0.35, 1.0) * max_radius
            center, size, horizontal = (x, -r * rng.uniform(0.7, 1.0), z), (r, r, r), r
        elif kind == "cylinder":
            r = rng.uniform(0.25, 0.8) * max_radius
            hh = 0.5 * rng.uniform(0.2, 1.0) * max_height
            center, size, horizontal = (x, -hh, z), (r, hh, r), r
        else:
            half = np.array([0.0, 0.5 * rng.uniform(0.15, 1.0) * max_height, 0.0])
            half[[0, 2]] = rng.uniform(0.25, 0.7, 2) * max_radius
            rotation = _rot_y(rng.uniform(0, np.pi))
            if rng.uniform() < 0.3:  # a tilted box, partly sunk into the floor
                rotation = rotation @ _rot_x(rng.uniform(-0.4, 0.4)) @ _rot_z(rng.uniform(-0.4, 0.4))
            extent = np.abs(rotation) @ half  # world axis-aligned half extents
            center, size, horizontal = (x, -half[1], z), half, float(np.hypot(extent[0], extent[2]))
        if not _outside_free(x, z, horizontal, free_half, margin):
            return False
        if kind == "box" and rng.uniform() < 0.4:
            materials = [self.object_material() for _ in range(6)]
        else:
            materials = self.object_material()
        self.add(kind, center, size, materials, rotation)
        return True

    def central_object(self) -> tuple[np.ndarray, float]:
        """A pedestal with a sphere or a tilted box on top at the origin; returns (centre of the
        top object, horizontal keep-out radius)."""
        rng = self.rng
        ph = rng.uniform(0.4, 0.9)
        pr = rng.uniform(0.22, 0.38)
        if rng.uniform() < 0.5:
            self.add("cylinder", (0.0, -ph / 2, 0.0), (pr, ph / 2, pr), self.object_material())
        else:
            rotation = _rot_y(rng.uniform(0, np.pi))
            self.add("box", (0.0, -ph / 2, 0.0), (pr, ph / 2, pr), self.object_material(), rotation)
        if rng.uniform() < 0.5:
            r = rng.uniform(0.25, 0.45)
            center = np.array([0.0, -ph - r * 0.95, 0.0])
            self.add("sphere", center, (r, r, r), self.object_material())
            extent = r
        else:
            h = rng.uniform(0.18, 0.32, 3)
            center = np.array([0.0, -ph - h.min() * 0.9, 0.0])
            faces = [self.object_material() for _ in range(6)]
            self.add("box", center, h, faces, _random_rotation(rng))
            extent = float(np.linalg.norm(h))
        return center, max(extent, pr * math.sqrt(2)) + 0.35


def _outside_free(x: float, z: float, radius: float, free_half: np.ndarray, margin: float) -> bool:
    """True when a footprint of `radius` at (x, z) stays `margin` away from the free rectangle."""
    return max(abs(x) - free_half[0], abs(z) - free_half[1]) - radius >= margin


def _texture_frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    rotations = np.stack([_random_rotation(rng) for _ in range(_MAX_OCTAVES)])
    offsets = rng.uniform(0.0, _LATTICE, (_MAX_OCTAVES, 3))
    return rotations, offsets


def _make_room(seed: int) -> Scene:
    rng = np.random.default_rng([seed, 101])
    b = _Builder(rng)
    width, length, height = rng.uniform(6.5, 9.0), rng.uniform(14.0, 18.0), rng.uniform(2.6, 3.4)
    wall_hue = rng.uniform()
    vertical = (0.0, 1.0, 0.0)  # stripe normals: horizontal stripes, or vertical ones along the wall
    wall_a = b.material(_material(rng, (0.25, 0.7), patterns=(0, 1), hue=wall_hue,
                                  pattern_dir=(0.0, 0.0, 1.0) if rng.uniform() < 0.5 else vertical))
    wall_b = b.material(_material(rng, (0.25, 0.7), patterns=(0, 1), hue=wall_hue + rng.uniform(0.1, 0.5),
                                  pattern_dir=(1.0, 0.0, 0.0) if rng.uniform() < 0.5 else vertical))
    floor = b.material(_material(rng, (0.4, 1.0), pattern_freq=(0.8, 2.5), patterns=(1, 2),
                                 pattern_dir=(1.0, 0.0, 0.2)))
    ceiling = b.material(_material(rng, (0.3, 0.8), patterns=(0,), val=(0.7, 0.95), sat=(0.05, 0.35)))
    # faces (-x, +x, -y = ceiling, +y = floor, -z, +z)
    b.add("box", (0.0, -height / 2, 0.0), (width / 2, height / 2, length / 2),
          (wall_a, wall_a, ceiling, floor, wall_b, wall_b), inside=True)
    center, keep_out = b.central_object()
    free_half = np.array([width / 2 - 1.25, length / 2 - 1.25])

    # furniture in the band along the walls, outside the free rectangle
    for _ in range(int(rng.integers(4, 9))):
        for _attempt in range(20):
            wall = int(rng.integers(4))
            along = (length if wall < 2 else width) / 2 - 0.5
            radius = rng.uniform(0.15, 0.45)
            inset = rng.uniform(radius + 0.02, max(radius + 0.03, 0.95 - radius))
            a = rng.uniform(-along, along)
            if wall < 2:
                x, z = (width / 2 - inset) * (1 if wall else -1), a
            else:
                x, z = a, (length / 2 - inset) * (1 if wall == 3 else -1)
            if b.try_object(x, z, radius, rng.uniform(0.5, 2.2), free_half, 0.3):
                break
    # a few thin panels ("pictures") on the walls
    for _ in range(int(rng.integers(1, 4))):
        wall = int(rng.integers(4))
        half = np.array([rng.uniform(0.3, 0.9), rng.uniform(0.2, 0.5), 0.02])
        y = -rng.uniform(1.2, height - 0.6)
        a = rng.uniform(-1.5, 1.5)
        m = b.object_material(base_freq=(1.5, 4.0))
        if wall < 2:
            b.add("box", ((width / 2 - 0.02) * (1 if wall else -1), y, a), half, m, _rot_y(np.pi / 2))
        else:
            b.add("box", (a, y, (length / 2 - 0.02) * (1 if wall == 3 else -1)), half, m)
    rot, off = _texture_frame(rng)
    return Scene(
        kind="room", seed=seed, primitives=tuple(b.primitives), materials=tuple(b.materials),
        light_dir=_unit(np.array([rng.uniform(-0.5, 0.5), -1.0, rng.uniform(-0.5, 0.5)])),
        center=center, free_half=free_half, keep_out=keep_out,
        eye_height=-rng.uniform(1.25, 1.7), y_range=(-height + 0.35, -0.3),
        octave_rotation=rot, octave_offset=off,
    )


def _make_ground(seed: int) -> Scene:
    rng = np.random.default_rng([seed, 202])
    b = _Builder(rng)
    ground = b.material(_material(rng, (0.25, 0.6), pattern_freq=(0.5, 2.0), patterns=(0, 1, 2),
                                  hue=rng.uniform(0.05, 0.4)))
    sky = _material(rng, (0.02, 0.05), patterns=(0,), hue=rng.uniform(0.5, 0.7), sat=(0.15, 0.6), val=(0.6, 1.0))
    sky = b.material(replace(sky, spots=0.15))
    b.add("plane", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), ground)
    radius = 60.0
    b.add("sphere", (0.0, 0.0, 0.0), (radius, radius, radius), sky, inside=True)
    center, keep_out = b.central_object()
    free_half = np.array([rng.uniform(2.6, 3.4), rng.uniform(7.0, 9.0)])
    for _ in range(int(rng.integers(14, 25))):
        for _attempt in range(30):
            x, z = rng.uniform(-1, 1, 2) * (free_half + 10.0)
            if b.try_object(x, z, rng.uniform(0.4, 1.6), rng.uniform(0.6, 4.0), free_half, 0.4):
                break
    rot, off = _texture_frame(rng)
    return Scene(
        kind="ground", seed=seed, primitives=tuple(b.primitives), materials=tuple(b.materials),
        light_dir=_unit(np.array([rng.uniform(-0.6, 0.6), -1.0, rng.uniform(-0.6, 0.6)])),
        center=center, free_half=free_half, keep_out=keep_out,
        eye_height=-rng.uniform(1.3, 1.8), y_range=(-4.0, -0.3),
        octave_rotation=rot, octave_offset=off,
    )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def make_scene(scene: str = "room", seed: int = 0) -> Scene:
    """A random scene of kind `scene` ("room" or "ground"), fully determined by `seed`."""
    if scene == "room":
        return _make_room(int(seed))
    if scene == "ground":
        return _make_ground(int(seed))
    raise ConfigError(f"unknown synthetic scene {scene!r}", f"choose one of {', '.join(SCENE_KINDS)}")


# ----------------------------------------------------------------------------------------------
# Ray casting (float64). Internally points and directions are stored axis-first, (xyz=3, point),
# so that every per-axis operation runs over one contiguous row.
# ----------------------------------------------------------------------------------------------


def _intersect(prim: Primitive, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Ray parameter t (point,) of the visible hit of `prim`, inf where missed.

    origin: (xyz=3); dirs: (xyz=3, point) world directions (not normalised)."""
    o = prim.rotation.T @ (origin - prim.center)
    d = prim.rotation.T @ dirs  # local directions
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if prim.kind == "sphere":
            return _hit_sphere(o, d, prim.size[0], prim.inside)
        if prim.kind == "box":
            return _hit_box(o, d, prim.size, prim.inside)
        if prim.kind == "cylinder":
            return _hit_cylinder(o, d, prim.size[0], prim.size[1])
        if prim.kind == "plane":
            return _hit_plane(o, d)
    raise ValueError(f"unknown primitive kind {prim.kind!r}")


def _hit_sphere(o, d, r, inside):
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = 2.0 * (o[0] * d[0] + o[1] * d[1] + o[2] * d[2])
    c = float(o @ o) - r * r
    disc = b * b - 4.0 * a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    t = (-b + sq) / (2 * a) if inside else (-b - sq) / (2 * a)
    return np.where((disc >= 0) & (t > _EPS_T), t, np.inf)


def _hit_box(o, d, half, inside):
    t_near = np.full(d.shape[1], -np.inf)
    t_far = np.full(d.shape[1], np.inf)
    for axis in range(3):
        inv = 1.0 / d[axis]
        t1 = (-half[axis] - o[axis]) * inv
        t2 = (half[axis] - o[axis]) * inv
        t_near = np.fmax(t_near, np.fmin(t1, t2))
        t_far = np.fmin(t_far, np.fmax(t1, t2))
    t = t_far if inside else t_near
    return np.where((t_far >= t_near) & (t > _EPS_T), t, np.inf)


def _hit_cylinder(o, d, r, hh):
    a = d[0] * d[0] + d[2] * d[2]
    b = 2.0 * (o[0] * d[0] + o[2] * d[2])
    c = o[0] ** 2 + o[2] ** 2 - r * r
    disc = b * b - 4.0 * a * c
    t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    y = o[1] + t_side * d[1]
    best = np.where((disc >= 0) & (a > 1e-12) & (np.abs(y) <= hh) & (t_side > _EPS_T), t_side, np.inf)
    for cap in (-hh, hh):
        t_cap = (cap - o[1]) / d[1]
        px = o[0] + t_cap * d[0]
        pz = o[2] + t_cap * d[2]
        ok = (px * px + pz * pz <= r * r) & (t_cap > _EPS_T)
        best = np.fmin(best, np.where(ok, t_cap, np.inf))
    return best


def _hit_plane(o, d):
    # local normal (0, -1, 0); visible when the origin is on that side (o_y < 0)
    if o[1] >= 0:
        return np.full(d.shape[1], np.inf)
    t = -o[1] / d[1]
    return np.where(t > _EPS_T, t, np.inf)


def _surface(prim: Primitive, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normals (xyz=3, point) facing the visible side, and material indices (point,), at hit
    points (xyz=3, point) on `prim`."""
    local = prim.rotation.T @ (points - prim.center[:, None])
    n = points.shape[1]
    mats = np.full(n, prim.materials[0], np.int64)
    if prim.kind == "sphere":
        normal = local / prim.size[0]
    elif prim.kind == "plane":
        normal = np.zeros((3, n))
        normal[1] = -1.0
    elif prim.kind == "box":
        ratio = np.abs(local) / prim.size[:, None]
        axis = ratio.argmax(axis=0)
        sign = np.sign(local[axis, np.arange(n)])
        normal = np.zeros((3, n))
        normal[axis, np.arange(n)] = sign
        if len(prim.materials) == 6:
            mats = np.asarray(prim.materials)[2 * axis + (sign > 0)]
    else:  # cylinder
        radial = np.hypot(local[0], local[2])
        cap = np.abs(local[1]) / prim.size[1] > radial / prim.size[0]
        inv_r = 1.0 / np.maximum(radial, 1e-12)
        normal = np.stack([np.where(cap, 0.0, local[0] * inv_r), np.where(cap, np.sign(local[1]), 0.0),
                           np.where(cap, 0.0, local[2] * inv_r)])
    if prim.inside:
        normal = -normal
    return prim.rotation @ normal, mats


def _bounding_radius(prim: Primitive) -> float:
    if prim.kind == "sphere":
        return float(prim.size[0])
    if prim.kind == "cylinder":
        return float(math.hypot(prim.size[0], prim.size[1]))
    return float(np.linalg.norm(prim.size))


def _pixel_window(prim: Primitive, world_from_cam: np.ndarray, intrinsics: np.ndarray, height: int,
                  width: int) -> tuple[int, int, int, int] | None:
    """Conservative pixel rectangle (row0, row1, col0, col1) that the bounded primitive can cover
    in this view, None when it is entirely behind the camera; the whole image when unsure."""
    full = (0, height, 0, width)
    if prim.inside or prim.kind == "plane" or intrinsics[0, 1] != 0:
        return full
    r = _bounding_radius(prim)
    c = world_from_cam[:3, :3].T @ (prim.center - world_from_cam[:3, 3])
    if c[2] < -r:
        return None
    if c[2] - r < 1e-3:
        return full
    # the bounding sphere lies in the camera-frame box c +- r; x / z and y / z are extreme at corners
    xs = [(c[0] + a) / (c[2] + b) for a in (-r, r) for b in (-r, r)]
    ys = [(c[1] + a) / (c[2] + b) for a in (-r, r) for b in (-r, r)]
    k = intrinsics
    col0 = int(math.floor(k[0, 0] * min(xs) + k[0, 2])) - 1
    col1 = int(math.ceil(k[0, 0] * max(xs) + k[0, 2])) + 1
    row0 = int(math.floor(k[1, 1] * min(ys) + k[1, 2])) - 1
    row1 = int(math.ceil(k[1, 1] * max(ys) + k[1, 2])) + 1
    row0, row1 = max(row0, 0), min(row1, height)
    col0, col1 = max(col0, 0), min(col1, width)
    if row0 >= row1 or col0 >= col1:
        return None
    return row0, row1, col0, col1


def _cast(scene: Scene, world_from_cam: np.ndarray, dirs: np.ndarray, intrinsics: np.ndarray, height: int,
          width: int) -> tuple[np.ndarray, np.ndarray]:
    """First hit of each ray from the camera centre; dirs: (xyz=3, height * width) world
    directions of the pixel grid (row-major). Returns t (height * width,) and primitive index.

    Each bounded primitive is only tested against the rays in its projected pixel window."""
    origin = world_from_cam[:3, 3]
    grid = dirs.reshape(3, height, width)
    best_t = np.full((height, width), np.inf)
    best_i = np.full((height, width), -1, np.int64)
    for i, prim in enumerate(scene.primitives):
        window = _pixel_window(prim, world_from_cam, intrinsics, height, width)
        if window is None:
            continue
        r0, r1, c0, c1 = window
        t = _intersect(prim, origin, grid[:, r0:r1, c0:c1].reshape(3, -1)).reshape(r1 - r0, c1 - c0)
        bt, bi = best_t[r0:r1, c0:c1], best_i[r0:r1, c0:c1]  # views
        closer = t < bt
        bt[closer] = t[closer]
        bi[closer] = i
    return best_t.ravel(), best_i.ravel()


# ----------------------------------------------------------------------------------------------
# Procedural solid texture (float32, axis-first layout)
# ----------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _lattice_table() -> np.ndarray:
    """(corner dx, dy, dz = 2 x 2 x 2, channel = 3 -> 24, cell) float32: random values in
    [-1, 1] at the 8 corners of every cell of a periodic 32^3 lattice, so that one gather
    fetches everything trilinear interpolation needs."""
    g = np.random.default_rng(20231110).uniform(-1.0, 1.0, (_LATTICE, _LATTICE, _LATTICE, 3))
    corners = [np.roll(g, (-dx, -dy, -dz), axis=(0, 1, 2)) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
    table = np.stack(corners, axis=3).reshape(-1, 24)  # (cell, corner * channel)
    return np.ascontiguousarray(table.T).astype(np.float32)


def _value_noise(q: np.ndarray) -> np.ndarray:
    """3-channel value noise (3, point) in [-1, 1] at lattice coordinates q (xyz=3, point)."""
    cell = np.floor(q)
    f = q - cell
    c = cell.astype(np.int32) & (_LATTICE - 1)
    g = np.take(_lattice_table(), (c[0] * _LATTICE + c[1]) * _LATTICE + c[2], axis=1).reshape(2, 2, 2, 3, -1)
    u = f * f * f * (f * (f * np.float32(6.0) - np.float32(15.0)) + np.float32(10.0))  # quintic fade
    a = g[:, :, 0] + u[2] * (g[:, :, 1] - g[:, :, 0])  # along z: (2, 2, 3, point)
    b = a[:, 0] + u[1] * (a[:, 1] - a[:, 0])  # along y
    return b[0] + u[0] * (b[1] - b[0])  # along x


def _fade(cycles_per_pixel: np.ndarray) -> np.ndarray:
    """Band-limiting weight: 1 while a feature covers >= 2**_FADE_FULL pixels, 0 from half that."""
    return np.clip(-(_FADE_FULL - 1.0) - np.log2(np.maximum(cycles_per_pixel, 1e-12)), 0.0, 1.0)


def _fbm(scene: Scene, q0: np.ndarray, cells_per_pixel: np.ndarray) -> np.ndarray:
    """Equal-amplitude multi-octave value noise (3, point), a fixed function of the point except
    that octaves finer than the pixel footprint fade out per point (the filtered texture). The
    variance grows with the number of octaves present; it is 1 with _REFERENCE_OCTAVES of them.

    q0: (xyz=3, point) lattice coordinates of the lowest octave; cells_per_pixel: (point,) of it."""
    # Sort the points by footprint so that the points taking each octave are a prefix.
    order = np.argsort(cells_per_pixel)
    log_cells = np.log2(np.maximum(cells_per_pixel[order], 1e-12)).astype(np.float32)
    q = q0[:, order]
    total = np.zeros(q0.shape, np.float32)
    for k in range(_MAX_OCTAVES):
        level = -(_FADE_FULL - 1.0) - k * math.log2(_LACUNARITY)  # fade weight = clip(level - log2 cells)
        n = int(np.searchsorted(log_cells, level, side="left"))
        if n == 0:
            break
        rotation = (scene.octave_rotation[k] * _LACUNARITY**k).astype(np.float32)
        offset = scene.octave_offset[k].astype(np.float32)[:, None]
        w = np.clip(np.float32(level) - log_cells[:n], 0.0, 1.0)
        total[:, :n] += w * _value_noise(rotation @ q[:, :n] + offset)
    out = np.empty_like(total)
    out[:, order] = total * np.float32(1.0 / (_NOISE_STD * math.sqrt(_REFERENCE_OCTAVES)))
    return out


@functools.lru_cache(maxsize=8)
def _material_arrays(scene: Scene) -> dict[str, np.ndarray]:
    ms = scene.materials
    return {
        "palette": np.stack([m.palette.T for m in ms]).astype(np.float32),  # (material, rgb, colour)
        "base_freq": np.array([m.base_freq for m in ms], np.float32),
        "offset": np.stack([m.offset for m in ms], axis=1).astype(np.float32),  # (3, material)
        "pattern": np.array([m.pattern for m in ms], np.int64),
        "pattern_freq": np.array([m.pattern_freq for m in ms], np.float32),
        "pattern_dir": np.stack([m.pattern_dir for m in ms], axis=1).astype(np.float32),
        "pattern_strength": np.array([m.pattern_strength for m in ms], np.float32),
        "gain": np.array([m.gain for m in ms], np.float32),
        "spots": np.array([m.spots for m in ms], np.float32),
    }


def _albedo(scene: Scene, points: np.ndarray, footprint: np.ndarray, mats: np.ndarray) -> np.ndarray:
    """RGB albedo (3, point) of world points (xyz=3, point) with per-point footprint (point,) in
    metres per pixel and material index (point,)."""
    a = _material_arrays(scene)
    p = points.astype(np.float32)
    freq = a["base_freq"][mats]
    n = _fbm(scene, (p + a["offset"][:, mats]) * freq, footprint * freq)

    palette = a["palette"][mats]  # (point, rgb, colour)
    c0, c1, c2 = palette[:, :, 0].T, palette[:, :, 1].T, palette[:, :, 2].T  # (3, point) each
    t = 0.5 + 0.5 * np.tanh(a["gain"][mats] * n[0])
    albedo = c0 + (c1 - c0) * t

    kind = a["pattern"][mats]
    pf = a["pattern_freq"][mats]
    pattern = np.zeros(p.shape[1], np.float32)
    sel = np.flatnonzero(kind == 1)  # stripes, warped by the noise
    if sel.size:
        along = (p[:, sel] * a["pattern_dir"][:, mats[sel]]).sum(axis=0)
        phase = np.float32(2 * np.pi) * pf[sel] * along + 1.2 * n[1, sel]
        pattern[sel] = 0.5 + 0.5 * np.clip(1.6 * np.sin(phase), -1, 1)
    sel = np.flatnonzero(kind == 2)  # 3-D checks
    if sel.size:
        s = np.sin(np.float32(np.pi) * pf[sel] * p[:, sel]).prod(axis=0)
        pattern[sel] = 0.5 + 0.5 * np.clip(4.0 * s, -1, 1)
    pattern *= a["pattern_strength"][mats] * _fade(2.0 * pf * footprint)
    spots = np.clip((n[2] - 0.7) * 2.5, 0, 1) * a["spots"][mats]
    mix = np.maximum(pattern, spots)
    albedo += (c2 - albedo) * mix
    albedo *= 1.0 + 0.15 * np.clip(n[1], -2, 2)
    return albedo


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------


def _pixel_rays(intrinsics: np.ndarray, width: int, height: int, sub: tuple[float, float] = (0.5, 0.5)) -> np.ndarray:
    """Camera-frame ray directions (xyz=3, height * width) with z = 1 through the image points
    (j + sub_x, i + sub_y), row-major over pixels; sub = (0.5, 0.5) is the pixel centre."""
    jj, ii = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([jj.ravel() + sub[0], ii.ravel() + sub[1], np.ones(width * height)])
    rays = np.linalg.inv(intrinsics) @ pix
    return rays / rays[2]


def _shade_rays(scene: Scene, origin: np.ndarray, rays_world: np.ndarray, t: np.ndarray, prim_idx: np.ndarray,
                focal: float, footprint_scale: float) -> np.ndarray:
    """RGB (3, point) in [0, 1] for rays (xyz=3, point) that hit primitive `prim_idx` at t."""
    points = origin[:, None] + t * rays_world
    normals = np.zeros_like(points)
    mats = np.zeros(points.shape[1], np.int64)
    for i, prim in enumerate(scene.primitives):
        sel = np.flatnonzero(prim_idx == i)
        if sel.size:
            normals[:, sel], mats[sel] = _surface(prim, points[:, sel])
    cos_view = np.abs((normals * rays_world).sum(axis=0)) / np.sqrt((rays_world * rays_world).sum(axis=0))
    footprint = (t / focal / np.clip(cos_view, 0.2, 1.0) * footprint_scale).astype(np.float32)
    albedo = _albedo(scene, points, footprint, mats)
    lambert = np.clip(scene.light_dir @ normals, 0.0, 1.0).astype(np.float32)
    return np.clip(albedo * (_AMBIENT + _DIFFUSE * lambert), 0.0, 1.0)


def render_views(scene_description: Scene, world_from_cam: np.ndarray, intrinsics: np.ndarray, width: int,
                 height: int, *, supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Render arbitrary pinhole cameras of a scene.

    world_from_cam: (frame, 4, 4) (or (4, 4)); intrinsics: (3, 3) pixels at (height, width).
    supersample: s > 1 averages s x s rays per pixel for the colour (anti-aliased silhouettes,
        s*s times slower); depth always comes from the pixel-centre ray.
    Returns images (frame, height, width, 3) uint8 RGB and depth (frame, height, width) float32
    z-depth. The scenes of `make_scene` are closed; in a hand-made scene a ray that hits nothing
    gets depth 0 (invalid) and a black pixel.
    """
    scene = scene_description
    world_from_cam = np.asarray(world_from_cam, np.float64)
    if world_from_cam.ndim == 2:
        world_from_cam = world_from_cam[None]
    intrinsics = np.asarray(intrinsics, np.float64)
    width, height, s = int(width), int(height), int(supersample)
    focal = 0.5 * (intrinsics[0, 0] + intrinsics[1, 1])
    centre_rays = _pixel_rays(intrinsics, width, height)
    sub_rays = [centre_rays] if s == 1 else [
        _pixel_rays(intrinsics, width, height, ((a + 0.5) / s, (b + 0.5) / s)) for b in range(s) for a in range(s)
    ]
    n = world_from_cam.shape[0]
    images = np.zeros((n, height, width, 3), np.uint8)
    depth = np.zeros((n, height, width), np.float32)
    for f in range(n):
        rotation, origin = world_from_cam[f, :3, :3], world_from_cam[f, :3, 3]
        rgb = np.zeros((3, width * height), np.float32)
        for rays in sub_rays:
            rays_world = rotation @ rays
            t, idx = _cast(scene, world_from_cam[f], rays_world, intrinsics, height, width)
            hit = np.flatnonzero(idx >= 0)
            rgb[:, hit] += _shade_rays(scene, origin, rays_world[:, hit], t[hit], idx[hit], focal, 1.0 / s)
        if s > 1:
            rgb /= len(sub_rays)
            t, _ = _cast(scene, world_from_cam[f], rotation @ centre_rays, intrinsics, height, width)
        images[f] = np.round(rgb.T * 255.0).reshape(height, width, 3).astype(np.uint8)
        # the rays have camera-frame z = 1, so the ray parameter of the hit is its z-depth
        depth[f] = np.where(np.isfinite(t), t, 0.0).reshape(height, width).astype(np.float32)
    return images, depth

# ----------------------------------------------------------------------------------------------
# Free-space clearance
# ----------------------------------------------------------------------------------------------


def scene_clearance(scene: Scene, points: np.ndarray) -> np.ndarray:
    """Distance (point,) from world points (point, xyz=3) to the nearest surface, negative inside
    a solid object or outside the room / backdrop."""
    points = np.atleast_2d(np.asarray(points, np.float64))
    best = np.full(points.shape[0], np.inf)
    for prim in scene.primitives:
        local = (points - prim.center) @ prim.rotation
        if prim.kind == "sphere":
            sdf = np.linalg.norm(local, axis=1) - prim.size[0]
        elif prim.kind == "plane":
            sdf = -local[:, 1]
        elif prim.kind == "box":
            q = np.abs(local) - prim.size
            sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        else:
            q = np.stack([np.hypot(local[:, 0], local[:, 2]) - prim.size[0], np.abs(local[:, 1]) - prim.size[1]], 1)
            sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        best = np.minimum(best, -sdf if prim.inside else sdf)
    return best


# ----------------------------------------------------------------------------------------------
# Trajectories
# ----------------------------------------------------------------------------------------------


def _free_position(scene: Scene, rng: np.random.Generator, shrink: float) -> np.ndarray:
    """A random camera position in the free rectangle (shrunk by `shrink`), outside keep-out."""
    half = scene.free_half - shrink
    for _ in range(1000):
        xz = rng.uniform(-half, half)
        if np.hypot(*xz) >= scene.keep_out + 0.8:
            break
    return scene.center * [1, 0, 1] + np.array([xz[0], scene.eye_height, xz[1]])


def _stadium(scene: Scene) -> tuple[np.ndarray, float]:
    """Dense closed polyline (point, 2) of the walking loop around the centre (relative xz): two
    long straight sides along z joined by half circles, with a gentle lateral sway; and the length
    of one straight side. It starts at the beginning of the side x = +radius, heading +z."""
    hx, hz = scene.free_half
    radius = float(np.clip(hx - 0.5, scene.keep_out + 0.6, 2.0))
    half = max(hz - 0.5 - radius, 0.5)
    u = np.linspace(0.0, 1.0, 6001)[:-1] * (4 * half + 2 * np.pi * radius)
    a, b = 2 * half, 2 * half + np.pi * radius
    xz = np.empty((u.size, 2))
    s1, s2, s3 = u < a, (u >= a) & (u < b), (u >= b) & (u < a + b)
    s4 = u >= a + b
    xz[s1] = np.stack([np.full(s1.sum(), radius), -half + u[s1]], 1)
    ang = (u[s2] - a) / radius
    xz[s2] = np.stack([radius * np.cos(ang), half + radius * np.sin(ang)], 1)
    xz[s3] = np.stack([np.full(s3.sum(), -radius), half - (u[s3] - b)], 1)
    ang = (u[s4] - a - b) / radius + np.pi
    xz[s4] = np.stack([radius * np.cos(ang), -half + radius * np.sin(ang)], 1)
    tangent = np.roll(xz, -1, axis=0) - np.roll(xz, 1, axis=0)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], 1) / np.linalg.norm(tangent, axis=1, keepdims=True)
    return xz + 0.1 * np.sin(2 * np.pi * u / 10.0)[:, None] * normal, 2 * half


def _forward(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Walk forward, looking ahead, round a loop whose long sides are gently curving (so clips of
    the default length are mostly straight walking); small vertical bob and roll."""
    curve, straight = _stadium(scene)
    closed = np.concatenate([curve, curve[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    total = arc[-1]

    def at(u):
        u = np.mod(u, total)
        return np.stack([np.interp(u, arc, closed[:, 0]), np.interp(u, arc, closed[:, 1])], axis=1)

    direction = rng.choice([-1.0, 1.0])
    start = rng.uniform(0.0, 0.5) if direction > 0 else straight - rng.uniform(0.0, 0.5)
    start += rng.choice([0.0, total / 2])  # either long side
    k = np.arange(n, dtype=np.float64)
    u = start + direction * 0.1 * scale * k  # 1.5 m/s at 15 fps
    xz = at(u)
    ahead = at(u + direction * 1.0) - xz
    yaw = np.unwrap(np.arctan2(ahead[:, 0], ahead[:, 1]))
    phase = rng.uniform(0, 2 * np.pi, 3)
    y = scene.eye_height + 0.012 * np.sin(2 * np.pi * k / 7.5 + phase[0])
    pitch = -0.16 + 0.015 * np.sin(2 * np.pi * k / 30 + phase[1])
    roll = 0.006 * np.sin(2 * np.pi * k / 15 + phase[2])
    out = []
    for i in range(n):
        eye = scene.center * [1, 0, 1] + np.array([xz[i, 0], y[i], xz[i, 1]])
        out.append(_se3(_rotation_ypr(yaw[i], pitch[i], roll[i]), eye))
    return np.stack(out)


def _orbit(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Circle the central object, always looking at its centre."""
    lo = scene.keep_out + 0.7
    hi = max(lo, float(scene.free_half.min()) - 0.15)
    radius = rng.uniform(lo, hi)
    step = math.radians(1.5) * scale * rng.choice([-1.0, 1.0])
    k = np.arange(n, dtype=np.float64)
    angle = rng.uniform(0, 2 * np.pi) + step * k
    y = scene.eye_height + 0.1 * np.sin(2 * np.pi * k / 90 + rng.uniform(0, 2 * np.pi))
    out = []
    for i in range(n):
        eye = scene.center + np.array([radius * math.sin(angle[i]), 0.0, radius * math.cos(angle[i])])
        eye[1] = y[i]
        out.append(_se3(_look_at(eye, scene.center), eye))
    return np.stack(out)


def _heading_to_center(scene: Scene, eye: np.ndarray) -> float:
    d = scene.center - eye
    return math.atan2(d[0], d[2])


def _pan(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Turn on the spot (mostly yaw, never reversing) with a little sway of the position."""
    p0 = _free_position(scene, rng, 0.6)
    rate = math.radians(2.0) * scale * rng.choice([-1.0, 1.0])
    k = np.arange(n, dtype=np.float64)
    yaw = rng.uniform(0, 2 * np.pi) + rate * (k + 0.3 * 60 / (2 * np.pi) * np.sin(2 * np.pi * k / 60))
    pitch = -0.08 + 0.05 * np.sin(2 * np.pi * k / 70 + rng.uniform(0, 2 * np.pi))
    sway = 0.06 * scale
    out = []
    for i in range(n):
        w = 2 * np.pi * k[i] / 100
        eye = p0 + sway * np.array([math.cos(w) - 1, 0.2 * math.sin(2 * w), math.sin(w)])
        out.append(_se3(_rotation_ypr(yaw[i], pitch[i]), eye))
    return np.stack(out)


def _ou(rng: np.random.Generator, n: int, dim: int, sigma: float, theta: float) -> np.ndarray:
    """(n, dim) Ornstein-Uhlenbeck random walk starting at 0."""
    out = np.zeros((n, dim))
    for i in range(1, n):
        out[i] = (1 - theta) * out[i - 1] + sigma * rng.standard_normal(dim)
    return out


def _shake(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Hand-held: random-walk jitter of position and rotation around a slowly drifting view."""
    p0 = _free_position(scene, rng, 0.6)
    k = np.arange(n, dtype=np.float64)
    ph = rng.uniform(0, 2 * np.pi, 5)
    drift = 0.15 * np.stack([np.sin(2 * np.pi * k / 150 + ph[0]), 0.3 * np.sin(2 * np.pi * k / 110 + ph[1]),
                             np.sin(2 * np.pi * k / 190 + ph[2])], axis=1)
    jitter_t = _ou(rng, n, 3, 0.004 * scale, 0.15)
    jitter_r = _ou(rng, n, 3, math.radians(0.4) * scale, 0.15)
    yaw0 = _heading_to_center(scene, p0) + rng.uniform(-0.5, 0.5)
    out = []
    for i in range(n):
        yaw = yaw0 + 0.15 * math.sin(2 * np.pi * k[i] / 200 + ph[3])
        pitch = -0.1 + 0.03 * math.sin(2 * np.pi * k[i] / 130 + ph[4])
        rotation = _rotation_ypr(yaw, pitch) @ _rot_x(jitter_r[i, 0]) @ _rot_y(jitter_r[i, 1]) @ _rot_z(jitter_r[i, 2])
        out.append(_se3(rotation, p0 + drift[i] + jitter_t[i]))
    return np.stack(out)


def _static(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """No motion at all: n identical poses looking roughly at the centre."""
    p0 = _free_position(scene, rng, 0.6)
    pose = _se3(_rotation_ypr(_heading_to_center(scene, p0) + rng.uniform(-0.4, 0.4), -0.1), p0)
    return np.repeat(pose[None], n, axis=0)


_TRAJECTORIES = {"forward": _forward, "orbit": _orbit, "pan": _pan, "shake": _shake, "static": _static}


def make_trajectory(scene: Scene, kind: str = "orbit", *, n_frames: int = 60, motion_scale: float = 1.0,
                    seed: int = 0) -> np.ndarray:
    """world_from_cam (frame, 4, 4) float64 of a camera path of `kind` through `scene`.

    Default magnitudes give a few pixels (up to ~15) of flow per frame at 256 px width;
    `motion_scale` multiplies the per-frame motion. Paths stay in the scene's free region, so
    they never leave the room / go below the ground or pass through objects, for any length."""
    if kind not in _TRAJECTORIES:
        raise ConfigError(f"unknown synthetic trajectory {kind!r}", f"choose one of {', '.join(TRAJECTORY_KINDS)}")
    if n_frames < 1:
        raise ConfigError(f"n_frames must be >= 1, got {n_frames}")
    rng = np.random.default_rng([int(seed), 7 + TRAJECTORY_KINDS.index(kind)])
    return _TRAJECTORIES[kind](scene, int(n_frames), float(motion_scale), rng)


def render_sequence(kind: str = "orbit", scene: str = "room", *, n_frames: int = 60, width: int = 256,
                    height: int = 192, fov_deg: float = 60.0, seed: int = 0, motion_scale: float = 1.0,
                    fps: float = 15.0, supersample: int = 1) -> SyntheticSequence:
    """Render a random scene (`scene`, `seed`) seen along a trajectory of `kind`.

    fov_deg is the horizontal field of view. Returns a SyntheticSequence with images
    (frame, height, width, 3) uint8, z-depth (frame, height, width) float32, world_from_cam
    (frame, 4, 4) and intrinsics (3, 3)."""
    description = make_scene(scene, seed)
    world_from_cam = make_trajectory(description, kind, n_frames=n_frames, motion_scale=motion_scale, seed=seed)
    intrinsics = intrinsics_from_fov(width, height, fov_deg)
    images, depth = render_views(description, world_from_cam, intrinsics, width, height, supersample=supersample)
    return SyntheticSequence(images, depth, world_from_cam, intrinsics, kind, scene, int(seed), float(fps),
                             int(supersample), float(motion_scale))


# ----------------------------------------------------------------------------------------------
# Writing the ground-truth layout
# ----------------------------------------------------------------------------------------------


def _quat_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Hamilton unit quaternion (x, y, z, w) with w >= 0 of a rotation matrix (Shepperd)."""
    m = rotation
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def write_sequence(seq: SyntheticSequence, out_dir: str | Path, *, video: bool = True,
                   video_name: str = "video.mp4", overwrite: bool = False) -> Path:
    """Write `seq` in the layout of the shared real test sequences and return `out_dir`.

    out_dir/frames/NNNNNN.png (RGB), depth/NNNNNN.npy (float32 z-depth), gt_poses.txt (TUM
    `index tx ty tz qx qy qz qw`, camera-to-world, OpenCV axes), intrinsics.txt
    (`fx fy cx cy width height`), frame_map.txt (`index name time_s`), SOURCE.md, and with
    `video` an mp4 (`mp4v`, at seq.fps) whose decoded frame k is frames/k.

    Refuses (ExportError) to write into a folder that already holds frames unless `overwrite`,
    which then removes only the stale frames/ and depth/ files this function names; and refuses a
    video of odd width or height (mp4v would silently crop it)."""
    from flowcam_cli import video as video_io  # image and video files

    n, height, width = seq.images.shape[:3]
    if video and (width % 2 or height % 2):
        raise ExportError(f"the mp4v video of a {width}x{height} sequence would be cropped to an even size",
                          "render at an even width and height, or pass video=False")
    out = Path(out_dir)
    frames_dir, depth_dir = out / "frames", out / "depth"
    if frames_dir.is_dir() and any(frames_dir.iterdir()):
        if not overwrite:
            raise ExportError(f"{frames_dir} already holds frames", "choose an empty folder or pass overwrite=True")
        for old in [*frames_dir.glob("[0-9]" * 6 + ".png"), *depth_dir.glob("[0-9]" * 6 + ".npy")]:
            old.unlink()
    frames_dir.mkdir(parents=True, exist_ok=True)
    depth_dir.mkdir(parents=True, exist_ok=True)

    for i in range(n):
        name = f"{i:06d}.png"
        try:
            video_io.write_image(frames_dir / name, seq.images[i])
        except OSError as exc:
            raise ExportError(f"could not write {frames_dir / name} ({exc})", "check the folder is writable") from None
        np.save(depth_dir / f"{i:06d}.npy", seq.depth[i].astype(np.float32))

    lines = []
    for i, m in enumerate(seq.world_from_cam):
        t = m[:3, 3]
        q = _quat_xyzw(m[:3, :3])
        lines.append(f"{i} " + " ".join(f"{v:.9f}" for v in (*t, *q)))
    (out / "gt_poses.txt").write_text("\n".join(lines) + "\n")
    k = seq.intrinsics
    (out / "intrinsics.txt").write_text(f"{k[0, 0]:.6f} {k[1, 1]:.6f} {k[0, 2]:.6f} {k[1, 2]:.6f} {width} {height}\n")
    frame_map = ["# index name time_s"] + [f"{i} {i:06d}.png {i / seq.fps:.6f}" for i in range(n)]
    (out / "frame_map.txt").write_text("\n".join(frame_map) + "\n")
    fov_deg = math.degrees(2.0 * math.atan(0.5 * width / k[0, 0]))
    (out / "SOURCE.md").write_text(
        "# Synthetic sequence\n\n"
        f"Rendered by `flowcam_cli.synthetic.render_sequence({seq.kind!r}, {seq.scene!r}, n_frames={n}, "
        f"width={width}, height={height}, fov_deg={fov_deg:.6g}, seed={seq.seed}, fps={seq.fps:g}, "
        f"motion_scale={seq.motion_scale:g}, supersample={seq.supersample})`.\n\n"
        "Exact ground truth, generated by flowcam-cli (no third-party data). gt_poses.txt: "
        "camera-to-world, OpenCV camera axes; the world frame has y pointing down (gravity) and is in "
        "metres. depth/NNNNNN.npy: float32 z-depth (camera-frame z, not ray distance) of the "
        "pixel-centre rays, > 0 everywhere.\n"
    )

    if video:
        path = out / video_name
        video_io.write_video(path, seq.images, seq.fps)
    return out
