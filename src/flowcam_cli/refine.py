"""Global refinement: point tracks from chained optical flow, bundle adjustment with pycolmap.

FlowCam composes frame-to-frame poses, so it drifts. Here, pixels are followed through the
keyframes by chaining forward-backward-consistent flow (a track ends where the flow fails the
consistency test or leaves the image; new tracks start where the image is not covered), each
track's 3D point starts from the network's depth and poses, and bundle adjustment refines all
poses, points (and the focal length when it was estimated) together. Observations that still
reproject badly are dropped and the adjustment is repeated.

Pixel positions use the project convention (centres at +0.5), which is also COLMAP's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import colmap, video
from .flow import PairFlow, pose_from_matches, sift_matches

MIN_TRACK_LENGTH = 2
OUTLIER_PX = 4.0  # observations reprojecting worse than this after the first pass are dropped
TRACK_CELLS = 1024  # new tracks start on a grid of about this many square cells per image


@dataclass
class Tracks:
    """Observations of point tracks: point (obs,), frame (obs,), xy (obs, 2) pixels."""

    point: np.ndarray
    frame: np.ndarray
    xy: np.ndarray
    count: int

    def lengths(self) -> np.ndarray:
        return np.bincount(self.point, minlength=self.count)


def build_tracks(flows: PairFlow, *, spacing_px: float, min_length: int = MIN_TRACK_LENGTH) -> Tracks:
    """Follow pixels through all keyframes with the forward flow (see the module docstring).

    New tracks start on a grid of `spacing_px` in every cell that no live track occupies, at
    pixels whose forward flow is consistent. Deterministic."""
    frames = flows.num_pairs + 1
    height, width = flows.forward_px.shape[1:3]
    cols, rows = max(1, int(width // spacing_px)), max(1, int(height // spacing_px))
    cell_w, cell_h = width / cols, height / rows
    grid_x, grid_y = np.meshgrid((np.arange(cols) + 0.5) * cell_w, (np.arange(rows) + 0.5) * cell_h)
    grid = np.stack([grid_x.ravel(), grid_y.ravel()], -1)

    point_obs, frame_obs, xy_obs = [], [], []
    live_xy = np.zeros((0, 2))
    live_id = np.zeros(0, dtype=np.int64)
    next_id = 0
    for frame in range(frames):
        # 1. start tracks in empty cells (not in the last frame: they could not continue)
        if frame < frames - 1:
            occupied = np.zeros(rows * cols, bool)
            if len(live_xy):
                cell = (np.clip((live_xy[:, 1] // cell_h).astype(int), 0, rows - 1) * cols
                        + np.clip((live_xy[:, 0] // cell_w).astype(int), 0, cols - 1))
                occupied[cell] = True
            seeds = grid[~occupied]
            valid = flows.forward_valid[frame][(seeds[:, 1]).astype(int), (seeds[:, 0]).astype(int)]
            seeds = seeds[valid]
            live_xy = np.concatenate([live_xy, seeds])
            live_id = np.concatenate([live_id, np.arange(next_id, next_id + len(seeds))])
            next_id += len(seeds)
        # 2. record the observations of this frame
        point_obs.append(live_id)
        frame_obs.append(np.full(len(live_id), frame))
        xy_obs.append(live_xy)
        if frame == frames - 1 or not len(live_xy):
            continue
        # 3. move the live tracks to the next frame where the flow is consistent
        col = np.clip(live_xy[:, 0].astype(int), 0, width - 1)
        row = np.clip(live_xy[:, 1].astype(int), 0, height - 1)
        keep = flows.forward_valid[frame][row, col]
        # (tried and measured worse on kitti06: averaging with the backward flow at the target,
        # 0.19 vs 0.15 % ATE; starting tracks at corners instead of cell centres, 0.28 vs 0.16 %)
        moved = live_xy + video.sample_bilinear(flows.forward_px[frame], live_xy)
        inside = (moved[:, 0] > 0) & (moved[:, 0] < width) & (moved[:, 1] > 0) & (moved[:, 1] < height)
        keep &= inside
        live_xy, live_id = moved[keep], live_id[keep]

    point = np.concatenate(point_obs).astype(np.int64)
    frame = np.concatenate(frame_obs).astype(np.int64)
    xy = np.concatenate(xy_obs).reshape(-1, 2)
    lengths = np.bincount(point, minlength=next_id)
    keep = lengths[point] >= min_length
    remap = np.cumsum(lengths >= min_length) - 1
    return Tracks(remap[point[keep]], frame[keep], xy[keep], int((lengths >= min_length).sum()))


def lift(xy: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Camera points (m, 3) of pixels xy (m, 2) of an image of `size` (width, height), with the
    z-depth map `depth` (hd, wd) sampled bilinearly (any resolution covering the image), and
    those depths (m,) (<= 0 where the map is invalid)."""
    hd, wd = depth.shape
    z = video.sample_bilinear(depth.astype(np.float32)[..., None], xy * np.array([wd / size[0], hd / size[1]]))[:, 0]
    rays = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ np.linalg.inv(intrinsics).T
    return rays * z[:, None], z


def initial_points(tracks: Tracks, world_from_cam: np.ndarray, intrinsics: np.ndarray,
                   depth: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Each track's 3D point: the median of its observations unprojected with their frame's
    depth (frame, hd, wd) (any resolution covering the image of `size`) and pose.
    Returns points (point, 3) and whether the depth was valid (> 0) for any observation."""
    world = np.zeros((len(tracks.point), 3))
    valid = np.zeros(len(tracks.point), bool)
    for f in range(len(depth)):
        sel = tracks.frame == f
        if not sel.any():
            continue
        cam, z = lift(tracks.xy[sel], depth[f], intrinsics, size)
        world[sel] = cam @ world_from_cam[f, :3, :3].T + world_from_cam[f, :3, 3]
        valid[sel] = z > 0
    points = np.zeros((tracks.count, 3))
    ok = np.zeros(tracks.count, bool)
    order = np.argsort(tracks.point, kind="stable")
    bounds = np.searchsorted(tracks.point[order], np.arange(tracks.count + 1))
    for p in range(tracks.count):
        idx = order[bounds[p] : bounds[p + 1]]
        idx = idx[valid[idx]]
        if len(idx):
            points[p] = np.median(world[idx], axis=0)
            ok[p] = True
    return points, ok


def track_colors(tracks: Tracks, images: np.ndarray) -> np.ndarray:
    """Colour (point, 3) uint8 of each track at its first observation."""
    first = np.full(tracks.count, -1)
    order = np.argsort(tracks.point, kind="stable")
    starts = np.searchsorted(tracks.point[order], np.arange(tracks.count))
    first = order[starts]
    xy = tracks.xy[first]
    frames = tracks.frame[first]
    colors = np.zeros((tracks.count, 3), np.uint8)
    height, width = images.shape[1:3]
    col = np.clip(xy[:, 0].astype(int), 0, width - 1)
    row = np.clip(xy[:, 1].astype(int), 0, height - 1)
    colors[:] = images[frames, row, col]
    return colors


def bridge_broken_pairs(world_from_cam: np.ndarray, intrinsics: np.ndarray, images: np.ndarray, depth: np.ndarray,
                        pairs: list[int]) -> tuple[np.ndarray, list[tuple[int, int, np.ndarray, np.ndarray]], list[dict]]:
    """Reconnect the trajectory across keyframe pairs (i, i+1) where optical flow failed.

    SIFT matches verified by an essential matrix, lifted to 3D with keyframe i's depth, give
    ``cam_{i+1}_from_cam_i`` by PnP; every later camera moves rigidly with keyframe i+1. The
    matches are returned as two-view tracks (i, i+1, xy_i, xy_{i+1}) for bundle adjustment.
    images (frame, height, width, 3) and intrinsics at the working size; depth (frame, hd, wd)."""
    world = world_from_cam.copy()
    size = (images.shape[2], images.shape[1])
    links, report = [], []
    for i in pairs:
        xy_a, xy_b = sift_matches(images[i], images[i + 1], intrinsics)
        entry = {"pair": [i, i + 1], "matches": int(len(xy_a)), "bridged": False}
        report.append(entry)
        if not len(xy_a):
            continue
        cam, z = lift(xy_a, depth[i], intrinsics, size)
        xy_a, xy_b, cam = xy_a[z > 0], xy_b[z > 0], cam[z > 0]
        next_from_this, inliers = pose_from_matches(cam, xy_b, intrinsics)
        entry["pnp_inliers"] = int(len(inliers))
        if next_from_this is None:
            continue
        moved = world[i] @ np.linalg.inv(next_from_this)
        world[i + 1 :] = (moved @ np.linalg.inv(world[i + 1]))[None] @ world[i + 1 :]
        links.append((i, i + 1, xy_a[inliers], xy_b[inliers]))
        entry["bridged"] = True
    return world, links, report


@dataclass
class Refinement:
    """Result of building (and optionally adjusting) the sparse model."""

    reconstruction: object  # pycolmap.Reconstruction at the working resolution
    world_from_cam: np.ndarray
    intrinsics: np.ndarray
    stats: dict = field(default_factory=dict)


def add_links(tracks: Tracks, links: list[tuple[int, int, np.ndarray, np.ndarray]]) -> Tracks:
    """Tracks plus two-view tracks from matches between keyframes (see `bridge_broken_pairs`)."""
    point, frame, xy, count = [tracks.point], [tracks.frame], [tracks.xy], tracks.count
    for a, b, xy_a, xy_b in links:
        ids = np.arange(count, count + len(xy_a))
        point += [ids, ids]
        frame += [np.full(len(ids), a), np.full(len(ids), b)]
        xy += [xy_a, xy_b]
        count += len(ids)
    return Tracks(np.concatenate(point), np.concatenate(frame), np.concatenate(xy), count)


def triangulate(tracks: Tracks, world_from_cam: np.ndarray, intrinsics: np.ndarray, *,
                max_error_px: float = OUTLIER_PX, min_angle_deg: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Linear (DLT) triangulation of every track from the given cameras. Returns points
    (point, 3) and which are usable: in front of every camera, reprojecting within
    `max_error_px`, seen under at least `min_angle_deg` of parallax."""
    projections = intrinsics @ np.linalg.inv(world_from_cam)[:, :3]  # (frame, 3, 4)
    order = np.argsort(tracks.point, kind="stable")
    point, frame, xy = tracks.point[order], tracks.frame[order], tracks.xy[order]
    lengths = np.bincount(point, minlength=tracks.count)
    points = np.zeros((tracks.count, 3))
    ok = np.zeros(tracks.count, bool)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    for length in np.unique(lengths[lengths >= 2]):  # batched by track length
        ids = np.flatnonzero(lengths == length)
        idx = starts[ids][:, None] + np.arange(length)  # (track, length)
        p = projections[frame[idx]]  # (track, length, 3, 4)
        u, v = xy[idx][..., 0:1], xy[idx][..., 1:2]
        rows = np.concatenate([u * p[..., 2, :] - p[..., 0, :], v * p[..., 2, :] - p[..., 1, :]], axis=1)
        homogeneous = np.linalg.svd(rows)[2][:, -1]  # (track, 4)
        w = homogeneous[:, 3:4]
        good = np.abs(w[:, 0]) > 1e-12
        x = homogeneous[:, :3] / np.where(good[:, None], w, 1.0)
        local = np.einsum("tlij,tj->tli", p, np.concatenate([x, np.ones((len(x), 1))], 1))  # (track, length, 3)
        in_front = (local[..., 2] > 1e-9).all(1)
        error = np.linalg.norm(local[..., :2] / np.where(local[..., 2:] > 1e-9, local[..., 2:], 1.0) - xy[idx], axis=-1)
        centres = world_from_cam[frame[idx], :3, 3]
        rays = centres - x[:, None]
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True) + 1e-12
        cos = np.clip(np.einsum("ti,ti->t", rays[:, 0], rays[:, -1]), -1, 1)
        parallax = np.degrees(np.arccos(cos))
        points[ids] = x
        ok[ids] = good & in_front & (error.max(1) <= max_error_px) & (parallax >= min_angle_deg)
    return points, ok


def _keep(tracks: Tracks, ok: np.ndarray) -> Tracks:
    keep_obs = ok[tracks.point]
    remap = np.cumsum(ok) - 1
    return Tracks(remap[tracks.point[keep_obs]], tracks.frame[keep_obs], tracks.xy[keep_obs], int(ok.sum()))


def sparse_model(world_from_cam: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int], names: list[str],
                 images: np.ndarray, depth: np.ndarray, flows: PairFlow, *, adjust: bool, refine_focal: bool,
                 spacing_px: float | None = None, links: list | None = None) -> Refinement:
    """The sparse model from the flow tracks (+ `links`).

    With `adjust`: points from the network's depth → bundle adjustment → every track
    re-triangulated from the adjusted cameras (so the result depends little on the network's
    depth) → bundle adjustment → outliers removed → bundle adjustment. Without: the points
    from the depth, kept where they agree with the feed-forward cameras."""
    width, height = size
    spacing = spacing_px or max(4.0, math.sqrt(width * height / TRACK_CELLS))
    all_tracks = add_links(build_tracks(flows, spacing_px=spacing), links or [])
    points, ok = initial_points(all_tracks, world_from_cam, intrinsics, depth, size)
    tracks = _keep(all_tracks, ok)
    colors = track_colors(tracks, images)
    observations = (tracks.point, tracks.frame, tracks.xy)
    rec = colmap.build_reconstruction(world_from_cam, names, intrinsics, size, observations, points[ok], colors,
                                      shared_focal=refine_focal)
    stats = {
        "tracks": all_tracks.count,
        "observations": int(len(all_tracks.point)),
        "mean_track_length": float(len(all_tracks.point) / max(all_tracks.count, 1)),
        "reprojection_error_px_before": colmap.mean_reprojection_error(rec),
    }
    if adjust and tracks.count >= 10:
        runs = [colmap.bundle_adjust(rec, refine_focal=refine_focal, max_iterations=100)]
        cameras, camera_k, _, _ = colmap.read_model(rec, len(names))
        points, ok = triangulate(all_tracks, cameras, camera_k)
        if ok.sum() >= 10:
            tracks = _keep(all_tracks, ok)
            observations = (tracks.point, tracks.frame, tracks.xy)
            rec = colmap.build_reconstruction(cameras, names, camera_k, size, observations, points[ok],
                                              track_colors(tracks, images), shared_focal=refine_focal)
            runs.append(colmap.bundle_adjust(rec, refine_focal=refine_focal))
        stats["retriangulated"] = int(ok.sum())
        stats["outliers_removed"] = colmap.remove_outliers(rec, OUTLIER_PX)
        runs.append(colmap.bundle_adjust(rec, refine_focal=refine_focal))
        stats["outliers_removed"] += colmap.remove_outliers(rec, OUTLIER_PX)  # what the last pass broke
        stats["bundle_adjustment"] = runs
    else:
        stats["outliers_removed"] = colmap.remove_outliers(rec, 4 * OUTLIER_PX)
    stats["reprojection_error_px_after"] = colmap.mean_reprojection_error(rec)
    stats["points3D"] = int(rec.num_points3D())
    refined, refined_k, _, _ = colmap.read_model(rec, len(names))
    return Refinement(rec, refined, refined_k, stats)
