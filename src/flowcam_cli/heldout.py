"""An accuracy signal no adjustment optimises: feature tracks held out of every adjustment and of
the global mapper, triangulated and reprojected under a candidate's cameras.

A fixed share of the feature tracks seen by at least MIN_VIEWS keyframes (chosen by a hash of
the track, so the same ones every run) is set aside before anything is solved: their matches
leave the verified pairs the mappers read, their observations leave the tracks the adjustments
read. A candidate's cameras are scored by triangulating each held-out track from them and
reprojecting it into every keyframe that saw it: cameras that are wrong relative to each other
(a wrong rotation, a baseline of the wrong length: scale drift) cannot place one point where
three or more views saw it, while a solution that merely fits its own observations gains
nothing. The score is the share of held-out observations within INLIER_PX (over all of them: a
keyframe a candidate did not place counts against it), with the median error beside it.

The score is noisy where candidates differ little: two of them that both fit the scene differ on
a fraction of a percent of the observations, and which one wins such a difference is chance
(issue 29: it picked the worse of two starts by 0.2 % on 7scenes, by 0.1 % on a synthetic shake
4.6x apart). So `choose` compares two candidates by the paired difference of their shares, with
a standard error that counts each held-out track as one unit (its observations share one
triangulated point, so they are not independent), calls one worse only beyond SIGNIFICANT_Z
standard errors, and takes the first candidate, in the caller's order of preference, that the
best one does not beat so.
"""

from __future__ import annotations

import numpy as np

from .tracks import Tracks

HELD_OUT_SHARE = 0.2  # of the feature tracks seen by at least MIN_VIEWS keyframes
MIN_VIEWS = 3  # a track of two views says nothing a pair's epipolar geometry does not
INLIER_PX = 2.0  # a held-out observation within this reprojection error agrees with the cameras
SIGNIFICANT_Z = 2.0  # a candidate is worse than another only beyond this many standard errors of their difference


def _chosen(count: int, share: float) -> np.ndarray:
    """Which of `count` tracks are held out: a fixed hash of the track's index."""
    ids = np.arange(count, dtype=np.uint64)
    hashed = (ids * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)
    return (hashed % np.uint64(1000)) < np.uint64(round(1000 * share))


def empty() -> Tracks:
    return Tracks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), 0)


def split(features, share: float = HELD_OUT_SHARE):
    """The feature matches without the held-out tracks (a `matching.FeatureMatches`: pairs, their
    remaining matches and the tracks built again from them) and the held-out tracks (`Tracks`)."""
    from .matching import FeatureMatches, feature_tracks, track_nodes

    tracks, nodes = track_nodes(features.keypoints, features.pairs, features.matches)
    if share <= 0 or not tracks.count:
        return features, empty()
    out = _chosen(tracks.count, share) & (tracks.lengths() >= MIN_VIEWS)
    held = tracks.keep(out)
    held_nodes = np.zeros(sum(len(k) for k in features.keypoints), bool)
    held_nodes[nodes[out[tracks.point]]] = True
    offsets = np.concatenate([[0], np.cumsum([len(k) for k in features.keypoints])])
    kept = [m[~(held_nodes[offsets[a] + m[:, 0]] | held_nodes[offsets[b] + m[:, 1]])]
            for (a, b), m in zip(features.pairs, features.matches)]
    stats = {**features.stats, "held_out_tracks": held.count, "held_out_observations": int(len(held.point))}
    return FeatureMatches(features.keypoints, features.pairs, kept, feature_tracks(features.keypoints, features.pairs,
                                                                                  kept), stats), held


def reprojection_px(world_from_cam: np.ndarray, intrinsics: np.ndarray, held: Tracks) -> np.ndarray:
    """Per held-out observation (pinhole pixels), its reprojection error (pixels) after the track
    is triangulated from the cameras (frame, 4, 4); inf where a camera is missing (NaN), the
    track cannot be triangulated, or the point lies behind the camera."""
    from .adjustment import triangulate

    out = np.full(len(held.point), np.inf)
    placed = np.isfinite(world_from_cam).all((1, 2))
    usable = placed[held.frame]
    if not usable.any():
        return out
    visible = Tracks(held.point[usable], held.frame[usable], held.xy[usable], held.count)
    enough = np.bincount(visible.point, minlength=held.count) >= 2
    world = np.where(placed[:, None, None], world_from_cam, np.eye(4))
    points, _ = triangulate(visible, world, intrinsics, max_error_px=np.inf, min_angle_deg=0.0)
    cam_from_world = np.linalg.inv(world)
    local = np.einsum("nij,nj->ni", cam_from_world[held.frame, :3],
                      np.concatenate([points[held.point], np.ones((len(held.point), 1))], 1))
    front = local[:, 2] > 1e-9
    projected = (local @ intrinsics.T)[:, :2] / np.where(front, local[:, 2], 1.0)[:, None]
    error = np.linalg.norm(projected - held.xy, axis=1)
    ok = usable & enough[held.point] & front & np.isfinite(error)
    out[ok] = error[ok]
    return out


def errors(world_from_cam: np.ndarray, camera, held: Tracks) -> np.ndarray:
    """`reprojection_px` of the held-out observations, undistorted by `camera` (the pycolmap
    camera the cameras were adjusted with)."""
    from . import colmap

    pinhole = Tracks(held.point, held.frame, colmap.pinhole_pixels(camera, held.xy), held.count)
    return reprojection_px(world_from_cam, np.array(camera.calibration_matrix(), np.float64), pinhole)


def score(world_from_cam: np.ndarray, camera, held: Tracks, error: np.ndarray | None = None) -> dict | None:
    """A candidate's score on the held-out tracks (`camera`: the pycolmap camera its cameras were
    adjusted with; `error`: its `errors`, where already computed): the share within INLIER_PX
    over all held-out observations, the median error of those it could score, and how many it
    scored. None without held-out tracks."""
    if not len(held.point):
        return None
    error = errors(world_from_cam, camera, held) if error is None else error
    scored = np.isfinite(error)
    return {"tracks": int(held.count), "observations": int(len(held.point)), "scored": int(scored.sum()),
            "within_px_share": float((error <= INLIER_PX).mean()),
            "median_px": float(np.median(error[scored])) if scored.any() else float("inf"), "within_px": INLIER_PX}


def scores(candidates: dict[str, tuple[np.ndarray, object]], held: Tracks) -> tuple[dict, dict | None]:
    """Every candidate's (name: (cameras, pycolmap camera)) `score` and `errors` on the `held`
    tracks (None, None without any)."""
    if not len(held.point):
        return {name: None for name in candidates}, None
    error = {name: errors(world, camera, held) for name, (world, camera) in candidates.items()}
    return {name: score(candidates[name][0], None, held, error[name]) for name in candidates}, error


def better(a: dict | None, b: dict | None) -> bool:
    """Whether score `a` is better than `b`: more held-out observations within the bound (to
    within one in a thousand), then the smaller median error."""
    if a is None or b is None:
        return a is not None
    if abs(a["within_px_share"] - b["within_px_share"]) > 1e-3:
        return a["within_px_share"] > b["within_px_share"]
    return a["median_px"] < b["median_px"]


def paired_z(error: np.ndarray, than: np.ndarray, held: Tracks) -> float:
    """How many standard errors the share within INLIER_PX of one candidate's `errors` lies above
    another's (`than`), observation by observation, each held-out track one unit of the
    standard error (negative: below); 0 where they agree on every observation."""
    diff = (error <= INLIER_PX).astype(np.float64) - (than <= INLIER_PX)
    if not len(diff) or not diff.any():
        return 0.0
    mean = diff.mean()
    per_track = np.bincount(held.point, weights=diff, minlength=held.count)
    count = np.bincount(held.point, minlength=held.count)
    se = np.sqrt(((per_track - count * mean) ** 2).sum()) / len(diff)
    return float(np.sign(mean) * np.inf) if se == 0 else float(mean / se)


def choose(candidates: dict[str, tuple[dict, dict | None]], rule: str,
           error_by_name: dict[str, np.ndarray] | None = None, held: Tracks | None = None) -> tuple[str, dict]:
    """The chosen start among usable `candidates` (name: (its adjustment's figures, its held-out
    score), in the order of preference) by `rule` and the record of the choice. "held_out": the
    best score (see `better`), or with each candidate's `errors` on the `held` tracks
    (`error_by_name`), the first candidate whose share is not below the best one's by SIGNIFICANT_Z standard errors
    (`paired_z`); "observations": the most observations kept within the outlier bound, then the
    lower mean error. Without held-out scores (nothing held out, or no track of MIN_VIEWS views)
    "held_out" takes the first candidate, in the order of preference ("preference" in the record):
    how many observations survive the outlier bound says nothing about accuracy (issue 29)."""
    best = None
    for name, (_, score_) in candidates.items():
        if best is None or better(score_, candidates[best][1]):
            best = name
    by_observations = max(candidates, key=lambda n: (candidates[n][0]["observations_kept"],
                                                      -candidates[n][0]["reprojection_error_px_after"]))
    if rule == "held_out" and candidates[best][1] is None:
        first = next(iter(candidates))
        return first, {"rule": "preference", "by_held_out": None, "by_observations": by_observations}
    record = {"rule": rule, "by_held_out": best, "by_observations": by_observations}
    if rule == "held_out" and error_by_name is not None and held is not None:
        record["best_score"] = best
        record["z_against_best"] = {name: paired_z(error_by_name[name], error_by_name[best], held) for name in candidates}
        record["by_held_out"] = next(name for name in candidates if record["z_against_best"][name] > -SIGNIFICANT_Z)
    return record["by_held_out"] if rule == "held_out" else by_observations, record
