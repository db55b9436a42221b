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

import cv2
import numpy as np

from . import colmap
from .flow import PairFlow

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


def _sample(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of field (height, width, c) at pixel positions xy (m, 2), centres +0.5."""
    maps = (xy - 0.5).astype(np.float32).reshape(-1, 1, 2)
    out = cv2.remap(field, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(xy), -1)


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
        # both flow directions measure the same displacement: average them (less noise, no drift)
        forward = _sample(flows.forward_px[frame], live_xy)
        backward = _sample(flows.backward_px[frame], live_xy + forward)
        moved = live_xy + 0.5 * (forward - backward)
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


def initial_points(tracks: Tracks, world_from_cam: np.ndarray, intrinsics: np.ndarray,
                   depth: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Each track's 3D point: the median of its observations unprojected with their frame's
    depth (frame, hd, wd) (any resolution covering the image of `size`) and pose.
    Returns points (point, 3) and whether the depth was valid (> 0) for any observation."""
    width, height = size
    frames, hd, wd = depth.shape
    world = np.zeros((len(tracks.point), 3))
    valid = np.zeros(len(tracks.point), bool)
    inv_k = np.linalg.inv(intrinsics)
    for f in range(frames):
        sel = tracks.frame == f
        if not sel.any():
            continue
        xy = tracks.xy[sel]
        z = _sample(depth[f].astype(np.float32)[..., None], xy * np.array([wd / width, hd / height]))[:, 0]
        rays = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ inv_k.T
        cam = rays * z[:, None]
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


@dataclass
class Refinement:
    """Result of building (and optionally adjusting) the sparse model."""

    reconstruction: object  # pycolmap.Reconstruction at the working resolution
    world_from_cam: np.ndarray
    intrinsics: np.ndarray
    stats: dict = field(default_factory=dict)


def sparse_model(world_from_cam: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int], names: list[str],
                 images: np.ndarray, depth: np.ndarray, flows: PairFlow, *, adjust: bool, refine_focal: bool,
                 spacing_px: float | None = None) -> Refinement:
    """Tracks → initial points → (bundle adjustment, outlier removal, again) → the model."""
    width, height = size
    spacing = spacing_px or max(4.0, math.sqrt(width * height / TRACK_CELLS))
    tracks = build_tracks(flows, spacing_px=spacing)
    points, ok = initial_points(tracks, world_from_cam, intrinsics, depth, size)
    keep_obs = ok[tracks.point]
    remap = np.cumsum(ok) - 1
    tracks = Tracks(remap[tracks.point[keep_obs]], tracks.frame[keep_obs], tracks.xy[keep_obs], int(ok.sum()))
    points = points[ok]
    colors = track_colors(tracks, images)
    rec = colmap.build_reconstruction(world_from_cam, names, intrinsics, size, (tracks.point, tracks.frame, tracks.xy),
                                      points, colors, shared_focal=refine_focal)
    stats = {
        "tracks": tracks.count,
        "observations": int(len(tracks.point)),
        "mean_track_length": float(len(tracks.point) / max(tracks.count, 1)),
        "reprojection_error_px_before": colmap.mean_reprojection_error(rec),
    }
    if adjust and tracks.count >= 10:
        stats["bundle_adjustment"] = [colmap.bundle_adjust(rec, refine_focal=refine_focal, max_iterations=100)]
        stats["outliers_removed"] = colmap.remove_outliers(rec, OUTLIER_PX)
        stats["bundle_adjustment"].append(colmap.bundle_adjust(rec, refine_focal=refine_focal))
        stats["outliers_removed"] += colmap.remove_outliers(rec, OUTLIER_PX)  # what the last pass broke
    else:
        # no adjustment: keep the points that agree with the feed-forward poses reasonably
        stats["outliers_removed"] = colmap.remove_outliers(rec, 4 * OUTLIER_PX)
    stats["reprojection_error_px_after"] = colmap.mean_reprojection_error(rec)
    stats["points3D"] = int(rec.num_points3D())
    refined, refined_k, _, _ = colmap.read_model(rec, len(names))
    return Refinement(rec, refined, refined_k, stats)
