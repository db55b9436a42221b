"""Novel views of a recovered scene: camera paths and the two renderers.

Camera paths (pure functions of the estimated cameras, numpy float64, `world_from_cam`,
OpenCV axes):

- `orbit_path`: around the point the cameras look at (the least-squares nearest point to their
  optical axes), about the mean camera up, at the cameras' mean radius and elevation;
- `spiral_path`: a forward-facing spiral around the mean camera, for forward captures;
- `interp_path`: a smooth path through the estimated cameras;
- the keyframe cameras themselves (`input`) or a TUM file.

Renderers (each a generator of views): `ibr` (the default) blends the nearest keyframes warped
by their dense depth (`ibr.py`); `nerf` re-renders with the multi-context radiance field
(context = first, middle and last keyframes by default); `points` splats the depth maps as
coloured points with a z-buffer.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from . import geometry, video
from .errors import ConfigError, GeometryError

TRAJECTORIES = ("orbit", "spiral", "interp", "input")


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_from_cam (4, 4) of a camera at `eye` looking at `target`, its image up along `up`
    (OpenCV: z forward, y down)."""
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-12:
        raise GeometryError("look_at: the camera sits on its target")
    z = forward / norm
    x = np.cross(z, up)  # right-handed with y ≈ -up (down in the image): x = y × z = z × up
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, y, z, eye
    return out


def focus_point(world_from_cam: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to all optical axes."""
    centres = world_from_cam[:, :3, 3]
    axes = world_from_cam[:, :3, 2]
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for c, d in zip(centres, axes):
        m = np.eye(3) - np.outer(d, d)
        a += m
        b += m @ c
    if np.linalg.cond(a) > 1e8:  # parallel axes (a forward capture): a point ahead of the cameras
        return centres.mean(0) + axes.mean(0) * max(np.linalg.norm(centres - centres.mean(0), axis=1).max(), 1.0)
    return np.linalg.solve(a, b)


def mean_up(world_from_cam: np.ndarray) -> np.ndarray:
    """Mean camera up direction in the world (OpenCV cameras: up is -y)."""
    up = -world_from_cam[:, :3, 1].mean(0)
    return up / np.linalg.norm(up)


def _azimuths(world_from_cam: np.ndarray):
    """The focus point, the mean up, an in-plane basis (e1 toward the first camera that is off
    the up axis through the focus point) and the cameras' azimuths about the up axis (degrees in
    (-180, 180], NaN for a camera on that axis)."""
    centre = focus_point(world_from_cam)
    up = mean_up(world_from_cam)
    offsets = world_from_cam[:, :3, 3] - centre
    planar = offsets - (offsets @ up)[:, None] * up
    off_axis = np.linalg.norm(planar, axis=1) > 1e-9
    first = planar[off_axis][0] if off_axis.any() else np.cross(up, [1.0, 0.0, 0.0])
    e1 = first / np.linalg.norm(first)
    e2 = np.cross(up, e1)
    azimuths = np.where(off_axis, np.degrees(np.arctan2(planar @ e2, planar @ e1)), np.nan)
    return centre, up, e1, e2, azimuths


def filmed_arc(world_from_cam: np.ndarray) -> tuple[float, float]:
    """(start, span) in degrees of azimuth (`_azimuths`' basis): the arc the cameras cover, 360
    minus the largest empty gap between their directions, signed (span < 0: clockwise) so that
    sweeping from `start` by `span` follows the cameras in the video's order."""
    azimuths = _azimuths(world_from_cam)[4]
    seen = azimuths[np.isfinite(azimuths)]
    if len(seen) < 2:
        return 0.0, 0.0
    ordered = np.sort(seen % 360)
    gaps = np.diff(np.concatenate([ordered, ordered[:1] + 360]))
    widest = int(np.argmax(gaps))
    start, span = float(ordered[(widest + 1) % len(ordered)]), float(360 - gaps[widest])
    travel = np.unwrap(np.radians(seen))
    if travel[-1] < travel[0]:  # the cameras went clockwise: start at the arc's other end
        return start + span, -span
    return start, span


def camera_arc_deg(world_from_cam: np.ndarray) -> float:
    """How far around the focus point the cameras reach (degrees of azimuth about the mean up):
    360 minus the largest empty gap between their directions."""
    return abs(filmed_arc(world_from_cam)[1])


def orbit_path(world_from_cam: np.ndarray, frames: int = 120, *, degrees: float = 360.0, radius_scale: float = 1.0,
               elevation_deg: float | None = None) -> np.ndarray:
    """(frames, 4, 4) cameras on a circle about the focus point, looking at it, in the cameras'
    direction of travel: a full circle from the first camera's azimuth, or an arc of `degrees`
    centred on the arc the cameras cover (`filmed_arc`)."""
    if frames < 1:
        raise ConfigError("--frames must be at least 1")
    centre, up, e1, e2, _ = _azimuths(world_from_cam)
    offsets = world_from_cam[:, :3, 3] - centre
    heights = offsets @ up
    planar = offsets - heights[:, None] * up
    radius = float(np.linalg.norm(offsets, axis=1).mean()) * radius_scale
    if radius <= 0:
        raise GeometryError("the cameras sit on their focus point: no orbit radius")
    elevation = (math.degrees(math.atan2(float(heights.mean()), float(np.linalg.norm(planar, axis=1).mean())))
                 if elevation_deg is None else elevation_deg)
    start, span = filmed_arc(world_from_cam)
    sign = -1.0 if span < 0 else 1.0
    first = 0.0 if abs(degrees) >= 360.0 else start + span / 2 - sign * degrees / 2
    out = []
    for t in np.radians(first + sign * np.linspace(0.0, degrees, frames, endpoint=abs(degrees) < 360.0)):
        direction = math.cos(t) * e1 + math.sin(t) * e2
        el = math.radians(elevation)
        eye = centre + radius * (math.cos(el) * direction + math.sin(el) * up)
        out.append(look_at(eye, centre, up))
    return np.stack(out)


def spiral_path(world_from_cam: np.ndarray, frames: int = 120, *, rotations: float = 2.0, radius_scale: float = 1.0,
                focus_depth: float | None = None) -> np.ndarray:
    """(frames, 4, 4) forward-facing spiral about the mean camera, looking at a point
    `focus_depth` ahead (default: the distance to the focus point)."""
    rotation = geometry.orthonormalize(torch.from_numpy(world_from_cam[:, :3, :3].mean(0))).numpy()
    centre = world_from_cam[:, :3, 3].mean(0)
    local = (world_from_cam[:, :3, 3] - centre) @ rotation  # offsets in the mean camera's axes
    radii = np.percentile(np.abs(local[:, :2]), 90, axis=0) * radius_scale
    radii = np.where(radii > 1e-9, radii, max(float(np.abs(local).max()), 1e-3) * 0.1)
    if focus_depth is None:
        focus_depth = float(np.linalg.norm(focus_point(world_from_cam) - centre)) or 1.0
    target = centre + rotation[:, 2] * focus_depth
    up = -rotation[:, 1]
    out = []
    for t in np.linspace(0.0, 2 * math.pi * rotations, frames, endpoint=False):
        offset = rotation @ np.array([radii[0] * math.cos(t), radii[1] * math.sin(t), 0.0])
        out.append(look_at(centre + offset, target, up))
    return np.stack(out)


def interp_path(world_from_cam: np.ndarray, frames: int = 120) -> np.ndarray:
    """(frames, 4, 4) smooth path through all cameras (first to last)."""
    if len(world_from_cam) < 2:
        return np.repeat(world_from_cam[:1], frames, 0)
    times = torch.linspace(0, len(world_from_cam) - 1, frames, dtype=torch.float64)
    return geometry.interpolate_path(torch.from_numpy(world_from_cam), times).numpy()


def blend_paths(toward: np.ndarray, path: np.ndarray, amount: float) -> np.ndarray:
    """Frame by frame from `toward` (frame, 4, 4) to `path` (same frames): centres linear,
    rotations slerped; `amount` 0 gives `toward`, 1 gives `path`."""
    a, b = torch.from_numpy(toward), torch.from_numpy(path)
    q = geometry.slerp(geometry.quat_wxyz_from_rotation(a[:, :3, :3]), geometry.quat_wxyz_from_rotation(b[:, :3, :3]),
                       amount)
    centre = (1 - amount) * a[:, :3, 3] + amount * b[:, :3, 3]
    return geometry.make_transform(geometry.rotation_from_quat_wxyz(q), centre).numpy()


def camera_path(kind: str, world_from_cam: np.ndarray, *, frames: int, degrees: float, radius_scale: float,
                elevation_deg: float | None) -> np.ndarray:
    if kind == "orbit":
        return orbit_path(world_from_cam, frames, degrees=degrees, radius_scale=radius_scale,
                          elevation_deg=elevation_deg)
    if kind == "spiral":
        return spiral_path(world_from_cam, frames, radius_scale=radius_scale)
    if kind == "interp":
        return interp_path(world_from_cam, frames)
    if kind == "input":
        return world_from_cam.copy()
    raise ConfigError(f"unknown trajectory {kind!r}", f"choose one of {', '.join(TRAJECTORIES)} or a .tum file")


# -- renderers --------------------------------------------------------------------------------


def splat_points(points: np.ndarray, colors: np.ndarray, world_from_cam: np.ndarray, intrinsics: np.ndarray,
                 size: tuple[int, int], radius: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffered splat of world points (point, 3) with colours (point, 3) uint8 into one camera.
    Returns the image (height, width, 3) uint8 (black where empty) and z-depth (0 = empty)."""
    width, height = size
    cam_from_world = np.linalg.inv(world_from_cam)
    local = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    front = local[:, 2] > 1e-6
    local, colors = local[front], colors[front]
    pix = local[:, :2] / local[:, 2:3] * np.diag(intrinsics)[:2] + intrinsics[:2, 2]
    cols, rows = np.floor(pix[:, 0]).astype(int), np.floor(pix[:, 1]).astype(int)
    # every (pixel, z, colour) a splat covers; per pixel the nearest is kept
    rr, cc, zz, color = [], [], [], []
    for dy in range(-radius + 1, radius):
        for dx in range(-radius + 1, radius):
            r, c = rows + dy, cols + dx
            ok = (r >= 0) & (r < height) & (c >= 0) & (c < width)
            rr.append(r[ok])
            cc.append(c[ok])
            zz.append(local[ok, 2])
            color.append(colors[ok])
    rr, cc, zz, color = (np.concatenate(v) for v in (rr, cc, zz, color))
    flat = rr * width + cc
    order = np.lexsort((zz, flat))  # by pixel, then nearest first
    first = order[np.r_[True, flat[order][1:] != flat[order][:-1]]]
    image = np.zeros((height, width, 3), np.uint8)
    depth = np.zeros((height, width), np.float32)
    image[rr[first], cc[first]] = color[first]
    depth[rr[first], cc[first]] = zz[first]
    return image, depth


def depth_point_cloud(images, depth, world_from_cam: np.ndarray, intrinsics: np.ndarray,
                      stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Every (stride-th) valid depth pixel of every keyframe as a coloured world point; images
    and depth maps are iterables (one keyframe in memory at a time); `intrinsics` are the images',
    and a depth map of another size (`poses --depth-size`) is resized to its image (nearest pixel)."""
    k = torch.from_numpy(np.asarray(intrinsics, np.float64))
    points, colors = [], []
    for f, (image, z) in enumerate(zip(images, depth)):
        if z.shape != image.shape[:2]:
            z = video.resize_nearest(z, (image.shape[1], image.shape[0]))
        local = geometry.unproject_depth(torch.from_numpy(z.astype(np.float64)), k)[::stride, ::stride]
        valid = z[::stride, ::stride] > 0
        world = geometry.transform_points(torch.from_numpy(world_from_cam[f]), local[torch.from_numpy(valid)])
        points.append(world.numpy())
        colors.append(image[::stride, ::stride][valid])
    return np.concatenate(points), np.concatenate(colors)


@torch.no_grad()
def render_nerf(model, features: torch.Tensor, context_images: torch.Tensor, world_from_context: torch.Tensor,
                context_intrinsics: torch.Tensor, world_from_cam: np.ndarray, intrinsics: torch.Tensor,
                size: tuple[int, int], chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """One novel view (intrinsics at `size`) from the contexts' features (context_intrinsics at
    the contexts' size): (height, width, 3) uint8 and z-depth."""
    width, height = size
    target = torch.from_numpy(world_from_cam).to(features)
    context_from_target = geometry.compose(geometry.invert(world_from_context), target[None])[None]
    pixels = geometry.pixel_grid(height, width, dtype=features.dtype, device=features.device).reshape(1, -1, 2)
    out = model.render_multi(features, context_images, context_from_target, pixels, intrinsics,
                             context_intrinsics=context_intrinsics, chunk=chunk)
    rgb = (out.rgb.reshape(height, width, 3).clamp(0, 1) * 255 + 0.5).byte().cpu().numpy()
    depth = torch.where(out.opacity > 0.5, out.depth, torch.zeros_like(out.depth))  # 0 = nothing hit
    return rgb, depth.reshape(height, width).float().cpu().numpy()


# -- a path of views --------------------------------------------------------------------------

POINT_BUDGET = 400_000  # the point renderer samples the depth maps down to about this many points


def point_stride(keyframes: int, size: tuple[int, int]) -> int:
    """The pixel stride that gives about POINT_BUDGET points from `keyframes` maps of `size`."""
    return max(1, math.ceil(math.sqrt(keyframes * size[0] * size[1] / POINT_BUDGET)))


def render_points(images, depth_maps, world_from_cam: np.ndarray, intrinsics: np.ndarray, path: np.ndarray,
                  render_k: np.ndarray, size: tuple[int, int], stride: int = 1):
    """Views along `path` (camera, 4, 4) splatted from the keyframes' depth maps: `images` and
    `depth_maps` are iterables of the keyframes' RGB images and z-depth in scene units (one in
    memory at a time), with their cameras `world_from_cam` and `intrinsics`; every stride-th
    pixel is a point (`point_stride`). Yields each view's RGB and depth."""
    points, colors = depth_point_cloud(images, depth_maps, world_from_cam, intrinsics, stride=stride)
    for camera in path:
        yield splat_points(points, colors, camera, render_k, size, radius=max(1, round(size[0] / 256)))


def render_radiance_field(model, clips, contexts: list[int], world_from_cam: np.ndarray, intrinsics: np.ndarray,
                          path: np.ndarray, render_k: np.ndarray, size: tuple[int, int], unit: float):
    """Views along `path` from the radiance field conditioned on the context keyframes (positions
    into `clips`, `network.NetworkClips`, each encoded with its neighbours' flow). The network
    works in its own depth units: `unit` scene units per network unit carries the cameras
    (scene units) there and the rendered depth back. Yields each view's RGB and depth."""
    world_net = world_from_cam.copy()
    world_net[:, :3, 3] /= unit
    path_net = path.copy()
    path_net[:, :3, 3] /= unit
    features, images_ctx, ks = [], [], None
    with torch.no_grad():
        for c in contexts:  # each context encoded with its neighbours' flow
            lo, hi = max(0, c - 1), min(clips.frames, c + 2)
            clip = clips.clip(lo, hi, intrinsics)
            encoded, _ = model.encode(clip)
            features.append(encoded[c - lo])
            images_ctx.append(clip.images[c - lo])
            ks = clip.intrinsics
    context_features = torch.stack(features)
    context_images = torch.stack(images_ctx)
    world_from_context = torch.from_numpy(world_net[contexts]).to(context_features)
    k_render = torch.from_numpy(render_k).to(context_features)
    for camera in path_net:
        rgb, z = render_nerf(model, context_features, context_images, world_from_context, ks, camera, k_render, size)
        yield rgb, z * unit


def render_blended(load_source, world_from_sources: np.ndarray, path: np.ndarray, render_k: np.ndarray,
                   size: tuple[int, int], options=None):
    """Views along `path` by image-based rendering (`ibr`): `load_source(i)` gives the `ibr.Source`
    of source i (cameras `world_from_sources`; cache it, a smooth path reuses its sources).
    Yields each view's `ibr.View`."""
    from . import ibr

    options = options or ibr.ViewOptions()
    spacing = ibr.source_spacing(world_from_sources)
    for camera in path:
        chosen = ibr.nearest_sources(world_from_sources, camera, options.sources, spacing)
        yield ibr.render_view([load_source(i) for i in chosen], camera, render_k, size, options)
