"""Stage 5, the reconstruction: the sparse model, bundle-adjusted with pycolmap.

FlowCam composes frame-to-frame poses, so it drifts. Here each track's 3D point starts from the
network's depth and poses; across keyframe pairs where flow broke, verified feature matches
lifted with the network's depth place the next keyframe by PnP (a "bridge"). Bundle adjustment
then refines all poses and points (and the focal length when it was estimated) together; every
track is re-triangulated from the adjusted cameras (so the result hinges little on the network's
depth), adjusted again, observations that still reproject badly are dropped, and a last pass
runs. Keyframes seen by fewer than `MIN_FRAME_OBSERVATIONS` tracks count as weakly constrained.

Memory stays bounded on long videos: the adjustment runs on at most `max_observations`
observations (whole tracks, chosen evenly by a fixed hash of their id; every keyframe keeps its
share), which bounds the model that is written too.

The result (`Reconstruction`, in work/reconstruction/) holds the cameras, the intrinsics, the
COLMAP model at the working size and the statistics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import colmap, video
from .errors import GeometryError, InputError
from .flow import pose_from_matches
from .tracks import Matches, Tracks, add_links, track_colors
from .workspace import DiskArray

VERSION = 1
OUTLIER_PX = 4.0  # observations reprojecting worse than this after the first pass are dropped
MIN_FRAME_OBSERVATIONS = 10  # a keyframe seen by fewer point tracks counts as not registered
DEFAULT_MAX_OBSERVATIONS = 2_000_000  # about 1 GB of bundle adjustment; --max-memory scales it
BYTES_PER_OBSERVATION = 600  # measured: 530 bytes of peak memory per adjusted observation (pycolmap + Ceres)
MAX_TRACK_OBSERVATIONS = 16  # longer tracks are thinned evenly for the adjustment (see thin_tracks)
BA_PASSES = (100, 50, 50)  # the most iterations of each adjustment pass
BA_ITERATIONS = sum(BA_PASSES)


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
    depth (frame, hd, wd) and pose. Returns points (point, 3) and whether the depth was valid
    (> 0) for any observation."""
    world = np.zeros((len(tracks.point), 3))
    valid = np.zeros(len(tracks.point), bool)
    order_f = np.argsort(tracks.frame, kind="stable")
    bounds_f = np.searchsorted(tracks.frame[order_f], np.arange(len(depth) + 1))
    for f in range(len(depth)):
        sel = order_f[bounds_f[f] : bounds_f[f + 1]]
        if not len(sel):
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
        ids_all = np.flatnonzero(lengths == length)
        step = max(1, 400_000 // int(length))  # bounded temporary memory: about 400k observations a batch
        for chunk in range(0, len(ids_all), step):
            ids = ids_all[chunk : chunk + step]
            idx = starts[ids][:, None] + np.arange(length)  # (track, length)
            p = projections[frame[idx]]  # (track, length, 3, 4)
            u, v = xy[idx][..., 0:1], xy[idx][..., 1:2]
            rows = np.concatenate([u * p[..., 2, :] - p[..., 0, :], v * p[..., 2, :] - p[..., 1, :]], axis=1)
            homogeneous = np.linalg.svd(rows, full_matrices=False)[2][:, -1]  # (track, 4); no (2L, 2L) U
            w = homogeneous[:, 3:4]
            good = np.abs(w[:, 0]) > 1e-12
            x = homogeneous[:, :3] / np.where(good[:, None], w, 1.0)
            local = np.einsum("tlij,tj->tli", p, np.concatenate([x, np.ones((len(x), 1))], 1))
            in_front = (local[..., 2] > 1e-9).all(1)
            error = np.linalg.norm(local[..., :2] / np.where(local[..., 2:] > 1e-9, local[..., 2:], 1.0) - xy[idx],
                                   axis=-1)
            centres = world_from_cam[frame[idx], :3, 3]
            rays = centres - x[:, None]
            rays /= np.linalg.norm(rays, axis=-1, keepdims=True) + 1e-12
            cos = np.clip(np.einsum("ti,ti->t", rays[:, 0], rays[:, -1]), -1, 1)
            parallax = np.degrees(np.arccos(cos))
            points[ids] = x
            ok[ids] = good & in_front & (error.max(1) <= max_error_px) & (parallax >= min_angle_deg)
    return points, ok


def bridge(world_from_cam: np.ndarray, intrinsics: np.ndarray, depth: np.ndarray, size: tuple[int, int],
           matches: Matches) -> tuple[np.ndarray, list, list[dict], list[int]]:
    """Place the keyframes after each matched broken pair (a, a + 1): the matches lifted with
    keyframe a's depth give cam_{a+1}_from_cam_a by PnP; every later camera moves rigidly with
    keyframe a + 1. Returns the cameras, the PnP inlier matches as links for the adjustment, a
    report per broken pair and the keyframes placed by a bridge."""
    world = world_from_cam.copy()
    links, report, placed = [], [], []
    for (a, b), xy_a, xy_b in zip(matches.pairs, matches.xy_a, matches.xy_b):
        entry = {"pair": [a, b], "matches": int(len(xy_a)), "bridged": False}
        report.append(entry)
        cam, z = lift(xy_a, depth[a], intrinsics, size)
        xy_a, xy_b, cam = xy_a[z > 0], xy_b[z > 0], cam[z > 0]
        next_from_this, inliers = pose_from_matches(cam, xy_b, intrinsics)
        entry["pnp_inliers"] = int(len(inliers))
        if next_from_this is None:
            continue
        moved = world[a] @ np.linalg.inv(next_from_this)
        world[b:] = (moved @ np.linalg.inv(world[b]))[None] @ world[b:]
        links.append((a, b, xy_a[inliers], xy_b[inliers]))
        entry["bridged"] = True
        placed.append(b)
    attempted = {tuple(e["pair"]) for e in report}
    return world, links, report, placed


def thin_tracks(tracks: Tracks, max_per_track: int | None) -> Tracks:
    """Tracks with at most `max_per_track` observations each, evenly spaced along the track
    (first and last kept). Consecutive observations of a long flow track (every frame of a
    --stride 1 run) add little but cost the adjustment the square of the track's length."""
    lengths = tracks.lengths()
    if max_per_track is None or lengths.max(initial=0) <= max_per_track:
        return tracks
    order = np.lexsort((tracks.frame, tracks.point))  # by track, then along it
    point = tracks.point[order]
    rank = np.arange(len(point)) - np.searchsorted(point, point)  # position along its track
    spacing = np.maximum(lengths[point] - 1, 1) / (max_per_track - 1)
    slot = np.round(rank / spacing)  # the nearest of the evenly spaced positions
    keep = (lengths[point] <= max_per_track) | (np.round(slot * spacing) == rank)
    idx = np.sort(order[keep])
    return Tracks(tracks.point[idx], tracks.frame[idx], tracks.xy[idx], tracks.count)


def bounded(tracks: Tracks, max_observations: int | None) -> tuple[Tracks, float]:
    """At most `max_observations` observations: whole tracks, taken in the order of a fixed hash
    of their id (deterministic, spread evenly over the video) while they fit. Returns the
    tracks and the share of observations kept."""
    if max_observations is None or len(tracks.point) <= max_observations:
        return tracks, 1.0
    ids = np.arange(tracks.count, dtype=np.uint64)
    hashed = (ids * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)  # Fibonacci hashing: well spread
    order = np.argsort(hashed, kind="stable")
    fits = np.cumsum(tracks.lengths()[order]) <= max_observations
    ok = np.zeros(tracks.count, bool)
    ok[order[fits]] = True
    kept = tracks.keep(ok)
    return kept, len(kept.point) / len(tracks.point)


@dataclass
class Reconstruction:
    """The refined estimate (the stage's result, in work/reconstruction/)."""

    world_from_cam: np.ndarray  # (frame, 4, 4)
    intrinsics: np.ndarray  # (3, 3) at the working size
    model_dir: Path  # the COLMAP model (binary) at the working size
    stats: dict = field(default_factory=dict)
    pose_source: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    weak_keyframes: list[int] = field(default_factory=list)  # positions

    def model(self):
        return colmap.read_reconstruction(self.model_dir)

    def save(self, folder: Path) -> None:
        np.save(folder / "world_from_cam.npy", self.world_from_cam)
        (folder / "reconstruction.json").write_text(json.dumps({
            "version": VERSION, "intrinsics": self.intrinsics.tolist(), "stats": self.stats,
            "pose_source": self.pose_source, "warnings": self.warnings, "weak_keyframes": self.weak_keyframes},
            indent=1, default=float))

    @staticmethod
    def load(folder: Path) -> Reconstruction:
        try:
            record = json.loads((folder / "reconstruction.json").read_text())
            world = np.load(folder / "world_from_cam.npy")
        except (OSError, ValueError) as exc:
            raise InputError(f"the reconstruction in {folder} is unreadable ({exc})", "rerun 'flowcam poses'") from None
        if record.get("version") != VERSION:
            raise InputError(f"{folder} was written by another flowcam version", "rerun 'flowcam poses'")
        return Reconstruction(world, np.array(record["intrinsics"]), folder / "model", record["stats"],
                              record["pose_source"], record["warnings"], record["weak_keyframes"])


def reconstruct(world_from_cam: np.ndarray, intrinsics: np.ndarray, depth: np.ndarray, images: DiskArray,
                tracks: Tracks, matches: Matches, names: list[str], indices: list[int], pose_source: list[str], *,
                adjust: bool, refine_focal: bool, static: bool, folder: Path, reporter,
                max_observations: int | None = DEFAULT_MAX_OBSERVATIONS) -> Reconstruction:
    """The stage (see the module docstring); the model is written to folder/model."""
    frames = len(names)
    size = (images.frame_shape[1], images.frame_shape[0])
    warnings: list[str] = []
    pose_source = list(pose_source)
    links, bridges = [], []
    if matches.report:
        world_from_cam, links, bridges, placed = bridge(world_from_cam, intrinsics, depth, size, matches)
        for b in placed:
            pose_source[b] = "SIFT bridge (flow failed from the keyframe before)"
        failed = [tuple(r["pair"]) for r in matches.report if tuple(r["pair"]) not in
                  {tuple(e["pair"]) for e in bridges if e["bridged"]}]
        if links:
            warnings.append(f"optical flow failed between {len(matches.report)} keyframe pair(s); {len(links)} "
                            "reconnected with SIFT matches")
        if failed:
            named = ", ".join(f"{indices[a]}→{indices[b]}" for a, b in failed[:5]) + ("…" if len(failed) > 5 else "")
            warnings.append(
                f"optical flow failed between keyframes {named} and feature matching could not bridge them: the "
                "path may be wrong there — a cut in the video? split it there, or lower --flow-target")
    adjust = adjust and not static
    all_tracks = thin_tracks(add_links(tracks, links), MAX_TRACK_OBSERVATIONS)
    uncapped = len(all_tracks.point)
    all_tracks, share = bounded(all_tracks, max_observations)
    stats: dict = {"bridges": bridges, "observations_before_cap": uncapped, "observation_cap": max_observations}
    if share < 1:
        stats["observations_share"] = share
        warnings.append(f"the bundle adjustment used {100 * share:.0f} % of the {uncapped} track observations, to "
                        f"stay within the memory bound (--max-memory)")
    with reporter.stage("bundle adjustment" if adjust else "sparse points", total=BA_ITERATIONS if adjust else None) as advance:
        rec, stats_model, adjusted = _sparse_model(world_from_cam, intrinsics, size, names, images, depth, all_tracks,
                                                   adjust=adjust, refine_focal=refine_focal, advance=advance)
    stats.update(stats_model)
    if adjust and not adjusted:
        warnings.append("bundle adjustment did not give a usable solution (or had too few tracks to run); "
                        "kept the feed-forward poses")
        rec, stats_model, _ = _sparse_model(world_from_cam, intrinsics, size, names, images, depth, all_tracks,
                                            adjust=False, refine_focal=False, advance=lambda n=1: None)
        stats.update(stats_model)
    if stats["points3D"] == 0:
        raise GeometryError("no 3D points could be triangulated from the flow tracks",
                            "the video may be too short, too blurry or without texture")
    refined, refined_k, _, _ = colmap.read_model(rec, frames)
    counts = colmap.observation_counts(rec, frames)
    stats["observations_per_frame"] = counts.tolist()
    weak = [] if static else [int(i) for i in np.flatnonzero(counts < MIN_FRAME_OBSERVATIONS)]
    if len(weak) > frames / 2:
        raise GeometryError(
            f"the estimate is unusable: {len(weak)} of {frames} keyframes are seen by fewer than "
            f"{MIN_FRAME_OBSERVATIONS} consistent point tracks",
            "the video may lack texture or parallax, or have cuts; try another clip, a lower --flow-target, "
            "or --stride 1")
    if weak:
        shown = [indices[i] for i in weak]
        warnings.append(f"{len(weak)} keyframe(s) are weakly constrained (fewer than {MIN_FRAME_OBSERVATIONS} "
                        f"point tracks): {shown[:8]}{'…' if len(shown) > 8 else ''}")
    stats["mode"] = "ba" if adjust and adjusted else ("none" if not adjust else "none (fallback)")
    if stats["mode"] == "ba":
        pose_source = [s if s == "static" else f"bundle adjustment (started from: {s})" for s in pose_source]
    model_dir = folder / "model"
    colmap.write_model(rec, model_dir)
    result = Reconstruction(refined, refined_k, model_dir, stats, pose_source, warnings, weak)
    result.save(folder)
    return result


def _sparse_model(world_from_cam, intrinsics, size, names, images, depth, all_tracks, *, adjust, refine_focal,
                  advance):
    """The sparse model from the tracks: with `adjust`, points from the network's depth →
    bundle adjustment → every track re-triangulated → adjustment → outliers removed →
    adjustment. Without: the points from the depth, kept where they agree with the cameras.
    Returns the pycolmap model, statistics and whether the adjustment was usable."""
    frames = len(names)
    points, ok = initial_points(all_tracks, world_from_cam, intrinsics, depth, size)
    tracks = all_tracks.keep(ok)
    observations = (tracks.point, tracks.frame, tracks.xy)
    rec = colmap.build_reconstruction(world_from_cam, names, intrinsics, size, observations, points[ok],
                                      track_colors(tracks, images), shared_focal=refine_focal)
    stats = {
        "tracks": all_tracks.count,
        "observations": int(len(all_tracks.point)),
        "mean_track_length": float(len(all_tracks.point) / max(all_tracks.count, 1)),
        "reprojection_error_px_before": colmap.mean_reprojection_error(rec),
    }
    usable = False
    if adjust and tracks.count >= 10:
        runs = [colmap.bundle_adjust(rec, refine_focal=refine_focal, max_iterations=BA_PASSES[0], on_iterations=advance)]
        cameras, camera_k, _, _ = colmap.read_model(rec, frames)
        points, ok = triangulate(all_tracks, cameras, camera_k)
        if ok.sum() >= 10:
            tracks = all_tracks.keep(ok)
            observations = (tracks.point, tracks.frame, tracks.xy)
            rec = colmap.build_reconstruction(cameras, names, camera_k, size, observations, points[ok],
                                              track_colors(tracks, images), shared_focal=refine_focal)
            runs.append(colmap.bundle_adjust(rec, refine_focal=refine_focal, max_iterations=BA_PASSES[1],
                                             on_iterations=advance))
        stats["retriangulated"] = int(ok.sum())
        stats["outliers_removed"] = colmap.remove_outliers(rec, OUTLIER_PX)
        runs.append(colmap.bundle_adjust(rec, refine_focal=refine_focal, max_iterations=BA_PASSES[2],
                                         on_iterations=advance))
        stats["outliers_removed"] += colmap.remove_outliers(rec, OUTLIER_PX)  # what the last pass broke
        stats["bundle_adjustment"] = runs
        usable = all(r["usable"] for r in runs)
    else:
        stats["outliers_removed"] = colmap.remove_outliers(rec, 4 * OUTLIER_PX)
    stats["reprojection_error_px_after"] = colmap.mean_reprojection_error(rec)
    stats["points3D"] = int(rec.num_points3D())
    return rec, stats, usable
