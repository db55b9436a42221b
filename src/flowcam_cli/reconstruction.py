"""Stage 5, the reconstruction: the sparse model, bundle-adjusted with pycolmap.

FlowCam composes frame-to-frame poses, so it drifts. Here each track's 3D point starts from the
network's depth and poses; across keyframe pairs where flow broke, verified feature matches
lifted with the network's depth place the next keyframe by PnP (a "bridge"). Bundle adjustment
then refines all poses and points (and the focal length when it was estimated) together; every
track is re-triangulated from the adjusted cameras (so the result hinges little on the network's
depth), adjusted again, observations that still reproject badly are dropped, and a last pass
runs. Keyframes seen by fewer than `MIN_FRAME_OBSERVATIONS` tracks count as weakly constrained.
With unknown intrinsics (and `focal_from="features"`, the default), the camera (focal length and
distortion) comes from an adjustment of the feature tracks alone where those determine it
(`_feature_calibration`; with camera model auto, k1 only where they determine it too) and is
held while all tracks adjust: chained flow pulls the focal length short. `focal_from="all"`
lets all tracks refine it instead.
With `flow_confidence_share`, flow tracks are first cut at that share of each keyframe pair's
steps that the network's confidence MLP trusts least (the paper's weights, used to reject,
since the adjustment takes no weight per observation). With `track_span`, flow tracks are cut
into pieces of at most that many keyframes.

Memory stays bounded on long videos: the adjustment runs on at most `max_observations`
observations (whole tracks, chosen evenly by a fixed hash of their id; every keyframe keeps its
share), which bounds the model that is written too. Past MAX_GLOBAL_KEYFRAMES keyframes the
global mapper (whose memory grows with its view graph) runs on overlapping windows of keyframes
whose models are chained by the Sim(3) of the keyframes they share, and that one start goes
into the same bounded adjustment (local solutions, then one global pass over bounded tracks).

The result (`Reconstruction`, in work/reconstruction/) holds the cameras, the intrinsics, the
COLMAP model at the working size and the statistics.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import colmap, video
from .errors import GeometryError, InputError
from .flow import pose_from_matches
from .tracks import Tracks, add_links, connected_pieces, split_at_pairs, split_by_span, split_unconfident, track_colors
from .workspace import DiskArray

VERSION = 7  # 2: the focal length's uncertainty; 3: pieces; 4: the global mapper on windows of long videos;
# 5: the focal length from the feature tracks; 6: from them by default, k1 only where the data support it;
# 7: the Cauchy loss's scale 2 -> 0.5 px
OUTLIER_PX = 4.0  # observations reprojecting worse than this after the first pass are dropped
LOSS_SCALE_PX = 0.5  # the adjustments' Cauchy loss: a residual of this many px counts half as much as a small one
MIN_FRAME_OBSERVATIONS = 10  # a keyframe seen by fewer point tracks counts as not registered
DEFAULT_MAX_OBSERVATIONS = 2_000_000  # about 3.5 GB of bundle adjustment; --max-memory scales it
BYTES_PER_OBSERVATION = 2000  # measured: 1.5-1.7 kB of peak memory per adjusted observation (global mapper, Ceres, covariance)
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
            finite = np.isfinite(rows).all((1, 2))  # a camera the adjustment lost (NaN) sees nothing
            rows[~finite] = 0.0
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
            ok[ids] = finite & good & in_front & (error.max(1) <= max_error_px) & (parallax >= min_angle_deg)
    return points, ok


def bridge(world_from_cam: np.ndarray, intrinsics: np.ndarray, depth: np.ndarray, size: tuple[int, int],
           broken: list[int], features) -> tuple[np.ndarray, list, list[dict], list[int]]:
    """Re-localise after each broken keyframe pair (i, i + 1), where flow failed: among the
    verified feature matches between a keyframe a <= i (any earlier one, not only the neighbour)
    and b > i, lifted with keyframe a's depth, the PnP pose of b with the most inliers places the
    whole piece after the break (which moves rigidly with it). Returns the cameras, the PnP
    inlier matches as links for the adjustment, a report per break and the keyframes placed."""
    world = world_from_cam.copy()
    links, report, placed = [], [], []
    for i in broken:
        entry = {"pair": [i, i + 1], "bridged": False, "candidates": 0}
        report.append(entry)
        if features is None:
            continue
        best = None
        later = [j for j in broken if j > i]
        end = min(later[0] if later else len(world) - 1, i + 8)  # within the piece after the break
        for (a, b), m in zip(features.pairs, features.matches):
            if not (a <= i < b <= end):
                continue
            entry["candidates"] += 1
            xy_a = features.keypoints[a][m[:, 0]].astype(np.float64)
            xy_b = features.keypoints[b][m[:, 1]].astype(np.float64)
            cam, z = lift(xy_a, depth[a], intrinsics, size)
            ok = z > 0
            b_from_a, inliers = pose_from_matches(cam[ok], xy_b[ok], intrinsics)
            if b_from_a is not None and (best is None or len(inliers) > len(best[3])):
                best = (a, b, b_from_a, inliers, xy_a[ok], xy_b[ok])
        if best is None:
            continue
        a, b, b_from_a, inliers, xy_a, xy_b = best
        moved = world[a] @ np.linalg.inv(b_from_a)  # where b belongs
        world[i + 1 :] = (moved @ np.linalg.inv(world[b]))[None] @ world[i + 1 :]
        links.append((a, b, xy_a[inliers], xy_b[inliers]))
        entry.update(bridged=True, via=[a, b], pnp_inliers=int(len(inliers)))
        placed.extend(range(i + 1, b + 1))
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
    pieces: list[list[int]] = field(default_factory=list)  # positions of each model's keyframes, largest first
    # (always set by `reconstruct`: one piece of every keyframe when the video held together)

    def main_piece(self) -> list[int]:
        """The keyframes (positions) of sparse/0: the largest piece."""
        return self.pieces[0]

    def model(self):
        return colmap.read_reconstruction(self.model_dir)

    def save(self, folder: Path) -> None:
        np.save(folder / "world_from_cam.npy", self.world_from_cam)
        (folder / "reconstruction.json").write_text(json.dumps({
            "version": VERSION, "intrinsics": self.intrinsics.tolist(), "stats": self.stats,
            "pose_source": self.pose_source, "warnings": self.warnings, "weak_keyframes": self.weak_keyframes,
            "pieces": self.pieces},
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
                              record["pose_source"], record["warnings"], record["weak_keyframes"], record["pieces"])


MAX_GLOBAL_KEYFRAMES = 800  # longer videos run the global mapper on overlapping windows (its memory is not bounded)
FLOW_PAIR_SPAN = 5  # flow tracks give the view graph the pairs up to this many keyframes apart
MIN_PAIR_TRACKS = 30


def flow_view_graph(tracks: Tracks, frames: int, span: int = FLOW_PAIR_SPAN,
                    min_tracks: int = MIN_PAIR_TRACKS) -> tuple[list[np.ndarray], list, list]:
    """The flow tracks as keypoints per keyframe and matches between keyframes up to `span`
    apart that share at least `min_tracks` tracks (for the global mapper)."""
    order = np.lexsort((tracks.point, tracks.frame))
    frame, point, xy = tracks.frame[order], tracks.point[order], tracks.xy[order]
    starts = np.searchsorted(frame, np.arange(frames + 1))
    keypoints = [xy[starts[f] : starts[f + 1]] for f in range(frames)]
    ids = [point[starts[f] : starts[f + 1]] for f in range(frames)]
    pairs, matches = [], []
    for a in range(frames):
        for b in range(a + 1, min(frames, a + span + 1)):
            common, ia, ib = np.intersect1d(ids[a], ids[b], assume_unique=True, return_indices=True)
            if len(common) >= min_tracks:
                pairs.append((a, b))
                matches.append(np.stack([ia, ib], 1))
    return keypoints, pairs, matches


def choose_camera(camera_model: str, size: tuple[int, int], intrinsics: np.ndarray, *, intrinsics_known: bool,
                  distortion: tuple[float, ...] | None) -> tuple[object, bool, bool]:
    """The starting camera and what the adjustment refines (focal, distortion). Known intrinsics
    are held (PINHOLE, or OPENCV with the given distortion); unknown ones are refined: `auto` and
    `simple_radial` a single focal length (square pixels) and k1, `pinhole` a single focal
    length, `opencv` fx, fy and k1, k2, p1, p2."""
    if camera_model not in ("auto",) + colmap.CAMERA_MODELS:
        raise ValueError(camera_model)
    if intrinsics_known:
        if distortion:
            model = "simple_radial" if camera_model == "simple_radial" and len(distortion) == 1 else "opencv"
        else:
            model = "pinhole" if camera_model in ("auto", "pinhole") else camera_model
        refine_extra = not distortion and model != "pinhole"
    else:
        model = {"auto": "simple_radial", "pinhole": "simple_pinhole"}.get(camera_model, camera_model)
        refine_extra = model in ("simple_radial", "opencv") and not distortion
    return colmap.make_camera(model, size, intrinsics, distortion), not intrinsics_known, refine_extra


def constant_velocity_start(tracks: Tracks, camera, frames: int) -> np.ndarray:
    """A network-free start: no rotation, one step forward (along z) per keyframe."""
    world = np.repeat(np.eye(4)[None], frames, 0)
    world[:, 2, 3] = np.arange(frames) * 0.1
    return world


def essential_start(tracks: Tracks, camera, frames: int) -> np.ndarray:
    """A network-free start: visual odometry from the essential matrix of each consecutive pair's
    flow tracks (a unit step per pair; a pair without a solution repeats the previous motion)."""
    import cv2

    pinhole, k = _pinhole(tracks, camera)
    keypoints, pairs, matches = flow_view_graph(pinhole, frames, span=1, min_tracks=8)
    found = {a: m for (a, _), m in zip(pairs, matches)}
    world = [np.eye(4)]
    step = np.eye(4)
    step[2, 3] = -0.1
    for a in range(frames - 1):
        if a in found:
            xa, xb = keypoints[a][found[a][:, 0]] - 0.5, keypoints[a + 1][found[a][:, 1]] - 0.5
            try:
                e, mask = cv2.findEssentialMat(xa, xb, k, method=cv2.RANSAC, prob=0.999, threshold=1.0)
                if e is not None and e.shape == (3, 3):
                    _, rot, t, _ = cv2.recoverPose(e, xa, xb, k, mask=mask)
                    step = np.eye(4)
                    step[:3, :3], step[:3, 3] = rot, 0.1 * t.ravel() / max(np.linalg.norm(t), 1e-12)
            except cv2.error:
                pass
        world.append(world[-1] @ np.linalg.inv(step))  # step is cam_{a+1}_from_cam_a
    return np.stack(world)


NETWORK_FREE_STARTS = {"constant-velocity": constant_velocity_start, "essential": essential_start}


def _global_models(names, camera, tracks, features, *, intrinsics_known, folder):
    """The global mapper over flow and feature correspondences: its models (largest first, each
    {frame: world_from_cam} in a frame of its own), the refined camera and a report."""
    frames = len(names)
    flow_keypoints, pairs, matches = flow_view_graph(tracks, frames)
    all_keypoints = flow_keypoints
    if features is not None:
        offsets = [len(k) for k in flow_keypoints]
        all_keypoints = [np.concatenate([f, k.astype(np.float64)]) for f, k in zip(flow_keypoints, features.keypoints)]
        known = {pair: n for n, pair in enumerate(pairs)}
        for (a, b), m in zip(features.pairs, features.matches):
            shifted = m + np.array([offsets[a], offsets[b]])
            if (a, b) in known:
                matches[known[(a, b)]] = np.concatenate([matches[known[(a, b)]], shifted])
            else:
                known[(a, b)] = len(pairs)
                pairs.append((a, b))
                matches.append(shifted)
    models, mapped_camera, report = colmap.global_mapping(names, camera, all_keypoints, pairs, matches,
                                                          intrinsics_known=intrinsics_known, work=folder / "global")
    shutil.rmtree(folder / "global", ignore_errors=True)
    return models, (camera if intrinsics_known else mapped_camera), report


def _global_start(names, camera, tracks, features, *, intrinsics_known, folder):
    """The keyframes placed by the global mapper (all its models, each in its own frame; NaN
    where none placed one), the camera and a report; None for the poses where it placed none."""
    models, mapped, report = _global_models(names, camera, tracks, features, intrinsics_known=intrinsics_known,
                                            folder=folder)
    if not models:
        return None, None, report
    world = np.full((len(names), 4, 4), np.nan)
    for model in models:  # each in a frame of its own: the adjustment keeps unjoined pieces apart
        for frame, matrix in model.items():
            world[frame] = matrix
    return world, mapped, report


GLOBAL_WINDOW = 400  # keyframes per global-mapper window on long videos
GLOBAL_WINDOW_OVERLAP = 100  # keyframes shared by consecutive windows
MIN_SHARED_KEYFRAMES = 8  # a window's model joins the path placed so far through at least this many
MAX_JOIN_ROTATION_DEG = 3.0  # the shared keyframes' median rotation gap after the Sim(3) join, at most
MAX_JOIN_RESIDUAL = 0.1  # and their centres' median gap, relative to their spread


def windows(frames: int, size: int | None = None, overlap: int | None = None) -> list[tuple[int, int]]:
    """Overlapping keyframe windows [start, end) covering `frames`: as few as fit windows of at
    most `size` keyframes (GLOBAL_WINDOW) with consecutive ones sharing at least `overlap`
    (GLOBAL_WINDOW_OVERLAP), all of one length and spread evenly."""
    size = GLOBAL_WINDOW if size is None else size
    overlap = GLOBAL_WINDOW_OVERLAP if overlap is None else overlap
    if frames <= size:
        return [(0, frames)]
    count = math.ceil((frames - overlap) / (size - overlap))
    length = math.ceil((frames + (count - 1) * overlap) / count)
    starts = np.round(np.linspace(0, frames - length, count)).astype(int)
    return [(int(s), int(s) + length) for s in starts]


def _window_input(tracks: Tracks, features, start: int, end: int):
    """The tracks' observations and the verified feature matches within keyframes [start, end),
    renumbered from 0."""
    from .matching import FeatureMatches

    inside = (tracks.frame >= start) & (tracks.frame < end)
    local = Tracks(tracks.point[inside], tracks.frame[inside] - start, tracks.xy[inside], tracks.count)
    if features is None:
        return local, None
    kept = [(a - start, b - start, m) for (a, b), m in zip(features.pairs, features.matches)
            if start <= a and b < end]
    return local, FeatureMatches(features.keypoints[start:end], [(a, b) for a, b, _ in kept],
                                 [m for _, _, m in kept], features.tracks)


def join_sim3(placed: np.ndarray, model: np.ndarray) -> tuple[np.ndarray | None, float, float]:
    """The Sim(3) that carries `model`'s cameras (k, 4, 4) onto the same keyframes already
    `placed` (k, 4, 4), and how well it fits: the median rotation gap (degrees) and the median
    centre gap relative to the centres' spread. None where the centres do not determine it."""
    import torch

    from . import geometry
    from .evaluation import rotation_angle_deg

    try:
        sim = geometry.sim3_from_shared_frames(torch.from_numpy(placed), torch.from_numpy(model)).numpy()
    except GeometryError:
        return None, float("inf"), float("inf")
    moved = _apply(sim, model)
    rotation = float(np.median(rotation_angle_deg(np.einsum("nji,njk->nik", placed[:, :3, :3], moved[:, :3, :3]))))
    centres = placed[:, :3, 3]
    spread = float(np.sqrt(((centres - centres.mean(0)) ** 2).sum(1).mean()))
    residual = float(np.median(np.linalg.norm(moved[:, :3, 3] - centres, axis=1))) / max(spread, 1e-12)
    return sim, rotation, residual


def _apply(sim: np.ndarray, world: np.ndarray) -> np.ndarray:
    import torch

    from . import geometry

    return geometry.apply_sim3(torch.from_numpy(sim), torch.from_numpy(world)).numpy()


def chain_models(frames: int, models: list[dict[int, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Models of overlapping windows (in order; each {frame: world_from_cam} in a frame of its
    own) joined into paths: each model is carried by the Sim(3) of the keyframes it shares with
    a path placed so far (at least MIN_SHARED_KEYFRAMES of them, fitting within
    MAX_JOIN_ROTATION_DEG and MAX_JOIN_RESIDUAL) and adds its other keyframes to it; a model that
    also shares enough with a second path joins the two; one that joins none starts a path of
    its own (never glued by a guess). Returns the cameras (frame, 4, 4; NaN where no model
    placed one), the path of each keyframe (-1: none) and a report per model."""
    world = np.full((frames, 4, 4), np.nan)
    path = np.full(frames, -1)
    paths = 0
    report = []
    for model in models:
        keys = np.array(sorted(model))
        cams = np.stack([model[k] for k in keys])
        entry = {"keyframes": len(keys)}
        report.append(entry)
        shared_paths = [int(p) for p in np.unique(path[keys]) if p >= 0]
        joined = None
        for p in sorted(shared_paths, key=lambda q: -int((path[keys] == q).sum())):
            shared = path[keys] == p
            if shared.sum() < MIN_SHARED_KEYFRAMES:
                continue
            sim, rotation, residual = join_sim3(world[keys[shared]], cams[shared])
            entry.setdefault("joins", []).append({"path": p, "shared": int(shared.sum()),
                                                  "rotation_gap_deg": rotation, "centre_gap": residual})
            if sim is None or rotation > MAX_JOIN_ROTATION_DEG or residual > MAX_JOIN_RESIDUAL:
                continue
            moved = _apply(sim, cams)
            if joined is None:  # the model joins path p: its new keyframes placed in p's frame
                joined = p
                new = path[keys] < 0
                world[keys[new]] = moved[new]
                path[keys[new]] = p
                cams = moved
            else:  # it also joins path p: carry all of p onto the joined path through it
                members = np.flatnonzero(path == p)
                world[members] = _apply(np.linalg.inv(sim), world[members])
                path[members] = joined
        if joined is None:
            new = path[keys] < 0
            if new.sum() >= 2:
                world[keys[new]] = cams[new]
                path[keys[new]] = joined = paths
                paths += 1
        entry["path"] = joined
    return world, path, report


def fill_from_network(world: np.ndarray, path: np.ndarray, network: np.ndarray) -> list[int]:
    """Give the keyframes no model placed (NaN in `world`, in place) a start: the network's
    motion from the nearest placed keyframe, its steps scaled to the path's (the median ratio of
    consecutive placed keyframes' steps). The bundle adjustment then decides; returns them."""
    placed = np.flatnonzero(path >= 0)
    filled = [int(f) for f in np.flatnonzero(path < 0)]
    if not filled or not len(placed):
        return []
    scales = {}
    for p in np.unique(path[placed]):
        same = placed[path[placed] == p]
        steps = [(a, b) for a, b in zip(same[:-1], same[1:]) if b == a + 1]
        ratios = [np.linalg.norm(world[b, :3, 3] - world[a, :3, 3]) /
                  max(np.linalg.norm(network[b, :3, 3] - network[a, :3, 3]), 1e-12) for a, b in steps]
        scales[int(p)] = float(np.median(ratios)) if ratios else 1.0
    for f in filled:
        anchor = int(placed[np.argmin(np.abs(placed - f))])
        relative = np.linalg.inv(network[anchor]) @ network[f]
        relative[:3, 3] *= scales[int(path[anchor])]
        world[f] = world[anchor] @ relative
        path[f] = path[anchor]
    return filled


def _windowed_global_start(names, camera, tracks, features, network, *, intrinsics_known, folder,
                           max_observations, reporter):
    """The global mapper on overlapping windows of keyframes (each bounded), chained by the
    keyframes they share (see `chain_models`); keyframes no window placed start from the
    network's motion (`fill_from_network`). Returns the cameras, the camera and a report."""
    frames = len(names)
    spans = windows(frames)
    models, cameras, reports = [], [], []
    with reporter.stage("global mapper (windows)", total=len(spans)) as advance:
        for start, end in spans:
            local_tracks, local_features = _window_input(tracks, features, start, end)
            found, mapped, report = _global_models(names[start:end], camera, bounded(local_tracks, max_observations)[0],
                                                   local_features, intrinsics_known=intrinsics_known, folder=folder)
            report["window"] = [start, end]
            reports.append(report)
            models.extend({start + f: m for f, m in model.items()} for model in found)
            if mapped is not None:
                cameras.append(mapped)
            advance(1)
    world, path, joins = chain_models(frames, models)
    report = {"windows": reports, "joins": joins, "paths": int(path.max()) + 1, "placed": int((path >= 0).sum())}
    report["models"] = [int((path == p).sum()) for p in range(report["paths"])]
    if not (path >= 0).any():
        return None, None, report
    report["filled_from_network"] = fill_from_network(world, path, network)
    if not intrinsics_known and cameras:  # the windows' calibrations: their median, refined by the adjustment
        mapped = colmap.copy_camera(cameras[0])
        same = [c.params for c in cameras if c.model == mapped.model]
        mapped.params = np.median(np.stack(same), 0)
        camera = mapped
    return world, camera, report


def reconstruct(world_from_cam: np.ndarray, intrinsics: np.ndarray, depth: np.ndarray, images: DiskArray,
                tracks: Tracks, broken: list[int], features, names: list[str], indices: list[int],
                pose_source: list[str], *, adjust: bool, refine_focal: bool, static: bool, folder: Path, reporter,
                max_observations: int | None = DEFAULT_MAX_OBSERVATIONS, start: str = "auto",
                camera_model: str = "auto", distortion: tuple[float, ...] | None = None,
                flow_confidence: np.ndarray | None = None, flow_confidence_share: float = 0.0,
                track_span: int = 0, focal_from: str = "features") -> Reconstruction:
    """The stage (see the module docstring); the model is written to folder/model.

    `start`: "network" — the network's chained poses (re-localised across breaks); "global" —
    the global mapper over flow and feature correspondences; "auto" — the global mapper, and the
    network's poses too where it fails or leaves doubts (then the one that keeps more
    observations within the outlier bound, and then the lower error, wins). On videos of more
    than MAX_GLOBAL_KEYFRAMES keyframes the global mapper runs on overlapping windows of
    GLOBAL_WINDOW keyframes, chained by the keyframes they share (`chain_models`)."""
    frames = len(names)
    size = (images.frame_shape[1], images.frame_shape[0])
    warnings: list[str] = []
    pose_source = list(pose_source)
    adjust = adjust and not static
    requested = adjust
    camera, refine_focal, refine_extra = choose_camera(camera_model, size, intrinsics, intrinsics_known=not refine_focal,
                                                       distortion=distortion)
    if static:
        refine_focal = refine_extra = False
    feed_forward = world_from_cam.copy()
    steps_cut = dropped = 0
    observations = len(tracks.point)
    tracks = split_at_pairs(tracks, broken)  # flow through a broken pair is chance, not evidence
    cut_at_breaks = observations - len(tracks.point)
    if flow_confidence_share > 0 and flow_confidence is not None and len(flow_confidence):
        observations = len(tracks.point)
        tracks, steps_cut = split_unconfident(tracks, flow_confidence, size, flow_confidence_share)
        dropped = observations - len(tracks.point)
    if track_span:
        tracks = split_by_span(tracks, track_span)
    world_from_cam, links, bridges, placed = bridge(world_from_cam, intrinsics, depth, size, broken, features)
    for b in placed:
        pose_source[b] = "re-localised by PnP on feature matches (flow failed before it)"
    failed = [tuple(e["pair"]) for e in bridges if not e["bridged"]]
    if links:
        warnings.append(f"optical flow failed between {len(bridges)} keyframe pair(s); {len(links)} re-localised "
                        "with verified feature matches")
    flow_tracks = thin_tracks(tracks, MAX_TRACK_OBSERVATIONS)
    parts = [flow_tracks]
    if features is not None and features.tracks.count:
        parts.append(thin_tracks(features.tracks, MAX_TRACK_OBSERVATIONS))
    all_tracks = add_links(merge_tracks(parts), links)
    uncapped = len(all_tracks.point)
    all_tracks, share = bounded(all_tracks, max_observations)
    calibration_tracks = None  # the feature tracks that set the focal length: at most CALIBRATION_OBSERVATIONS
    if refine_focal and focal_from == "features" and len(parts) > 1:
        calibration_tracks = bounded(parts[1], min(max_observations or CALIBRATION_OBSERVATIONS,
                                                   CALIBRATION_OBSERVATIONS))[0]
    select_distortion = camera_model == "auto"  # k1 only where the feature tracks determine it
    ba_total = BA_ITERATIONS * (1 if calibration_tracks is None else 3 if select_distortion and refine_extra else 2)

    def adjusted(world, cam, advance, init="depth"):
        """One start's adjustment (see `_sparse_model`); with unknown intrinsics, the camera from
        the feature tracks alone where they determine it, held while all tracks adjust."""
        calibration = None
        if calibration_tracks is not None:
            held, calibration = _feature_calibration(world, cam, size, names, images, depth, calibration_tracks,
                                                     refine_extra=refine_extra, select_distortion=select_distortion,
                                                     advance=advance, init=init)
            if held is not None:  # from the features' cameras, which agree with it
                result = _sparse_model(held[0], held[1], size, names, images, depth, all_tracks, adjust=True,
                                       refine_focal=False, refine_extra=False, advance=advance, init="triangulate")
                result[1].update(calibration=calibration, focal_source="feature tracks (held while all tracks adjust)",
                                 focal_uncertainty=calibration["focal_uncertainty"])
                return result
        result = _sparse_model(world, cam, size, names, images, depth, all_tracks, adjust=True,
                               refine_focal=refine_focal, refine_extra=refine_extra, advance=advance, init=init)
        if calibration is not None:
            result[1].update(calibration=calibration, focal_source=f"all tracks ({calibration['rejected']})")
        elif refine_focal:
            result[1]["focal_source"] = "all tracks"
        return result

    stats: dict = {"bridges": bridges, "observations_before_cap": uncapped, "observation_cap": max_observations,
                   "feature_tracks": features.tracks.count if features is not None else 0,
                   "flow_confidence_share": flow_confidence_share, "flow_steps_cut_by_confidence": steps_cut,
                   "flow_observations_dropped_by_confidence": dropped, "track_span": track_span,
                   "flow_observations_dropped_at_breaks": cut_at_breaks}
    if share < 1:
        stats["observations_share"] = share
        warnings.append(f"the bundle adjustment used {100 * share:.0f} % of the {uncapped} track observations, to "
                        f"stay within the memory bound (--max-memory)")
    starts: dict = {}
    reasons: list[str] = []
    if adjust and start in ("auto", "global") and frames >= 3:
        # the mapper's input bounded like the adjustment's: its memory grows with the correspondences
        if frames > MAX_GLOBAL_KEYFRAMES:
            world, mapped, report = _windowed_global_start(names, camera, tracks, features, world_from_cam,
                                                           intrinsics_known=not refine_focal, folder=folder,
                                                           max_observations=max_observations, reporter=reporter)
        else:
            with reporter.stage("global mapper", total=None):
                world, mapped, report = _global_start(names, camera, bounded(tracks, max_observations)[0],
                                                      features, intrinsics_known=not refine_focal, folder=folder)
        stats["global_mapper"] = report
        registered = 0 if world is None else int(np.isfinite(world[:, 0, 0]).sum())
        report["registered"] = registered
        if registered == frames:
            with reporter.stage("bundle adjustment", total=ba_total) as advance:
                starts["global"] = adjusted(world, mapped, advance, init="triangulate")
            reasons = _doubts(starts["global"], frames)
            if len(report.get("models", [])) > 1:  # our tracks may join what it left apart
                reasons.append(f"the global mapper placed the keyframes in {len(report['models'])} pieces")
            if report.get("filled_from_network"):
                reasons.append(f"{len(report['filled_from_network'])} keyframe(s) no window of the global mapper "
                               "placed started from the network's motion")
        else:
            reasons = [f"the global mapper registered {registered} of {frames} keyframes"
                       + (f" in {len(report['models'])} pieces" if len(report.get("models", [])) > 1 else "")]
    if start == "network" or not adjust or (start == "auto" and (reasons or not starts)):
        total = ba_total if adjust else None
        with reporter.stage("bundle adjustment (network start)" if adjust else "sparse points", total=total) as advance:
            starts["network"] = adjusted(world_from_cam, camera, advance) if adjust else _sparse_model(
                world_from_cam, camera, size, names, images, depth, all_tracks, adjust=False, refine_focal=False,
                refine_extra=False, advance=advance)
    stats["network_start_because"] = reasons
    if adjust and start in NETWORK_FREE_STARTS:  # for measuring what the network's start is worth
        world = NETWORK_FREE_STARTS[start](tracks, camera, frames)
        with reporter.stage(f"bundle adjustment ({start} start)", total=ba_total) as advance:
            starts[start] = adjusted(world, camera, advance, init="triangulate")
    usable = {name: result for name, result in starts.items() if result[2] or not adjust}
    if not usable:
        warnings.append("bundle adjustment did not give a usable solution (or had too few tracks to run); "
                        "kept the feed-forward poses")
        usable = {"network": _sparse_model(world_from_cam, camera, size, names, images, depth, all_tracks,
                                           adjust=False, refine_focal=False, refine_extra=False,
                                           advance=lambda n=1: None)}
        adjust = False
    scores = {name: (result[1]["observations_kept"], -result[1]["reprojection_error_px_after"])
              for name, result in usable.items()}
    chosen = max(scores, key=scores.get)
    rec, stats_model, _ = usable[chosen]
    stats.update(stats_model)
    stats["start"] = chosen
    stats["starts"] = {name: {"observations_kept": r[1]["observations_kept"],
                              "reprojection_error_px": r[1]["reprojection_error_px_after"]}
                       for name, r in starts.items()}
    if stats["points3D"] == 0:
        raise GeometryError("no 3D points could be triangulated from the flow tracks",
                            "the video may be too short, too blurry or without texture")
    refined, refined_k, _, _ = colmap.read_model(rec, frames)
    counts = colmap.observation_counts(rec, frames)
    stats["observations_per_frame"] = counts.tolist()
    weak = [] if static else [int(i) for i in np.flatnonzero(counts < MIN_FRAME_OBSERVATIONS)]
    pieces = [list(range(frames))] if static else find_pieces(rec, frames)
    stats["pieces"] = [[indices[i] for i in piece] for piece in pieces]  # source frame numbers
    registered = {i for piece in pieces for i in piece}
    unregistered = [i for i in range(frames) if i not in registered]
    if len(pieces) > 1:
        described = "; ".join(f"sparse/{n}: {len(p)} keyframes, frames {indices[p[0]]}–{indices[p[-1]]}"
                              for n, p in enumerate(pieces[:6])) + ("; …" if len(pieces) > 6 else "")
        warnings.append(f"the video came apart into {len(pieces)} pieces that no verified point joins ({described}); "
                        "each is its own model with its own scale and frame — transforms.json and the trajectories "
                        "hold sparse/0 only. A cut in the video? Otherwise try --stride 1 or a lower --flow-target")
    piece_of = {i: n for n, piece in enumerate(pieces) for i in piece}
    guessed = [(a, b) for a, b in failed if a in piece_of and piece_of[a] == piece_of.get(b) and not adjust]
    if guessed:  # without the adjustment, nothing but the network's chained poses joins them
        named = ", ".join(f"{indices[a]}→{indices[b]}" for a, b in guessed[:5]) + ("…" if len(guessed) > 5 else "")
        warnings.append(f"optical flow failed between keyframes {named} and no verified feature match re-localised "
                        "the next keyframe: the path may be wrong there — a cut in the video? split it there, or "
                        "lower --flow-target")
    if unregistered:
        for i in unregistered:
            pose_source[i] = "not registered (it shares no points with another keyframe)"
        shown = [indices[i] for i in unregistered]
        warnings.append(f"{len(unregistered)} keyframe(s) share no points with any other and are left out of the "
                        f"model: {shown[:8]}{'…' if len(shown) > 8 else ''}")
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
    stats["mode"] = "ba" if adjust else ("none (fallback)" if requested else "none")
    if adjust and refine_focal and "focal_uncertainty" not in stats:  # (a held focal length has its own)
        stats["focal_uncertainty"] = colmap.focal_uncertainty(rec, refine_extra=refine_extra)
    stats["verdict"] = assess(stats, rec, refined, refined_k, feed_forward, size,
                              focal_prior=intrinsics[0, 0] if refine_focal else None, indices=indices, weak=weak,
                              static=static, depth=depth, pieces=pieces)
    if stats["mode"] == "ba":
        if chosen == "global":
            filled = set(stats["global_mapper"].get("filled_from_network", []))
            pose_source = [s if s.startswith("not registered") else
                           ("the network's motion from the nearest keyframe the global mapper placed, then bundle "
                            "adjustment" if i in filled else
                            "global mapper over flow and feature matches, then bundle adjustment")
                           for i, s in enumerate(pose_source)]
        else:
            pose_source = [s if s == "static" or s.startswith("not registered") else
                           f"bundle adjustment (started from: {s})" for s in pose_source]
    model_dir = folder / "model"
    colmap.write_model(rec, model_dir)
    result = Reconstruction(refined, refined_k, model_dir, stats, pose_source, warnings, weak, pieces)
    result.save(folder)
    return result


def find_pieces(rec, frames: int) -> list[list[int]]:
    """The model's keyframes (positions) grouped into the pieces that its points hold together
    (see `tracks.connected_pieces`: keyframes joined by at least MIN_COVISIBLE[1] points),
    largest first; keyframes joined to no other are in none."""
    point, frame = colmap.track_elements(rec)
    return [p for p in connected_pieces(point, frame, frames, MIN_COVISIBLE[1]) if len(p) >= 2] or [list(range(frames))]


def _doubts(result, frames: int) -> list[str]:
    """Why the global mapper's reconstruction may be wrong, so that `auto` also tries the
    network's start: an unusable adjustment or weakly seen keyframes."""
    rec, _, usable = result
    reasons = []
    if not usable:
        reasons.append("the adjustment was not usable")
    if (colmap.observation_counts(rec, frames) < MIN_FRAME_OBSERVATIONS).any():
        reasons.append("some keyframes are weakly constrained")
    return reasons


MAX_RMS_PX = (1.0, 2.0)  # reprojection RMS after outlier removal: above the first weak, the second failed
MAX_OUTLIER_SHARE = (0.15, 0.35)
MIN_COVISIBLE = (20, 5)  # 3D points seen across a cut between keyframes: below the first weak, the second failed
FOV_RANGE_DEG = (8.0, 150.0)  # a horizontal field of view outside it is not a camera's
MAX_FOCAL_CHANGE = 0.3  # bundle adjustment moving an estimated focal length further is doubtful
MAX_FOCAL_STD_PCT = 2.0  # an estimated focal length more uncertain than this (1 sigma, %) is weakly determined
MAX_NETWORK_DISAGREEMENT_DEG = 3.0  # median relative-rotation gap between the network and the result


def _rotation_gap_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Median angle between the consecutive relative rotations of two trajectories."""
    from .evaluation import rotation_angle_deg

    rel_a = np.einsum("nji,njk->nik", a[:-1, :3, :3], a[1:, :3, :3])
    rel_b = np.einsum("nji,njk->nik", b[:-1, :3, :3], b[1:, :3, :3])
    angles = rotation_angle_deg(np.einsum("nji,njk->nik", rel_a, rel_b))
    return float(np.median(angles)) if len(angles) else 0.0


def network_depth_agreement(rec, depth: np.ndarray, size: tuple[int, int]) -> float:
    """How well the network's depth maps agree with the refined points: per keyframe, after one
    scale (the median ratio), the share of its points whose depth the map gives within 25 %;
    the median over keyframes."""
    from .depth import point_scale

    shares = []
    for (xy, z), d in zip(colmap.point_observations(rec, len(depth)), depth):
        if len(z) < 10:
            continue
        hd, wd = d.shape
        col = np.clip((xy[:, 0] * wd / size[0]).astype(int), 0, wd - 1)
        row = np.clip((xy[:, 1] * hd / size[1]).astype(int), 0, hd - 1)
        z_map = d[row, col] * point_scale(d, xy, z, size)
        ok = (z_map > 0) & (z > 0)
        if ok.sum() >= 10:
            shares.append(float((np.abs(z_map[ok] / z[ok] - 1) < 0.25).mean()))
    return float(np.median(shares)) if shares else float("nan")


MIN_DEPTH_AGREEMENT = 0.35  # below it, the network's depth maps do not describe the scene


def assess(stats: dict, rec, world_from_cam: np.ndarray, intrinsics: np.ndarray, feed_forward: np.ndarray,
           size: tuple[int, int], *, focal_prior: float | None, indices: list[int], weak: list[int],
           static: bool, depth: np.ndarray | None = None, pieces: list[list[int]] | None = None) -> dict:
    """The verdict on a reconstruction: "good", "weak" (it warns and names what) or "failed" (the
    run stops with the reason), from the adjustment's convergence, the reprojection error and
    the share of observations removed as outliers, the focal length's plausibility, how well
    each keyframe is seen and joined to the next within its piece, whether the video came apart
    into pieces, and whether the network's own poses agree."""
    checks: list[tuple[str, str]] = []
    frames = len(world_from_cam)
    runs = stats.get("bundle_adjustment") or []
    if stats.get("mode") == "ba" and runs and not runs[-1].get("converged"):
        checks.append(("weak", "the last bundle adjustment pass stopped before converging"))
    adjusted = stats.get("mode") == "ba"  # feed-forward poses (--refine none) are not failed for their error
    rms = stats.get("rms_px", float("nan"))
    if np.isfinite(rms) and rms > MAX_RMS_PX[0]:
        checks.append(("failed" if rms > MAX_RMS_PX[1] and adjusted else "weak",
                       f"reprojection error {rms:.2f} px RMS after outlier removal"))
    before = stats.get("observations_before_outlier_removal")
    if before:
        share = stats.get("outliers_removed", 0) / before
        stats["outlier_share"] = share
        if share > MAX_OUTLIER_SHARE[0]:
            checks.append(("failed" if share > MAX_OUTLIER_SHARE[1] and adjusted else "weak",
                           f"{100 * share:.0f} % of the observations were removed as outliers"))
    fov = float(np.degrees(2 * np.arctan(size[0] / 2 / intrinsics[0, 0])))
    if not FOV_RANGE_DEG[0] <= fov <= FOV_RANGE_DEG[1]:
        checks.append(("failed", f"the focal length gives a {fov:.0f}° field of view: not a plausible camera"))
    elif focal_prior is not None and abs(intrinsics[0, 0] / focal_prior - 1) > MAX_FOCAL_CHANGE:
        checks.append(("weak", f"bundle adjustment moved the focal length {100 * (intrinsics[0, 0] / focal_prior - 1):+.0f} % "
                               "from the sweep's estimate: give --fov or --focal if you know it"))
    spread = (stats.get("focal_uncertainty") or {}).get("focal_std_pct") if focal_prior is not None else None
    if spread is not None and spread > MAX_FOCAL_STD_PCT:
        checks.append(("weak", f"the video's motion determines the focal length only to ±{spread:.1f} % (1 sigma, a "
                               "lower bound; forward motion with little turning hardly constrains it): give --fov or "
                               "--focal if you know it"))
    if weak:
        checks.append(("weak", f"{len(weak)} keyframe(s) seen by fewer than {MIN_FRAME_OBSERVATIONS} tracks: "
                               f"{[indices[i] for i in weak][:8]}"))
    pieces = pieces or [list(range(frames))]
    if len(pieces) > 1:
        checks.append(("weak", f"the video came apart into {len(pieces)} separate models (sparse/0 … "
                               f"sparse/{len(pieces) - 1}); sparse/0 holds {len(pieces[0])} of {frames} keyframes"))
    if not static and frames > 1:
        cuts = [(int(n), piece[k], piece[k + 1]) for piece in pieces
                for k, n in enumerate(colmap.spanning_points(rec, piece))]
        if cuts:
            stats["spanning_points_min"] = min(n for n, _, _ in cuts)
            thin = [c for c in cuts if c[0] < MIN_COVISIBLE[0]]
            if thin:
                fewest, a, b = min(thin)
                checks.append(("failed" if fewest < MIN_COVISIBLE[1] else "weak",
                               f"the video's two sides of {len(thin)} keyframe cut(s) share fewer than "
                               f"{MIN_COVISIBLE[0]} points (fewest: {fewest}, between {indices[a]} and {indices[b]}): "
                               "the parts may not fit together"))
        gap = _rotation_gap_deg(feed_forward, world_from_cam)
        stats["network_rotation_gap_deg"] = gap
        if depth is not None:
            agreement = network_depth_agreement(rec, depth, size)
            stats["network_depth_agreement"] = agreement
            if np.isfinite(agreement) and agreement < MIN_DEPTH_AGREEMENT:
                checks.append(("weak", f"the network's depth agrees with the refined points for only "
                                       f"{100 * agreement:.0f} % of them (within 25 %): its depth maps are unreliable "
                                       "here (a model unsuited to this video, or an untrained checkpoint?)"))
        if gap > MAX_NETWORK_DISAGREEMENT_DEG:
            checks.append(("weak", f"the network's feed-forward poses disagree with the result by {gap:.1f}° a "
                                   "keyframe pair: a model unsuited to this video, or a damaged checkpoint?"))
    overall = "failed" if any(level == "failed" for level, _ in checks) else ("weak" if checks else "good")
    return {"overall": overall, "checks": [{"level": level, "reason": reason} for level, reason in checks],
            "fov_deg": fov, "rms_px": rms}


def merge_tracks(parts: list[Tracks]) -> Tracks:
    """Several sets of tracks as one (ids renumbered)."""
    point, frame, xy, count = [], [], [], 0
    for t in parts:
        point.append(t.point + count)
        frame.append(t.frame)
        xy.append(t.xy)
        count += t.count
    return Tracks(np.concatenate(point), np.concatenate(frame), np.concatenate(xy), count)


def _pinhole(tracks: Tracks, camera) -> tuple[Tracks, np.ndarray]:
    """The tracks with their pixels undistorted (as the camera's pinhole sees them), and that K."""
    k = np.array(camera.calibration_matrix(), np.float64)
    return Tracks(tracks.point, tracks.frame, colmap.pinhole_pixels(camera, tracks.xy), tracks.count), k


CALIBRATION_OBSERVATIONS = 300_000  # feature observations at most in the focal length's own adjustment
MIN_CALIBRATION_POINTS = 100  # feature points the focal length's own adjustment must keep
MAX_CALIBRATION_STD_PCT = 5.0  # and the most uncertainty (1 sigma, % of the focal length) it may leave
DISTORTION_SIGMAS = 3.0  # camera model auto: k1 is kept where it lies this many sigmas from 0, else held at 0


def _feature_calibration(world, camera, size, names, images, depth, feature_tracks, *, refine_extra,
                         select_distortion, advance, init):
    """The cameras (frame, 4, 4) and the camera (focal length, and distortion where refined) of
    an adjustment of the feature tracks alone from the same start, and a report; None (the
    report says why: `rejected`) where they do not determine the focal length: an adjustment
    that is not usable, fewer than MIN_CALIBRATION_POINTS points, or more than
    MAX_CALIBRATION_STD_PCT uncertainty. SIFT keypoints are found in each keyframe afresh, while
    chained flow drifts, and its drift pulls the focal length short. With `select_distortion`
    (camera model auto), a k1 within DISTORTION_SIGMAS of its uncertainty from 0 is not supported
    by the data: it is held at 0 and the focal length adjusted again without it (a free k1 the
    data do not determine trades against the focal length and bends the poses)."""
    def fit(start, cam, extra, how):  # the adjustment and, where it kept enough points, its uncertainty
        rec, stats, usable = _sparse_model(start, cam, size, names, images, depth, feature_tracks, adjust=True,
                                           refine_focal=True, refine_extra=extra, advance=advance, init=how)
        determined = usable and stats["points3D"] >= MIN_CALIBRATION_POINTS
        return rec, stats, usable, colmap.focal_uncertainty(rec, refine_extra=extra) if determined else None

    rec, stats, usable, uncertainty = fit(world, camera, refine_extra, init)
    report: dict = {}
    if select_distortion and refine_extra and uncertainty is not None and uncertainty.get("distortion_std"):
        k1, sigma = stats["camera"]["k1"], uncertainty["distortion_std"][0]
        kept = sigma is not None and abs(k1) >= DISTORTION_SIGMAS * sigma
        report["distortion_test"] = {"k1": k1, "k1_std": sigma, "kept": bool(kept),
                                     "rule": f"k1 kept where |k1| >= {DISTORTION_SIGMAS:g} sigma"}
        if not kept:
            pinhole = colmap.copy_camera(colmap.read_camera(rec))
            params = list(pinhole.params)
            for i in pinhole.extra_params_idxs():
                params[i] = 0.0
            pinhole.params = params
            rec, stats, usable, uncertainty = fit(colmap.read_model(rec, len(names))[0], pinhole, False, "triangulate")
    report.update({"points3D": stats["points3D"], "rms_px": stats["rms_px"], "camera": stats["camera"]})
    if not usable or stats["points3D"] < MIN_CALIBRATION_POINTS:
        report["rejected"] = f"the feature tracks alone gave no usable adjustment ({stats['points3D']} points)"
        return None, report
    report["focal_uncertainty"] = uncertainty
    if uncertainty is None and rec.num_reg_images() <= colmap.MAX_COVARIANCE_IMAGES:
        report["rejected"] = "the feature tracks alone leave the focal length undetermined"
        return None, report
    if uncertainty is not None and uncertainty["focal_std_pct"] > MAX_CALIBRATION_STD_PCT:
        report["rejected"] = (f"the feature tracks alone leave the focal length uncertain by "
                              f"{uncertainty['focal_std_pct']:.1f} %")
        return None, report
    return (colmap.read_model(rec, len(names))[0], colmap.read_camera(rec)), report


def _sparse_model(world_from_cam, camera, size, names, images, depth, all_tracks, *, adjust, refine_focal,
                  refine_extra, advance, init: str = "depth"):
    """The sparse model from the tracks: with `adjust`, points from the network's depth (or, with
    init="triangulate", triangulated from the given cameras) → bundle adjustment → every track
    re-triangulated → adjustment → outliers removed → adjustment. Without: the points from the
    depth, kept where they agree with the cameras. `camera` is a pycolmap camera at the working
    size (distortion handled: our own geometry works on undistorted pixels). Returns the
    pycolmap model, statistics and whether the adjustment was usable."""
    frames = len(names)
    pinhole, k = _pinhole(all_tracks, camera)
    if init == "triangulate":
        points, ok = triangulate(pinhole, world_from_cam, k, max_error_px=4 * OUTLIER_PX)
    else:
        points, ok = initial_points(pinhole, world_from_cam, k, depth, size)
    tracks = all_tracks.keep(ok)
    observations = (tracks.point, tracks.frame, tracks.xy)
    rec = colmap.build_reconstruction(world_from_cam, names, camera, observations, points[ok],
                                      track_colors(tracks, images))
    stats = {
        "tracks": all_tracks.count,
        "observations": int(len(all_tracks.point)),
        "mean_track_length": float(len(all_tracks.point) / max(all_tracks.count, 1)),
        "reprojection_error_px_before": colmap.mean_reprojection_error(rec),
    }
    usable = False
    flags = {"refine_focal": refine_focal, "refine_extra": refine_extra, "loss_scale_px": LOSS_SCALE_PX}
    if adjust and tracks.count >= 10:
        runs = [colmap.bundle_adjust(rec, **flags, max_iterations=BA_PASSES[0], on_iterations=advance)]
        cameras, _, _, _ = colmap.read_model(rec, frames)
        adjusted_camera = colmap.read_camera(rec)
        pinhole, k = _pinhole(all_tracks, adjusted_camera)
        points, ok = triangulate(pinhole, cameras, k)
        if ok.sum() >= 10:
            tracks = all_tracks.keep(ok)
            observations = (tracks.point, tracks.frame, tracks.xy)
            rec = colmap.build_reconstruction(cameras, names, adjusted_camera, observations, points[ok],
                                              track_colors(tracks, images))
            runs.append(colmap.bundle_adjust(rec, **flags, max_iterations=BA_PASSES[1], on_iterations=advance))
        stats["retriangulated"] = int(ok.sum())
        stats["rms_px_before_outlier_removal"] = colmap.reprojection_rms(rec)
        stats["observations_before_outlier_removal"] = int(colmap.observation_counts(rec, frames).sum())
        stats["outliers_removed"] = colmap.remove_outliers(rec, OUTLIER_PX)
        runs.append(colmap.bundle_adjust(rec, **flags, max_iterations=BA_PASSES[2], on_iterations=advance))
        stats["outliers_removed"] += colmap.remove_outliers(rec, OUTLIER_PX)  # what the last pass broke
        stats["bundle_adjustment"] = runs
        usable = all(r["usable"] for r in runs)
    else:
        stats["outliers_removed"] = colmap.remove_outliers(rec, 4 * OUTLIER_PX)
    stats["reprojection_error_px_after"] = colmap.mean_reprojection_error(rec)
    stats["rms_px"] = colmap.reprojection_rms(rec)
    stats["points3D"] = int(rec.num_points3D())
    stats["observations_kept"] = int(colmap.observation_counts(rec, frames).sum())
    stats["camera"] = colmap.camera_record(rec.cameras[1])
    return rec, stats, usable
