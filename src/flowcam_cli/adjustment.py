"""The sparse model from point tracks: the reconstruction's adjustments (pycolmap's bundle
adjustment through `colmap`), the camera they start from and what they refine (`choose_camera`),
the triangulation they rest on, and the bounds that keep them within memory.

One adjustment (`sparse_model`) starts each track's 3D point from the network's depth (or
triangulates it from the given cameras), adjusts cameras and points, re-triangulates every track
from the adjusted cameras (so that the result hinges little on the network's depth), adjusts
again, drops the observations that still reproject badly and runs a last pass. With unknown
intrinsics the camera may come from an adjustment of the feature tracks alone
(`feature_calibration`). The options (`reconstruction.ReconstructionOptions`) give the loss's
scale, the outlier bound and the calibration's minimum of points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import colmap, video
from .arrays import DiskArray
from .tracks import Tracks, track_colors

OUTLIER_PX = 4.0  # observations reprojecting worse than this after the first pass are dropped (an option's default)
LOSS_SCALE_PX = 0.5  # the Cauchy loss: a residual of this many px counts half as much as a small one (an option's default)
MAX_TRACK_OBSERVATIONS = 16  # longer tracks are thinned evenly for the adjustment (see thin_tracks)
BA_PASSES = (100, 50, 50)  # the most iterations of each adjustment pass
BA_ITERATIONS = sum(BA_PASSES)


def choose_camera(camera_model: str, size: tuple[int, int], intrinsics: np.ndarray, *, intrinsics_known: bool,
                  distortion: tuple[float, ...] | None) -> tuple[object, bool, bool]:
    """The starting camera and what the adjustment refines (focal, distortion). Known intrinsics
    are held (PINHOLE, or OPENCV with the given distortion); unknown ones are refined: `auto` and
    `simple_radial` a single focal length (square pixels) and k1, `pinhole` a single focal
    length, `opencv` fx, fy and k1, k2, p1, p2."""
    if camera_model != "auto" and camera_model not in colmap.CAMERA_MODELS:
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


SQUARE_PIXELS = 0.005  # fx and fy within this share of each other: one focal length (RADIAL) stands for both


def square_pixels(intrinsics: np.ndarray) -> bool:
    """Whether the intrinsics' (3, 3) two focal lengths agree within SQUARE_PIXELS, so that a camera
    with one focal length moves neither by more than half that."""
    fx, fy = float(intrinsics[0, 0]), float(intrinsics[1, 1])
    return abs(fx - fy) <= SQUARE_PIXELS * max(fx, fy)


@dataclass(frozen=True)
class Views:
    """What every adjustment of one video shares: the keyframes' image names and images, and the
    network's depth maps, at the working size (width, height)."""

    names: list[str]
    images: DiskArray
    depth: np.ndarray  # (frame, hd, wd) z-depth
    size: tuple[int, int]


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


def merge_tracks(parts: list[Tracks]) -> Tracks:
    """Several sets of tracks as one (ids renumbered)."""
    point, frame, xy, count = [], [], [], 0
    for t in parts:
        point.append(t.point + count)
        frame.append(t.frame)
        xy.append(t.xy)
        count += t.count
    return Tracks(np.concatenate(point), np.concatenate(frame), np.concatenate(xy), count)


def pinhole_tracks(tracks: Tracks, camera) -> tuple[Tracks, np.ndarray]:
    """The tracks with their pixels undistorted (as the camera's pinhole sees them), and that K."""
    k = np.array(camera.calibration_matrix(), np.float64)
    return Tracks(tracks.point, tracks.frame, colmap.pinhole_pixels(camera, tracks.xy), tracks.count), k


CALIBRATION_OBSERVATIONS = 300_000  # feature observations at most in the focal length's own adjustment
MIN_CALIBRATION_POINTS = 100  # feature points the focal length's own adjustment must keep (an option's default)
MAX_CALIBRATION_STD_PCT = 5.0  # and the most uncertainty (1 sigma, % of the focal length) it may leave
DISTORTION_SIGMAS = 3.0  # camera model auto: k1 is kept where it lies this many sigmas from 0, else held at 0
START_SIGMAS = 3.0  # a focal length one pass moves farther than this many sigmas from an adjusted start: three passes


def feature_calibration(world, camera, views: Views, feature_tracks: Tracks, options, *, refine_extra: bool,
                        select_distortion: bool, advance, init: str, adjusted: bool = False):
    """The cameras (frame, 4, 4) and the camera (focal length, and distortion where refined) of
    an adjustment of the feature tracks alone from the same start, and a report; None (the
    report says why: `rejected`) where they do not determine the focal length: an adjustment
    that is not usable, fewer than MIN_CALIBRATION_POINTS points, or more than
    MAX_CALIBRATION_STD_PCT uncertainty. SIFT keypoints are found in each keyframe afresh, while
    chained flow drifts, and its drift pulls the focal length short. With `select_distortion`
    (camera model auto), a k1 within DISTORTION_SIGMAS of its uncertainty from 0 is not supported
    by the data: it is held at 0 and the focal length adjusted again without it (a free k1 the
    data do not determine trades against the focal length and bends the poses). From a start
    already adjusted with its focal length free (`adjusted`: a mapper's answer), and for that
    second fit, one adjustment pass (`sparse_model`'s `single_pass`): the two passes after it
    move the focal length by a small share of its uncertainty (benchmarks/README.md, "One pass
    for the focal length from an adjusted start"). Where that pass moves the focal length
    farther than START_SIGMAS of its uncertainty, the start was not at the optimum (a mapper's
    camera far off): the fit runs again with all three passes from where the pass ended."""
    def fit(start, cam, extra, how, single, counted=True):
        """The adjustment and, where it kept enough points, its uncertainty (`counted`: in the progress)."""
        rec, stats, usable = sparse_model(start, cam, views, feature_tracks, options, adjust=True,
                                          refine_focal=True, refine_extra=extra, init=how, single_pass=single,
                                          advance=advance if counted else lambda n=1: None)
        determined = usable and stats["points3D"] >= options.min_calibration_points
        return rec, stats, usable, colmap.focal_uncertainty(rec, refine_extra=extra) if determined else None

    rec, stats, usable, uncertainty = fit(world, camera, refine_extra, init, adjusted)
    report: dict = {"passes": 1 if adjusted else 3}
    if adjusted and uncertainty is not None:
        def focal(cam):
            return max(float(cam.params[i]) for i in cam.focal_length_idxs())

        ended = colmap.read_camera(rec)
        moved = abs(focal(ended) - focal(camera))
        if moved > START_SIGMAS * uncertainty["focal_std_px"]:
            # the start was not at the optimum: three passes from there (beyond the bar's total, which waits)
            report.update(passes=3, one_pass_moved_focal_px=moved)
            rec, stats, usable, uncertainty = fit(colmap.read_model(rec, len(views.names))[0], ended, refine_extra,
                                                  "triangulate", False, counted=False)
    refit = False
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
            rec, stats, usable, uncertainty = fit(colmap.read_model(rec, len(views.names))[0], pinhole, False,
                                                  "triangulate", True)
            refit = True
    if select_distortion and refine_extra and not refit:
        advance(BA_ITERATIONS)  # the refit's share of the progress (`PreparedTracks.ba_iterations`)
    report.update({"points3D": stats["points3D"], "rms_px": stats["rms_px"], "camera": stats["camera"]})
    if not usable or stats["points3D"] < options.min_calibration_points:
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
    return (colmap.read_model(rec, len(views.names))[0], colmap.read_camera(rec)), report


def distortion_beside(world, camera, views: Views, feature_tracks: Tracks, options, *, advance, init: str):
    """Known intrinsics without a distortion: the cameras (frame, 4, 4) and the camera (RADIAL:
    the given intrinsics held, k1 and k2) of an adjustment of the feature tracks alone from the
    same start where they support a distortion, and a report; None where they do not (the report
    says why: `rejected`), and the given pinhole stands. Supported: (k1, k2) lie farther from 0
    than DISTORTION_SIGMAS standard deviations would put one coefficient, by their covariance
    (chi-square with 2 degrees of freedom at the same probability), and they move some pixel of
    the image by at least the adjustments' loss scale: the covariance is a lower bound, and over
    hundreds of keyframes it calls a distortion of a tenth of a pixel certain. One adjustment pass: from
    the start's cameras it moves k1 and k2 by a small share of their uncertainty from where the
    full three passes end, at less cost where it finds nothing. k2 beside k1 because real
    lenses need it (k1 alone cannot follow one whose two terms nearly cancel at the corners); the
    feature tracks, because chained flow drifts and its drift would read as distortion."""
    radial = colmap.make_camera("radial", views.size, np.array(camera.calibration_matrix(), np.float64))
    rec, stats, usable = sparse_model(world, radial, views, feature_tracks, options, adjust=True, refine_focal=False,
                                      refine_extra=True, advance=advance, init=init, single_pass=True)
    report: dict = {"points3D": stats["points3D"], "rms_px": stats["rms_px"], "camera": stats["camera"]}
    uncertainty = (colmap.focal_uncertainty(rec, refine_extra=True, refine_focal=False)
                   if usable and stats["points3D"] >= options.min_calibration_points else None)
    if uncertainty is None or None in uncertainty["distortion_std"]:
        report["rejected"] = "the feature tracks alone gave no distortion to test (no usable adjustment or covariance)"
        return None, report
    coefficients = np.array([stats["camera"]["k1"], stats["camera"]["k2"]])
    try:
        distance2 = float(coefficients @ np.linalg.solve(np.array(uncertainty["distortion_cov"]), coefficients))
    except np.linalg.LinAlgError:
        distance2 = 0.0
    bound = -2 * math.log(math.erfc(DISTORTION_SIGMAS / math.sqrt(2)))  # chi-square, 2 dof, at 3 sigma's probability
    k = np.array(radial.calibration_matrix(), np.float64)
    corner = np.hypot(max(k[0, 2], views.size[0] - k[0, 2]) / k[0, 0], max(k[1, 2], views.size[1] - k[1, 2]) / k[1, 1])
    r = np.linspace(0.0, corner, 200)  # how far the lens moves a pixel at each radius out to the corner
    through_lens = colmap.image_from_normalized(colmap.read_camera(rec))(r, np.zeros_like(r))[0]
    moved_px = float(np.abs(through_lens - (k[0, 0] * r + k[0, 2])).max())
    kept = distance2 >= bound and moved_px >= options.loss_scale_px
    report["distortion_test"] = {"k1": float(coefficients[0]), "k2": float(coefficients[1]),
                                 "k1_std": uncertainty["distortion_std"][0], "k2_std": uncertainty["distortion_std"][1],
                                 "mahalanobis2": distance2, "moves_px": moved_px, "kept": bool(kept),
                                 "rule": f"k1, k2 kept where their squared Mahalanobis distance from 0 >= {bound:.2f} "
                                         f"(chi-square, 2 dof, at {DISTORTION_SIGMAS:g} sigma's probability) and they "
                                         f"move some pixel by at least the loss scale, {options.loss_scale_px:g} px"}
    if not kept:
        report["rejected"] = "the feature tracks do not support a distortion beside the given intrinsics"
        return None, report
    return (colmap.read_model(rec, len(views.names))[0], colmap.read_camera(rec)), report


def sparse_model(world_from_cam: np.ndarray, camera, views: Views, all_tracks: Tracks, options, *, adjust: bool,
                 refine_focal: bool, refine_extra: bool, advance, init: str = "depth", single_pass: bool = False):
    """The sparse model from the tracks: with `adjust`, points from the network's depth (or, with
    init="triangulate", triangulated from the given cameras) → bundle adjustment → every track
    re-triangulated → adjustment → outliers removed → adjustment (with `single_pass`, the first
    adjustment, then the outliers removed: for a test from a good start). Without: the points from the
    depth, kept where they agree with the cameras. `camera` is a pycolmap camera at the working
    size (distortion handled: our own geometry works on undistorted pixels). Returns the
    pycolmap model, statistics and whether the adjustment was usable. `options` (the
    reconstruction's) give the loss's scale and the outlier bound."""
    names, images, outlier_px = views.names, views.images, options.outlier_px
    frames = len(names)
    pinhole, k = pinhole_tracks(all_tracks, camera)
    if init == "triangulate":
        points, ok = triangulate(pinhole, world_from_cam, k, max_error_px=4 * outlier_px)
    else:
        points, ok = initial_points(pinhole, world_from_cam, k, views.depth, views.size)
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
    flags = {"refine_focal": refine_focal, "refine_extra": refine_extra, "loss_scale_px": options.loss_scale_px}
    if adjust and tracks.count >= 10:
        runs = [colmap.bundle_adjust(rec, **flags, max_iterations=BA_PASSES[0], on_iterations=advance)]
        if single_pass:
            advance(BA_PASSES[1] + BA_PASSES[2])  # the passes not run: every call's share of the progress is whole
            stats["outliers_removed"] = colmap.remove_outliers(rec, outlier_px)
            stats["bundle_adjustment"], usable = runs, runs[0]["usable"]
            return _finish(rec, stats, frames), stats, usable
        cameras, _, _, _ = colmap.read_model(rec, frames)
        adjusted_camera = colmap.read_camera(rec)
        pinhole, k = pinhole_tracks(all_tracks, adjusted_camera)
        points, ok = triangulate(pinhole, cameras, k, max_error_px=outlier_px)
        if ok.sum() >= 10:
            tracks = all_tracks.keep(ok)
            observations = (tracks.point, tracks.frame, tracks.xy)
            rec = colmap.build_reconstruction(cameras, names, adjusted_camera, observations, points[ok],
                                              track_colors(tracks, images))
            runs.append(colmap.bundle_adjust(rec, **flags, max_iterations=BA_PASSES[1], on_iterations=advance))
        else:
            advance(BA_PASSES[1])
        stats["retriangulated"] = int(ok.sum())
        stats["rms_px_before_outlier_removal"] = colmap.reprojection_rms(rec)
        stats["observations_before_outlier_removal"] = int(colmap.observation_counts(rec, frames).sum())
        stats["outliers_removed"] = colmap.remove_outliers(rec, outlier_px)
        runs.append(colmap.bundle_adjust(rec, **flags, max_iterations=BA_PASSES[2], on_iterations=advance))
        stats["outliers_removed"] += colmap.remove_outliers(rec, outlier_px)  # what the last pass broke
        stats["bundle_adjustment"] = runs
        usable = all(r["usable"] for r in runs)
    else:
        stats["outliers_removed"] = colmap.remove_outliers(rec, 4 * outlier_px)
    return _finish(rec, stats, frames), stats, usable


def quick_fit(world_from_cam: np.ndarray, camera, names: list[str], tracks: Tracks, options, iterations: int):
    """The cameras after one short adjustment (at most `iterations`) of `tracks` triangulated from
    `world_from_cam`, `camera` held, and whether it was usable: a cheap look at how well some
    observations fit (no outliers removed, no colours)."""
    pinhole, k = pinhole_tracks(tracks, camera)
    points, ok = triangulate(pinhole, world_from_cam, k, max_error_px=4 * options.outlier_px)
    kept = tracks.keep(ok)
    if kept.count < 10:
        return world_from_cam, False
    rec = colmap.build_reconstruction(world_from_cam, names, camera, (kept.point, kept.frame, kept.xy), points[ok],
                                      np.zeros((kept.count, 3), np.uint8))
    run = colmap.bundle_adjust(rec, refine_focal=False, loss_scale_px=options.loss_scale_px, max_iterations=iterations)
    return colmap.read_model(rec, len(names))[0], run["usable"]


def _finish(rec, stats: dict, frames: int):
    """`rec`, with `sparse_model`'s closing figures added to `stats`."""
    stats["reprojection_error_px_after"] = colmap.mean_reprojection_error(rec)
    stats["rms_px"] = colmap.reprojection_rms(rec)
    stats["points3D"] = int(rec.num_points3D())
    stats["observations_kept"] = int(colmap.observation_counts(rec, frames).sum())
    stats["camera"] = colmap.camera_record(rec.cameras[1])
    return rec


def as_it_is(world_from_cam: np.ndarray, camera, views: Views, all_tracks: Tracks, options):
    """A start kept as it is (COLMAP's own answer: its cameras and camera held): the tracks
    triangulated from it, observations beyond the outlier bound dropped. Returns what
    `sparse_model` does, usable."""
    rec, stats, _ = sparse_model(world_from_cam, camera, views, all_tracks, options, adjust=False, refine_focal=False,
                                 refine_extra=False, advance=lambda n=1: None, init="triangulate")
    stats["outliers_removed"] += colmap.remove_outliers(rec, options.outlier_px)
    stats.update(reprojection_error_px_after=colmap.mean_reprojection_error(rec), rms_px=colmap.reprojection_rms(rec),
                 points3D=int(rec.num_points3D()),
                 observations_kept=int(colmap.observation_counts(rec, len(views.names)).sum()))
    return rec, stats, True
