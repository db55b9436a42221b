"""The ray caster (numpy, float64): primitives hit along pixel rays, the procedural solid
texture, Lambertian shading, exact z-depth (`flowcam_cli.training.synthetic`)."""

from __future__ import annotations

import functools
import math

import numpy as np

from .scenes import _LATTICE, _MAX_OCTAVES, Primitive, Scene

_EPS_T = 1e-4  # smallest accepted hit parameter (metres of camera z)
_LACUNARITY = 2.4  # frequency ratio between noise octaves (2.4 rather than 2: fewer octaves, faster)
# An octave has full weight while its lattice cell covers >= 2**_FADE_FULL pixels and fades out
# linearly in log2 until the cell covers 2**(_FADE_FULL - 1) pixels (2.8 px -> 1.4 px): the
# texture needs no supersampling (benchmarked against 4x4 supersampling of the same texture)
_FADE_FULL = 1.5
_NOISE_STD = 0.4  # standard deviation of one octave of _value_noise (measured)
_REFERENCE_OCTAVES = 5  # the noise sum has unit variance with this many octaves present
_AMBIENT = 0.62
_DIFFUSE = 0.38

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

