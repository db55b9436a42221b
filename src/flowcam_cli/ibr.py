"""Image-based rendering: novel views from the keyframes `poses` recovered, their refined cameras
and dense depth (the default renderer of `flowcam render`).

For each view:

1. **Sources**: the `ViewOptions.sources` keyframes nearest to the view (`nearest_sources`:
   distance between camera centres, in units of the keyframes' own spacing, plus the angle
   between the optical axes).
2. **Forward warp** of each source's depth into the view, a z-buffer per source. Pixels
   within a few pixels of a depth discontinuity are left out (`depth.depth_edges`: their depth
   is a blend of the two surfaces and would smear one into the other). Each buffer's cracks
   (empty pixels between warped ones) are closed by the nearest surface around them; then per
   pixel the nearest surface two sources agree on wins (`fuse_depth`, `agreement`), and larger
   holes (disocclusions) are filled by the farther surface around them, up to `hole_fill`
   pixels from filmed ones.
3. **Backward warp**: every view pixel with a depth is looked up in every source (bilinear);
   a source counts where its own depth agrees with the view's within `occlusion_tolerance`
   (it sees the same surface, not an occluder). The sources are blended by the angle between
   the view's ray and the source's ray to the pixel's point (`angle_falloff_deg`: where a
   source's weight halves) and by the source's depth confidence. Where no source agrees, the
   best-agreeing one is used.
4. **Unseen**: what stays empty after the crack and hole fills (no source's surface reaches
   it) fades to grey from the nearest filmed colours; its share is reported per view
   (`View.unseen_share`).

Pure functions of torch tensors (float32 images and depth, float64 cameras in the `geometry`
conventions: world_from_cam, OpenCV axes, pixel centres at +0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from . import geometry

GREY = 0.5  # the colour of what nobody filmed


@dataclass(frozen=True)
class ViewOptions:
    """Options of the image-based renderer (see the module docstring)."""

    sources: int = 4  # keyframes blended into each view
    angle_falloff_deg: float = 2.0  # ray angle (degrees) at which a source's weight halves
    occlusion_tolerance: float = 0.25  # relative depth disagreement with which a source still sees a view's pixel
    agreement: float = 0.05  # relative depth within which two sources' surfaces are one (the depth vote)
    crack_passes: int = 3  # 3x3 passes that close cracks with the nearest surface around them
    hole_fill: int = 12  # disocclusions filled from the farther surface up to this many pixels
    fade: bool = True  # unseen pixels fade to grey from the nearest filmed colours (else grey)


@dataclass
class Source:
    """One keyframe ready to render from."""

    channels: torch.Tensor  # (5, h, w) float32: RGB in [0, 1], z-depth in scene units (0 = none), confidence
    world_from_cam: torch.Tensor  # (4, 4) float64
    intrinsics: torch.Tensor  # (3, 3) float64, at the image's size
    points: torch.Tensor  # (n, 3) float32 world points of the pixels that warp forward

    def __post_init__(self):
        self.cam_from_world = geometry.invert(self.world_from_cam).float()

    @property
    def depth(self) -> torch.Tensor:
        return self.channels[3]


@dataclass
class View:
    """One rendered view."""

    rgb: np.ndarray  # (height, width, 3) uint8
    depth: np.ndarray  # (height, width) float32 z-depth, 0 where nothing was seen
    unseen: np.ndarray  # (height, width) bool: no source's surface reaches the pixel (faded to grey)

    @property
    def unseen_share(self) -> float:
        return float(self.unseen.mean())


def make_source(image: np.ndarray, depth: np.ndarray, confidence: np.ndarray | None, world_from_cam: np.ndarray,
                intrinsics: np.ndarray) -> Source:
    """A `Source` from a keyframe's RGB uint8 image, its depth map (resized to the image by
    nearest pixel if need be), confidence (None: 1 where there is depth) and camera."""
    from . import video
    from .depth import depth_edges

    height, width = image.shape[:2]
    if depth.shape != (height, width):
        depth = video.resize_nearest(depth, (width, height))
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    if confidence is None:
        confidence = (depth > 0).astype(np.float32)
    elif confidence.shape != (height, width):
        confidence = video.resize_nearest(confidence, (width, height))
    k = torch.as_tensor(intrinsics, dtype=torch.float64)
    pose = torch.as_tensor(world_from_cam, dtype=torch.float64)
    z = torch.from_numpy(depth)
    warp = torch.from_numpy((depth > 0) & ~depth_edges(depth))
    local = geometry.unproject_depth(z.double(), k)[warp]
    points = geometry.transform_points(pose, local).float()
    channels = torch.cat([torch.from_numpy(image.astype(np.float32) / 255.0).permute(2, 0, 1), z[None],
                          torch.from_numpy(np.asarray(confidence, np.float32))[None]])
    return Source(channels, pose, k, points)


def source_spacing(world_from_cam: np.ndarray) -> float:
    """The keyframes' typical spacing: the median distance from each camera centre to its
    nearest other one (a tiny positive number for a camera that only turns)."""
    centres = world_from_cam[:, :3, 3]
    if len(centres) < 2:
        return 1e-6
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    np.fill_diagonal(gaps, np.inf)
    return max(float(np.median(gaps.min(1))), 1e-6)


def nearest_sources(world_from_sources: np.ndarray, world_from_cam: np.ndarray, count: int,
                    spacing: float) -> list[int]:
    """The `count` sources nearest to a view: distance between centres in units of `spacing`
    (`source_spacing`) plus the angle between the optical axes, 10 degrees counting as one
    spacing; sources facing more than 90 degrees away are never chosen (unless nothing else)."""
    distance = np.linalg.norm(world_from_sources[:, :3, 3] - world_from_cam[:3, 3], axis=1) / spacing
    cosine = np.clip(world_from_sources[:, :3, 2] @ world_from_cam[:3, 2], -1.0, 1.0)
    angle = np.degrees(np.arccos(cosine))
    score = distance + angle / 10.0 + np.where(angle > 90.0, 1e9, 0.0)
    return [int(i) for i in np.argsort(score, kind="stable")[:count]]


def _project(points: torch.Tensor, cam_from_world: torch.Tensor, k: torch.Tensor):
    """World points (n, 3) float32 → camera z (n,) and pixel (u, v) (n,) in one camera."""
    pixels, z = geometry.project_points(geometry.transform_points(cam_from_world.float(), points), k.float())
    return z, pixels[:, 0], pixels[:, 1]


def forward_depth(points: list[torch.Tensor], cam_from_world: torch.Tensor, k: torch.Tensor,
                  size: tuple[int, int]) -> torch.Tensor:
    """(source, height, width) z-buffer of each source's world points (`Source.points`) in the
    view (inf where none lands)."""
    width, height = size
    zbuf = torch.full((len(points), height * width), float("inf"))
    for n, cloud in enumerate(points):
        z, u, v = _project(cloud, cam_from_world, k)
        col, row = torch.floor(u), torch.floor(v)
        keep = (z > 1e-6) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        flat = (row[keep] * width + col[keep]).long()
        zbuf[n].scatter_reduce_(0, flat, z[keep], "amin")
    return zbuf.view(len(points), height, width)


def close_cracks(zbuf: torch.Tensor, passes: int) -> torch.Tensor:
    """Empty pixels (inf) of z-buffers (source, height, width) filled by the nearest surface in
    their 3x3 neighbourhood, `passes` times."""
    import cv2

    out = []
    for z in zbuf.numpy():
        for _ in range(passes):
            empty = np.isinf(z)
            if not empty.any():
                break
            z = np.where(empty, cv2.erode(z, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE), z)
        out.append(z)
    return torch.from_numpy(np.stack(out))


def fuse_depth(zbuf: torch.Tensor, agreement: float) -> torch.Tensor:
    """One depth per pixel from the sources' z-buffers (source, height, width; inf = empty): the
    nearest surface that two sources agree on (within `agreement`, relative), or the nearest
    where only one source has a surface there or no two agree; inf where none has one. A stray
    point that one source puts in front of a surface the others see is passed over, where a
    plain z-test would keep it."""
    finite = torch.isfinite(zbuf)
    z = torch.where(finite, zbuf, torch.zeros_like(zbuf))
    needed = finite.sum(0).clamp(max=2)
    best = torch.full(zbuf.shape[1:], float("inf"))
    for candidate, has in zip(z, finite):
        agree = (finite & ((z - candidate).abs() <= agreement * candidate)).sum(0)
        best = torch.where(has & (agree >= needed) & (candidate < best), candidate, best)
    return torch.where(torch.isinf(best), zbuf.min(0).values, best)


def fill_holes(depth: torch.Tensor, hole_fill: int) -> torch.Tensor:
    """Empty pixels (0) of a depth map filled from the farther surface around them, up to
    `hole_fill` pixels from a filled one."""
    import cv2

    z = depth.numpy()
    for _ in range((hole_fill + 1) // 2):
        empty = z == 0
        if not empty.any():
            break
        z = np.where(empty, cv2.dilate(z, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_REPLICATE), z)
    return torch.from_numpy(np.ascontiguousarray(z))


def _fade(rgb: torch.Tensor, filled: torch.Tensor) -> torch.Tensor:
    """Fill the pixels of `rgb` (h, w, 3) where `filled` is False: the nearest filmed colours,
    blurred, fading to grey away from them (normalised convolution at an eighth of the size)."""
    height, width = filled.shape
    small = (max(1, width // 8), max(1, height // 8))
    weight = filled.float()[None, None]
    colour = (rgb.permute(2, 0, 1)[None] * weight)
    pool = lambda x: F.avg_pool2d(F.interpolate(x, size=small[::-1], mode="area"), 5, 1, 2,  # noqa: E731
                                  count_include_pad=False)
    mass = pool(weight)
    spread = pool(colour) / mass.clamp(min=1e-6)
    alpha = (mass * 4).clamp(max=1.0)
    guess = alpha * spread + (1 - alpha) * GREY
    guess = F.interpolate(guess, size=(height, width), mode="bilinear", align_corners=False)[0].permute(1, 2, 0)
    return torch.where(filled[..., None], rgb, guess)


def view_depth(points: list[torch.Tensor], world_from_cam: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int],
               options: ViewOptions = ViewOptions()) -> torch.Tensor:
    """The view's depth (height, width; 0 = empty) from the sources' world points
    (`Source.points`, or every n-th of them): forward warp, crack fill, the depth vote, hole fill."""
    cam_from_world = geometry.invert(torch.as_tensor(world_from_cam, dtype=torch.float64))
    zbuf = close_cracks(forward_depth(points, cam_from_world, torch.as_tensor(intrinsics, dtype=torch.float64), size),
                        options.crack_passes)
    fused = fuse_depth(zbuf, options.agreement)
    return fill_holes(torch.where(torch.isinf(fused), torch.zeros_like(fused), fused), options.hole_fill)


def unseen_share(points: list[torch.Tensor], world_from_cam: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int],
                 options: ViewOptions = ViewOptions()) -> float:
    """The share of a view that `view_depth` leaves empty — what `render_view` fades to grey: a
    cheap look before rendering (at a small `size`, every n-th point, the fills scaled to it)."""
    return float((view_depth(points, world_from_cam, intrinsics, size, options) == 0).float().mean())


def render_view(sources: list[Source], world_from_cam: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int],
                options: ViewOptions = ViewOptions()) -> View:
    """One view (intrinsics at `size` = (width, height)) from `sources` (see the module docstring)."""
    width, height = size
    pose = torch.as_tensor(world_from_cam, dtype=torch.float64)
    k = torch.as_tensor(intrinsics, dtype=torch.float64)
    depth = view_depth([s.points for s in sources], world_from_cam, intrinsics, size, options)
    has = depth > 0
    local = geometry.unproject_depth(depth.double(), k)[has]
    points = geometry.transform_points(pose, local).float()  # (m, 3) world points of the view's pixels
    to_view = pose[:3, 3].float() - points
    to_view = to_view / to_view.norm(dim=1, keepdim=True).clamp(min=1e-12)
    total = torch.zeros(len(points))
    colour = torch.zeros(len(points), 3)
    best_error = torch.full((len(points),), float("inf"))
    best_colour = torch.full((len(points), 3), GREY)
    falloff = np.radians(options.angle_falloff_deg)
    for source in sources:
        sh, sw = source.depth.shape
        z, u, v = _project(points, source.cam_from_world, source.intrinsics)
        grid = torch.stack([u / sw * 2 - 1, v / sh * 2 - 1], -1)[None, None]
        sampled = F.grid_sample(source.channels[None], grid, mode="bilinear", padding_mode="zeros",
                                align_corners=False)[0, :, 0]
        inside = (z > 1e-6) & (u >= 0) & (u < sw) & (v >= 0) & (v < sh) & (sampled[3] > 0)
        error = torch.where(inside, (sampled[3] - z).abs() / z.clamp(min=1e-6), torch.full_like(z, float("inf")))
        to_source = source.world_from_cam[:3, 3].float() - points
        to_source = to_source / to_source.norm(dim=1, keepdim=True).clamp(min=1e-12)
        angle = torch.arccos((to_source * to_view).sum(1).clamp(-1.0, 1.0))
        weight = (error < options.occlusion_tolerance) * (sampled[4] + 0.05) / (1 + (angle / falloff) ** 2)
        total += weight
        colour += weight[:, None] * sampled[:3].T
        better = error < best_error
        best_error = torch.where(better, error, best_error)
        best_colour = torch.where(better[:, None], sampled[:3].T, best_colour)
    pixels = torch.where((total > 0)[:, None], colour / total.clamp(min=1e-12)[:, None], best_colour)
    rgb = torch.full((height, width, 3), GREY)
    rgb[has] = pixels
    if options.fade:
        rgb = _fade(rgb, has)
    image = (rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
    return View(image, depth.numpy().astype(np.float32), ~has.numpy())
