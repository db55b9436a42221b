"""Synthetic scenes: their description (primitives, materials), the random rooms and grounds
made from a seed, and the free space cameras may move in (`flowcam_cli.training.synthetic`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from flowcam_cli.errors import ConfigError

SCENE_KINDS = ("room", "ground")
_MAX_OCTAVES = 12  # of the solid texture's noise (see `rendering`)
_LATTICE = 32  # the value-noise lattice repeats every 32 cells (hidden by per-octave rotations)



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


