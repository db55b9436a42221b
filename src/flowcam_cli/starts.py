"""Where the reconstruction's bundle adjustment starts: the keyframes placed by COLMAP's global
mapper (on windows of keyframes for long videos, chained by the keyframes they share), the
network's chained poses re-localised across broken flow (`bridge`), or, for measuring what the
network's start is worth, network-free odometry. Each returns cameras (frame, 4, 4), NaN where
it placed none, and a report; `reconstruction.reconstruct` adjusts them and chooses.
"""

from __future__ import annotations

import math
import shutil

import numpy as np

from . import colmap
from .adjustment import bounded, lift, pinhole_tracks
from .errors import GeometryError
from .flow import pose_from_matches
from .tracks import Tracks


def bridge(world_from_cam: np.ndarray, intrinsics: np.ndarray, depth: np.ndarray, size: tuple[int, int],
           broken: list[int], features) -> tuple[np.ndarray, list[dict], list[int]]:
    """Re-localise after each broken keyframe pair (i, i + 1), where flow failed: among the
    verified feature matches between a keyframe a <= i (any earlier one, not only the neighbour)
    and b > i, lifted with keyframe a's depth, the PnP pose of b with the most inliers places the
    whole piece after the break (which moves rigidly with it). Returns the cameras, a report per
    break and the keyframes placed."""
    world = world_from_cam.copy()
    report, placed = [], []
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
                best = (a, b, b_from_a, inliers)
        if best is None:
            continue
        a, b, b_from_a, inliers = best
        moved = world[a] @ np.linalg.inv(b_from_a)  # where b belongs
        world[i + 1 :] = (moved @ np.linalg.inv(world[b]))[None] @ world[i + 1 :]
        entry.update(bridged=True, via=[a, b], pnp_inliers=int(len(inliers)))
        placed.extend(range(i + 1, b + 1))
    return world, report, placed



MAX_GLOBAL_KEYFRAMES = 800  # longer videos run the global mapper on windows (its memory is not bounded); an option's default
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


def constant_velocity_start(tracks: Tracks, camera, frames: int) -> np.ndarray:
    """A network-free start: no rotation, one step forward (along z) per keyframe."""
    world = np.repeat(np.eye(4)[None], frames, 0)
    world[:, 2, 3] = np.arange(frames) * 0.1
    return world


def essential_start(tracks: Tracks, camera, frames: int) -> np.ndarray:
    """A network-free start: visual odometry from the essential matrix of each consecutive pair's
    flow tracks (a unit step per pair; a pair without a solution repeats the previous motion)."""
    import cv2

    pinhole, k = pinhole_tracks(tracks, camera)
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


def global_models(names, camera, tracks, features, *, intrinsics_known, folder):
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


def features_start(names, camera, features, *, intrinsics_known, folder):
    """COLMAP's own answer on our keyframes: its global mapper over the verified feature matches
    alone, run as COLMAP runs it (all tracks, retriangulation). Returns the cameras (NaN where it
    placed none; each model in a frame of its own), its camera and a report; None for the
    cameras where it placed none."""
    models, mapped, report = colmap.global_mapping(
        names, camera, [k.astype(np.float64) for k in features.keypoints], list(features.pairs), list(features.matches),
        intrinsics_known=intrinsics_known, work=folder / "features", as_colmap=True)
    shutil.rmtree(folder / "features", ignore_errors=True)
    if not models:
        return None, None, report
    world = np.full((len(names), 4, 4), np.nan)
    for model in models:
        for frame, matrix in model.items():
            world[frame] = matrix
    return world, (camera if intrinsics_known else mapped), report


def global_start(names, camera, tracks, features, *, intrinsics_known, folder):
    """The keyframes placed by the global mapper (all its models, each in its own frame; NaN
    where none placed one), the camera and a report; None for the poses where it placed none."""
    models, mapped, report = global_models(names, camera, tracks, features, intrinsics_known=intrinsics_known,
                                            folder=folder)
    if not models:
        return None, None, report
    world = np.full((len(names), 4, 4), np.nan)
    for model in models:  # each in a frame of its own: the adjustment keeps unjoined pieces apart
        for frame, matrix in model.items():
            world[frame] = matrix
    return world, mapped, report


GLOBAL_WINDOW = 400  # keyframes per global-mapper window on long videos (an option's default)
GLOBAL_WINDOW_OVERLAP = 100  # keyframes shared by consecutive windows (an option's default)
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


def windowed_global_start(names, camera, tracks, features, network, *, intrinsics_known, folder,
                          max_observations, reporter, size: int | None = None, overlap: int | None = None):
    """The global mapper on overlapping windows of keyframes (each bounded), chained by the
    keyframes they share (see `chain_models`); keyframes no window placed start from the
    network's motion (`fill_from_network`). `size` and `overlap`: the windows' (see `windows`).
    Returns the cameras, the camera and a report."""
    frames = len(names)
    spans = windows(frames, size, overlap)
    models, cameras, reports = [], [], []
    with reporter.stage("global mapper (windows)", total=len(spans)) as advance:
        for start, end in spans:
            local_tracks, local_features = _window_input(tracks, features, start, end)
            found, mapped, report = global_models(names[start:end], camera, bounded(local_tracks, max_observations)[0],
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
