"""COLMAP models through pycolmap (this module is pycolmap's one home in the project, hence
longer than most: every call into pycolmap, and its conventions, stay here).

COLMAP stores each image's ``cam_from_world`` (world-to-camera, OpenCV axes); this module hands
out our canonical ``world_from_cam``. Image ids are not frame order: images are keyed by their
source frame number, the last run of digits in the file stem (``frame_000123.png`` -> 123).
"""

from __future__ import annotations

import os
import re
import signal
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def _import_pycolmap():
    """pycolmap installs glog's failure handler for SIGTERM (a native stack dump instead of a clean
    stop): keep the handlers Python had for the signals we handle. OpenCV is loaded first: with
    pycolmap's native library loaded before it, OpenCV's PNG writer corrupts the heap (glibc
    aborts within a few hundred encodes; pycolmap 4.2, opencv-python-headless 5.1), and every
    depth map is written as a PNG."""
    import cv2  # noqa: F401  (before pycolmap: see above)

    saved = {}
    for name in ("SIGTERM", "SIGHUP", "SIGINT"):
        number = getattr(signal, name, None)
        if number is not None:
            saved[number] = signal.getsignal(number)
    import pycolmap as module

    for number, handler in saved.items():
        try:
            signal.signal(number, handler if handler is not None else signal.SIG_DFL)
        except (ValueError, OSError):  # not the main thread: nothing to restore from here
            pass
    return module


pycolmap = _import_pycolmap()

from flowcam_cli.errors import InputError  # noqa: E402
from flowcam_cli.runtime import available_cores, configured_threads  # noqa: E402

ITERATION_CHUNK = 10  # bundle adjustment runs in chunks of this many iterations, for progress
STALLED_REDUCTION = 1e-4  # a chunk that lowers the cost by less than this share of it ends the pass: stalled


def _ceres_threads() -> int:
    """Ceres' threads: --threads (`runtime.configure_threads`), else -1 (all cores)."""
    return configured_threads() or -1


def frame_index_from_name(name: str) -> int:
    """Source frame number of an image: the last run of digits in its file stem."""
    runs = re.findall(r"\d+", Path(name).stem)
    if not runs:
        raise InputError(f"image name {name!r} carries no frame number",
                         hint="name images by their source frame number, e.g. frame_000123.png")
    return int(runs[-1])


def count_images(model_dir: str | Path) -> int:
    """Images in a COLMAP model folder, registered or not."""
    try:
        return pycolmap.Reconstruction(str(model_dir)).num_images()
    except (ValueError, RuntimeError) as err:
        raise InputError(f"cannot read a COLMAP model from {model_dir}: {err}") from err


def read_world_from_cam(model_dir: str | Path, numbers: dict[str, int] | None = None) -> dict[int, np.ndarray]:
    """Registered images of a COLMAP model folder -> {frame number: world_from_cam (4, 4)}; the
    number from `numbers` (image name → frame number) where given, else from the name."""
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError) as err:
        raise InputError(f"cannot read a COLMAP model from {model_dir}: {err}",
                         hint="expected cameras, images (and points3D) as .bin or .txt") from err
    world_from_cam: dict[int, np.ndarray] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        frame = numbers[image.name] if numbers and image.name in numbers else frame_index_from_name(image.name)
        if frame in world_from_cam:
            raise InputError(f"two images in {model_dir} carry frame number {frame}",
                             hint="image names must be unique by their last number")
        matrix = np.eye(4)
        matrix[:3] = image.cam_from_world().inverse().matrix()
        world_from_cam[frame] = matrix
    return world_from_cam


# --------------------------------------------------------------------------------------------
# Writing and bundle adjustment


CAMERA_MODELS = ("pinhole", "simple_radial", "opencv")


def make_camera(model: str, size: tuple[int, int], intrinsics: np.ndarray,
                distortion: tuple[float, ...] | None = None) -> pycolmap.Camera:
    """A COLMAP camera for images of `size` (width, height): "pinhole" (PINHOLE, fx and fy),
    "simple_pinhole" (one focal: square pixels), "simple_radial" (one focal, k1), "radial" (one
    focal, k1, k2), "opencv" (fx, fy, k1, k2, p1, p2). `intrinsics` (3, 3) in pixels of that
    size; `distortion` the coefficients."""
    width, height = size
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    coefficients = list(distortion or ())
    if model == "pinhole":
        params = [fx, fy, cx, cy]
        name = "PINHOLE"
    elif model == "simple_pinhole":
        params, name = [(fx + fy) / 2, cx, cy], "SIMPLE_PINHOLE"
    elif model == "simple_radial":
        params, name = [(fx + fy) / 2, cx, cy, (coefficients + [0.0])[0]], "SIMPLE_RADIAL"
    elif model == "radial":
        params, name = [(fx + fy) / 2, cx, cy, *(coefficients + [0.0] * 2)[:2]], "RADIAL"
    elif model == "opencv":
        params, name = [fx, fy, cx, cy, *(coefficients + [0.0] * 4)[:4]], "OPENCV"
    else:
        raise ValueError(f"unknown camera model {model!r}")
    return pycolmap.Camera(model=name, width=width, height=height, params=[float(v) for v in params], camera_id=1)


def copy_camera(camera: pycolmap.Camera) -> pycolmap.Camera:
    """An independent copy, with id 1 (the one camera of our models)."""
    return pycolmap.Camera(model=camera.model.name, width=camera.width, height=camera.height,
                           params=list(camera.params), camera_id=1)


def camera_record(camera: pycolmap.Camera) -> dict:
    """fx, fy, cx, cy, the distortion coefficients (k1, k2, p1, p2; zero where the model has none),
    the model's name and its raw parameters."""
    k = np.array(camera.calibration_matrix(), np.float64)
    record = {"fx": float(k[0, 0]), "fy": float(k[1, 1]), "cx": float(k[0, 2]), "cy": float(k[1, 2]),
              "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "model": camera.model.name,
              "params": [float(v) for v in camera.params], "width": int(camera.width), "height": int(camera.height)}
    extra = [float(camera.params[i]) for i in camera.extra_params_idxs()]
    for name, value in zip(("k1", "k2", "p1", "p2"), extra):
        record[name] = value
    return record


def is_pinhole(camera: pycolmap.Camera) -> bool:
    """A pinhole model, or a radial/OpenCV one whose coefficients are all zero (the same mapping)."""
    if camera.model.name in ("PINHOLE", "SIMPLE_PINHOLE"):
        return True
    return camera.model.name in ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV") and not any(
        camera.params[i] for i in camera.extra_params_idxs())


def pinhole_pixels(camera: pycolmap.Camera, xy: np.ndarray) -> np.ndarray:
    """Pixels (m, 2) of a distorted camera as its undistorted pinhole (calibration_matrix) sees them."""
    if is_pinhole(camera) or not len(xy):
        return np.asarray(xy, np.float64)
    k = np.array(camera.calibration_matrix(), np.float64)
    normalized = camera.cam_from_img(np.asarray(xy, np.float64))
    return normalized * np.array([k[0, 0], k[1, 1]]) + k[:2, 2]


def undistortion_map(camera: pycolmap.Camera) -> np.ndarray | None:
    """How far `pinhole_pixels` moves each pixel centre of the camera's image: (height, width, 2)
    float32, for `pinhole_pixels_by_map`; None for a pinhole camera."""
    if is_pinhole(camera):
        return None
    rows, cols = np.mgrid[0:camera.height, 0:camera.width]
    centres = np.c_[cols.ravel() + 0.5, rows.ravel() + 0.5]
    return (pinhole_pixels(camera, centres) - centres).reshape(camera.height, camera.width, 2).astype(np.float32)


def pinhole_pixels_by_map(offsets: np.ndarray | None, xy: np.ndarray) -> np.ndarray:
    """`pinhole_pixels` of many pixels (m, 2) at once from the camera's `undistortion_map`, sampled
    bilinearly: the offsets are smooth, so within 1e-3 px of it for 99 % of the pixels and 0.03 px
    at the image's edge on the lenses measured, at a fraction of its cost for a whole image's
    pixels. `xy` itself where `offsets` is None (a pinhole camera)."""
    from .video import sample_bilinear

    xy = np.asarray(xy, np.float64)
    return xy if offsets is None or not len(xy) else xy + sample_bilinear(offsets, xy)


def distorted_pixels(camera: pycolmap.Camera, xy: np.ndarray) -> np.ndarray:
    """The inverse of `pinhole_pixels`: pinhole pixels (m, 2) back to the camera's own."""
    if is_pinhole(camera) or not len(xy):
        return np.asarray(xy, np.float64)
    k = np.array(camera.calibration_matrix(), np.float64)
    normalized = (np.asarray(xy, np.float64) - k[:2, 2]) / np.array([k[0, 0], k[1, 1]])
    return np.stack(image_from_normalized(camera)(normalized[:, 0], normalized[:, 1]), 1)


_LENS_PARAMS = {  # COLMAP's parameter order: focal lengths, principal point, distortion (k1, k2, p1, p2)
    "SIMPLE_PINHOLE": ((0, 0), (1, 2), ()), "PINHOLE": ((0, 1), (2, 3), ()),
    "SIMPLE_RADIAL": ((0, 0), (1, 2), (3,)), "RADIAL": ((0, 0), (1, 2), (3, 4)),
    "OPENCV": ((0, 1), (2, 3), (4, 5, 6, 7)),
}


def image_from_normalized(camera: pycolmap.Camera):
    """COLMAP's `img_from_cam` as a function of arrays (u, v) = (x / z, y / z) of any shape,
    returning the camera's pixels (x, y): numpy over the pinhole, radial and OpenCV models'
    polynomials (COLMAP's own), with the parameters read once — for loops over many points, where
    pycolmap's per-call conversions cost more than the polynomial; pycolmap for other models."""
    if camera.model.name not in _LENS_PARAMS:
        def by_pycolmap(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            xy = camera.img_from_cam(np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1))
            return xy[:, 0].reshape(u.shape), xy[:, 1].reshape(u.shape)
        return by_pycolmap
    (fi, fj), (ci, cj), extra = _LENS_PARAMS[camera.model.name]
    params = [float(value) for value in camera.params]
    fx, fy, cx, cy = params[fi], params[fj], params[ci], params[cj]
    k1, k2, p1, p2 = ([params[i] for i in extra] + [0.0] * 4)[:4]

    def project(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not (k1 or k2 or p1 or p2):
            return fx * u + cx, fy * v + cy
        r2 = u * u + v * v
        scale = 1.0 + r2 * (k1 + k2 * r2)
        du, dv = u * scale, v * scale
        if p1 or p2:
            uv2 = 2.0 * u * v
            du, dv = du + p1 * uv2 + p2 * (r2 + 2.0 * u * u), dv + p2 * uv2 + p1 * (r2 + 2.0 * v * v)
        return fx * du + cx, fy * dv + cy
    return project


def build_reconstruction(
    world_from_cam: np.ndarray,
    names: list[str],
    camera: pycolmap.Camera,
    observations: tuple[np.ndarray, np.ndarray, np.ndarray],
    points: np.ndarray,
    colors: np.ndarray,
) -> pycolmap.Reconstruction:
    """A COLMAP model with one shared camera (see `make_camera`).

    world_from_cam (frame, 4, 4); names (frame,) image file names; observations = (point index
    (obs,), frame index (obs,), xy (obs, 2) in pixels of the camera, centres at +0.5 as COLMAP's);
    points (point, 3) world; colors (point, 3) uint8."""
    camera = copy_camera(camera)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    point_of_obs, frame_of_obs, xy = observations
    order = np.lexsort((point_of_obs, frame_of_obs))
    point_of_obs, frame_of_obs, xy = point_of_obs[order], frame_of_obs[order], xy[order]
    starts = np.searchsorted(frame_of_obs, np.arange(len(names) + 1))
    elements: list[list] = [[] for _ in range(len(points))]
    for frame, name in enumerate(names):
        lo, hi = starts[frame], starts[frame + 1]
        image = pycolmap.Image(name=name, keypoints=xy[lo:hi].astype(np.float64), camera_id=1, image_id=frame + 1)
        cam_from_world = np.linalg.inv(world_from_cam[frame])
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[:3, :3]), cam_from_world[:3, 3])
        rec.add_image_with_trivial_frame(image, rigid)
        for k, point in enumerate(point_of_obs[lo:hi]):
            elements[point].append((frame + 1, k))
    for point, (xyz, color) in enumerate(zip(points, colors)):
        if not elements[point]:
            continue
        track = pycolmap.Track()
        for image_id, index in elements[point]:
            track.add_element(image_id, index)
        rec.add_point3D(np.asarray(xyz, np.float64), track, np.asarray(color, np.uint8))
    return rec


@contextmanager
def _quiet(level: int = 2):
    """pycolmap's (glog's) messages below `level` kept off stderr for the block (Ceres logs
    recoverable step failures as warnings; COLMAP's stages narrate)."""
    previous, pycolmap.logging.minloglevel = pycolmap.logging.minloglevel, level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _adjustment(rec: pycolmap.Reconstruction, *, refine_focal: bool,
                refine_extra: bool) -> tuple[pycolmap.BundleAdjustmentOptions, pycolmap.BundleAdjustmentConfig]:
    """The options and configuration of our adjustments: every registered image, the gauge
    fixed by the first two cameras, the principal point held."""
    options = pycolmap.BundleAdjustmentOptions(
        refine_focal_length=refine_focal, refine_principal_point=False, refine_extra_params=refine_extra,
        print_summary=False,
    )
    options.ceres.solver_options.num_threads = _ceres_threads()
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    return options, config


def bundle_adjust(rec: pycolmap.Reconstruction, *, refine_focal: bool, loss_scale_px: float,
                  refine_extra: bool = False, max_iterations: int = 50, on_iterations=None) -> dict:
    """Refine poses and points (and the focal length, the distortion coefficients when asked)
    with a robust (Cauchy) loss of scale `loss_scale_px` (the reconstruction's is LOSS_SCALE_PX).
    The first two cameras fix the gauge (the first pose, and the scale by the second's position).
    Solved in chunks of ITERATION_CHUNK iterations, so that `on_iterations(n)` reports progress,
    until Ceres converges (a step's relative cost change under 1e-6), a chunk lowers the cost by
    less than STALLED_REDUCTION of it ("STALLED": the long tail of tiny steps changes the poses
    by nothing measurable), the solution is unusable, or `max_iterations` ran (NO_CONVERGENCE,
    which the verdict reports). `converged`: CONVERGENCE or STALLED."""
    options, config = _adjustment(rec, refine_focal=refine_focal, refine_extra=refine_extra)
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = loss_scale_px
    options.ceres.solver_options.function_tolerance = 1e-6  # relative cost change: converged
    iterations, steps, reports, usable, termination = 0, 0, [], True, "NO_CONVERGENCE"
    with _quiet():
        while iterations < max_iterations:
            chunk = min(ITERATION_CHUNK, max_iterations - iterations)
            options.ceres.solver_options.max_num_iterations = chunk
            summary = pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
            report = summary.brief_report().strip()
            ceres = getattr(summary, "ceres_summary", None)
            done = (ceres.num_successful_steps + ceres.num_unsuccessful_steps) if ceres is not None else chunk
            iterations += chunk  # the budget is spent by the chunk, whatever the solver reports
            if on_iterations is not None:
                on_iterations(chunk)
            steps += done
            usable = usable and bool(summary.is_solution_usable())
            termination = str(summary.termination_type).split(".")[-1]
            reports.append(report)
            if termination != "NO_CONVERGENCE" or not usable:
                break
            if ceres is not None and ceres.initial_cost - ceres.final_cost < STALLED_REDUCTION * ceres.initial_cost:
                termination = "STALLED"
                break
    if on_iterations is not None and iterations < max_iterations:
        on_iterations(max_iterations - iterations)  # the pass's share of the progress bar, done
    finite = all(np.isfinite(image.cam_from_world().matrix()).all() for image in rec.images.values())
    usable = usable and finite and all(np.isfinite(camera.params).all() for camera in rec.cameras.values())
    return {"usable": usable, "termination": termination, "converged": termination in ("CONVERGENCE", "STALLED"),
            "iterations": int(steps), "report": reports[-1] if reports else ""}


MAX_COVARIANCE_IMAGES = 1500  # the covariance's Schur complement over the poses is dense


def focal_uncertainty(rec: pycolmap.Reconstruction, *, refine_extra: bool, refine_focal: bool = True) -> dict | None:
    """The 1-sigma uncertainty of the refined focal length(s) from the bundle adjustment's
    covariance at the current solution (Ceres, via pycolmap.estimate_ba_covariance), scaled by
    the reprojection RMS, and with `refine_extra` the distortion coefficients' (with the focal
    length held where not `refine_focal`: then only theirs). Flow tracks are not independent
    observations, so it is a lower bound on the real error, not a confidence interval. None
    where it cannot be estimated."""
    if rec.num_reg_images() > MAX_COVARIANCE_IMAGES or not (refine_focal or refine_extra):
        return None
    options, config = _adjustment(rec, refine_focal=refine_focal, refine_extra=refine_extra)
    camera = rec.cameras[next(iter(rec.cameras))]
    try:
        with _quiet():
            adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)
            covariance_options = pycolmap.BACovarianceOptions()
            covariance_options.params = pycolmap.BACovarianceOptionsParams.ALL
            covariance = pycolmap.estimate_ba_covariance(covariance_options, rec, adjuster)
            block = None if covariance is None else covariance.get_other_params_cov(camera.params)
    except (RuntimeError, ValueError):
        block = None
    if block is None:
        return None
    fixed = (set(camera.principal_point_idxs()) | (set() if refine_extra else set(camera.extra_params_idxs()))
             | (set() if refine_focal else set(camera.focal_length_idxs())))
    variable = [i for i in range(len(camera.params)) if i not in fixed]
    if len(variable) != block.shape[0]:
        return None
    rms = reprojection_rms(rec)
    std = np.sqrt(np.clip(np.diag(block), 0, None)) * rms
    result: dict = {}
    if refine_focal:
        focal = [float(std[variable.index(i)]) for i in camera.focal_length_idxs()]
        if not np.all(np.isfinite(focal)):
            return None
        result.update(focal_std_px=max(focal), focal_std_pct=100 * float(
            max(f / camera.params[i] for f, i in zip(focal, camera.focal_length_idxs()))))
    result["method"] = "bundle-adjustment covariance, scaled by the reprojection RMS (a lower bound)"
    if refine_extra:  # the distortion coefficients' own (k1, k2, p1, p2 as the model has them)
        extra = [variable.index(i) for i in camera.extra_params_idxs()]
        result["distortion_std"] = [float(std[j]) if np.isfinite(std[j]) else None for j in extra]  # None: undetermined
        result["distortion_cov"] = (np.asarray(block)[np.ix_(extra, extra)] * rms**2).tolist()
    return result


def point_observations(rec: pycolmap.Reconstruction, frame_count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each image (id = frame + 1): the pixels (obs, 2) of its observations of 3D points and
    those points' z-depth (obs,) in that camera."""
    found = {image.image_id: (xy, local[:, 2]) for image, _, _, xy, local in observations_by_image(rec)}
    return [found.get(frame + 1, (np.zeros((0, 2)), np.zeros(0))) for frame in range(frame_count)]


def observation_counts(rec: pycolmap.Reconstruction, frame_count: int) -> np.ndarray:
    """Observations of 3D points per image (id = frame + 1)."""
    return np.array([rec.images[frame + 1].num_points3D for frame in range(frame_count)])


def read_reconstruction(folder: Path) -> pycolmap.Reconstruction:
    try:
        return pycolmap.Reconstruction(str(folder))
    except (ValueError, RuntimeError) as err:
        raise InputError(f"cannot read the COLMAP model in {folder}: {err}", "rerun 'flowcam poses'") from None


def write_ply(rec: pycolmap.Reconstruction, path: Path) -> None:
    rec.export_PLY(str(path))


def observations_by_image(rec: pycolmap.Reconstruction):
    """Per posed image with observations of 3D points: (image, the observations' point2D indices
    (m,), their points' ids (m,), their pixels (m, 2), their points in the camera's coordinates
    (m, 3)), in the image's point2D order; every array at once (a Python call per observation
    cost seconds per pass on a few thousand points)."""
    items = list(rec.points3D.items())
    ids = np.array([point_id for point_id, _ in items], np.int64)
    xyz = np.array([point.xyz for _, point in items], np.float64).reshape(-1, 3)
    order = np.argsort(ids)
    ids, xyz = ids[order], xyz[order]
    packed = _packed_points2d(rec)
    for image in rec.images.values():
        if not image.has_pose:
            continue
        if packed is not None:
            rows = packed.get(image.image_id)
            index = np.flatnonzero(rows["point"] != -1) if rows is not None else np.zeros(0, np.int64)
            if not len(index):
                continue
            point = rows["point"][index]
            xy = np.stack([rows["x"][index], rows["y"][index]], 1)
        else:
            observed = image.get_observation_points2D()
            if not len(observed):
                continue
            index = np.array(image.get_observation_point2D_idxs(), np.int64)
            point = np.fromiter((p.point3D_id for p in observed), np.int64, len(observed))
            xy = np.array([(p.x(), p.y()) for p in observed], np.float64).reshape(-1, 2)  # x(), y(): no array per point
        matrix = np.array(image.cam_from_world().matrix(), np.float64)
        local = xyz[np.searchsorted(ids, point)] @ matrix[:, :3].T + matrix[:, 3]
        yield image, index, point, xy, local


_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point", "<i8")])  # images.bin's row: -1 for no 3D point


def _packed_points2d(rec: pycolmap.Reconstruction) -> dict[int, np.ndarray] | None:
    """Every image's 2D points as one array each (image id → rows of `_POINT2D`), read from the
    model written in COLMAP's binary format to a temporary folder: pycolmap hands out 2D points
    as Python objects one at a time (a second per pass over 250 000 observations), its binary
    writer packs them in C++ (0.06 s with the reading). None where that fails or reads back
    inconsistently (the caller then asks pycolmap point by point)."""
    import struct
    import tempfile

    try:
        with tempfile.TemporaryDirectory(prefix="flowcam-model-") as folder:
            rec.write_binary(folder)
            data = (Path(folder) / "images.bin").read_bytes()
        count, = struct.unpack_from("<Q", data, 0)
        at, packed = 8, {}
        for _ in range(count):
            image_id, = struct.unpack_from("<I", data, at)
            at = data.index(b"\0", at + 64) + 1  # id, quaternion and translation (7 doubles), camera id, then the name
            rows, = struct.unpack_from("<Q", data, at)
            packed[image_id] = np.frombuffer(data, _POINT2D, rows, at + 8)
            at += 8 + rows * _POINT2D.itemsize
    except (OSError, RuntimeError, ValueError, struct.error):
        return None
    if at != len(data) or any(i not in rec.images or rec.images[i].num_points2D() != len(rows)
                              or rec.images[i].num_points3D != int((rows["point"] != -1).sum())
                              for i, rows in packed.items()):
        return None
    return packed


def _residuals(camera: pycolmap.Camera, xy: np.ndarray, local: np.ndarray,
               min_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Whether each observation's point lies in front of the camera (z > min_z), and its
    reprojection error in pixels (inf where it does not)."""
    front = local[:, 2] > min_z
    error = np.full(len(xy), np.inf)
    if front.any():
        projected = np.asarray(camera.img_from_cam(local[front]), np.float64).reshape(-1, 2)
        error[front] = np.linalg.norm(projected - xy[front], axis=1)
    return front, error


def reprojection_rms(rec: pycolmap.Reconstruction) -> float:
    """Root mean square reprojection error (px) over every observation of a 3D point (in front of
    its camera)."""
    squares, count = 0.0, 0
    for image, _, _, xy, local in observations_by_image(rec):
        front, error = _residuals(rec.cameras[image.camera_id], xy, local, 1e-9)
        squares += float((error[front] ** 2).sum())
        count += int(front.sum())
    return float(np.sqrt(squares / count)) if count else float("nan")


def spanning_points(rec: pycolmap.Reconstruction, frames: list[int]) -> np.ndarray:
    """For each cut between consecutive images of `frames` (a piece's keyframes in order; image
    id = frame + 1), the 3D points seen on both sides of it (by an image up to the cut and one
    after): what holds the two parts together, directly or across a jump. (len(frames) - 1,)"""
    rank = {frame + 1: k for k, frame in enumerate(frames)}
    cuts = np.zeros(len(frames) + 1, np.int64)
    for point in rec.points3D.values():
        ranks = [rank[e.image_id] for e in point.track.elements if e.image_id in rank]
        if len(ranks) and max(ranks) > min(ranks):
            cuts[min(ranks)] += 1
            cuts[max(ranks)] -= 1
    return np.cumsum(cuts)[: max(len(frames) - 1, 0)]


def track_elements(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """Every observation of a 3D point: the point's id (obs,) and its image's frame (obs,), image
    id = frame + 1."""
    point, frame = [], []
    for point_id, p in rec.points3D.items():
        for element in p.track.elements:
            point.append(point_id)
            frame.append(element.image_id - 1)
    return np.array(point, np.int64), np.array(frame, np.int64)


def piece_model(rec: pycolmap.Reconstruction, frames: list[int]) -> pycolmap.Reconstruction:
    """The model of one piece: the images of `frames` (ids kept: frame + 1) with all their
    keypoints, and the 3D points seen at least twice among them."""
    out = pycolmap.Reconstruction()
    out.add_camera_with_trivial_rig(copy_camera(rec.cameras[1]))
    keep = {frame + 1 for frame in frames}
    for image_id in sorted(keep):
        image = rec.images[image_id]
        xy = np.array([p.xy for p in image.points2D], np.float64).reshape(-1, 2)
        out.add_image_with_trivial_frame(pycolmap.Image(name=image.name, keypoints=xy, camera_id=1, image_id=image_id),
                                         image.cam_from_world())
    for p in rec.points3D.values():
        elements = [(e.image_id, e.point2D_idx) for e in p.track.elements if e.image_id in keep]
        if len({image_id for image_id, _ in elements}) < 2:
            continue
        track = pycolmap.Track()
        for image_id, index in elements:
            track.add_element(image_id, index)
        out.add_point3D(p.xyz, track, p.color)
    out.update_point_3d_errors()
    return out


def register_image(points2d: np.ndarray, points3d: np.ndarray, camera: pycolmap.Camera, max_error_px: float,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """One camera from 2D-3D correspondences (pixels of `camera`, centres at +0.5; world points)
    with the intrinsics held: COLMAP's LO-RANSAC absolute pose (its inliers' refinement is the
    caller's: `frames.refine_pose`, a third of pycolmap's time). Returns cam_from_world (4, 4) and
    the inlier mask, or None where no pose is found."""
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = max_error_px
    options.ransac.random_seed = seed
    with _quiet():
        result = pycolmap.estimate_absolute_pose(np.asarray(points2d, np.float64), np.asarray(points3d, np.float64),
                                                 camera, options)
    if result is None:
        return None
    pose = np.eye(4)
    pose[:3] = result["cam_from_world"].matrix()
    return pose, np.asarray(result["inlier_mask"], bool)


def with_images(rec: pycolmap.Reconstruction, order: list[tuple[int | None, str, np.ndarray]]) -> pycolmap.Reconstruction:
    """The model with images added: `order` lists every image of the new model in turn (image id
    = position + 1) as (its image id in `rec`, or None for a new image without keypoints; its
    name; its cam_from_world (4, 4)); the points keep their observations, renumbered."""
    out = pycolmap.Reconstruction()
    out.add_camera_with_trivial_rig(copy_camera(rec.cameras[1]))
    new_id = {}
    for position, (old, name, cam_from_world) in enumerate(order):
        xy = np.zeros((0, 2))
        if old is not None:
            xy = np.array([p.xy for p in rec.images[old].points2D], np.float64).reshape(-1, 2)
            new_id[old] = position + 1
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[:3, :3]), cam_from_world[:3, 3])
        out.add_image_with_trivial_frame(pycolmap.Image(name=name, keypoints=xy, camera_id=1, image_id=position + 1),
                                         rigid)
    for p in rec.points3D.values():
        track = pycolmap.Track()
        for e in p.track.elements:
            track.add_element(new_id[e.image_id], e.point2D_idx)
        out.add_point3D(p.xyz, track, p.color)
    out.update_point_3d_errors()
    return out


def mean_reprojection_error(rec: pycolmap.Reconstruction) -> float:
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def remove_outliers(rec: pycolmap.Reconstruction, max_error_px: float) -> int:
    """Delete observations that reproject worse than max_error_px, or lie behind their camera;
    points left with fewer than two observations go too. Returns the observations removed."""
    bad_image, bad_index, bad_point = [], [], []
    for image, index, point, xy, local in observations_by_image(rec):
        _, error = _residuals(rec.cameras[image.camera_id], xy, local, 1e-6)
        bad = ~(error <= max_error_px)
        bad_image.append(np.full(int(bad.sum()), image.image_id, np.int64))
        bad_index.append(index[bad])
        bad_point.append(point[bad])
    if not bad_point or not sum(len(b) for b in bad_point):
        return 0
    bad_image, bad_index, bad_point = (np.concatenate(a) for a in (bad_image, bad_index, bad_point))
    order = np.argsort(bad_point, kind="stable")
    bad_image, bad_index, bad_point = bad_image[order], bad_index[order], bad_point[order]
    points, starts, counts = np.unique(bad_point, return_index=True, return_counts=True)
    removed = 0
    for point_id, start, count in zip(points.tolist(), starts.tolist(), counts.tolist()):
        length = rec.points3D[point_id].track.length()
        if length - count < 2:
            removed += length
            rec.delete_point3D(point_id)
            continue
        for image_id, point2d_idx in zip(bad_image[start:start + count].tolist(),
                                         bad_index[start:start + count].tolist()):
            rec.delete_observation(image_id, point2d_idx)
        removed += count
    return removed


def read_camera(rec: pycolmap.Reconstruction) -> pycolmap.Camera:
    return copy_camera(rec.cameras[1])


def read_model(rec: pycolmap.Reconstruction, frame_count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The refined state: world_from_cam (frame, 4, 4) in image-id order (image id = frame + 1),
    intrinsics (3, 3), points (point, 3) and their colours (point, 3)."""
    world_from_cam = np.zeros((frame_count, 4, 4))
    for frame in range(frame_count):
        matrix = np.eye(4)
        matrix[:3] = rec.images[frame + 1].cam_from_world().inverse().matrix()
        world_from_cam[frame] = matrix
    camera = rec.cameras[1]
    intrinsics = np.array(camera.calibration_matrix(), np.float64)
    ids = list(rec.point3D_ids())
    points = np.array([rec.points3D[i].xyz for i in ids]).reshape(-1, 3)
    colors = np.array([rec.points3D[i].color for i in ids], np.uint8).reshape(-1, 3)
    return world_from_cam, intrinsics, points, colors


def rescaled(rec: pycolmap.Reconstruction, size: tuple[int, int]) -> pycolmap.Reconstruction:
    """A copy whose camera and 2D points are for images resized to size (width, height). A camera
    with one focal length keeps it (scaled by the mean of the two axes' scales: square pixels stay
    square, fx = fy)."""
    out = pycolmap.Reconstruction(rec)
    camera = out.cameras[1]
    sx, sy = size[0] / camera.width, size[1] / camera.height
    camera.rescale(int(size[0]), int(size[1]))
    out.cameras[1] = camera
    for image in out.images.values():
        for point in image.points2D:
            point.xy = np.array([point.xy[0] * sx, point.xy[1] * sy])
    out.update_point_3d_errors()  # the points' errors in pixels of the new size
    return out


def scaled(rec: pycolmap.Reconstruction, scale: float) -> pycolmap.Reconstruction:
    """A copy with every camera position and point multiplied by `scale` (about the origin)."""
    out = pycolmap.Reconstruction(rec)
    out.transform(pycolmap.Sim3d(float(scale), pycolmap.Rotation3d(), np.zeros(3)))
    return out


def without_low_angle_points(rec: pycolmap.Reconstruction, min_angle_deg: float,
                             min_share: float) -> tuple[pycolmap.Reconstruction, int]:
    """A copy without the points whose largest triangulation angle (between any two of their
    observing rays) is below `min_angle_deg`, COLMAP's own filter; their depth along the rays is
    hardly determined. Where fewer than `min_share` of the points would be left (a video with
    little parallax: all its depth is weak), `rec` itself, every point kept. Returns the model
    and the number of points left out; `rec` is never changed."""
    out = pycolmap.Reconstruction(rec)
    before = out.num_points3D()
    pycolmap.ObservationManager(out).filter_points3D_with_small_triangulation_angle(
        float(min_angle_deg), set(out.point3D_ids()))
    if out.num_points3D() < min_share * before:
        return rec, 0
    return out, before - out.num_points3D()


def write_model(rec: pycolmap.Reconstruction, folder: Path, *, text: bool = False) -> None:
    """cameras, images, points3D (+ rigs, frames) as .bin, and as .txt too when asked."""
    folder.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(folder))
    if text:
        rec.write_text(str(folder))


# --------------------------------------------------------------------------------------------
# Global structure from motion (GLOMAP in COLMAP 4) over our own correspondences


GLOBAL_MAPPER_TRACKS = 2000


def global_mapping(names: list[str], camera: pycolmap.Camera, keypoints: list[np.ndarray],
                   pairs: list[tuple[int, int]], matches: list[np.ndarray], *, intrinsics_known: bool,
                   work: Path, seed: int = 0, trust_prior: bool = False,
                   as_colmap: bool = False) -> tuple[list[dict[int, np.ndarray]], pycolmap.Camera | None, dict]:
    """pycolmap's global mapper (rotation averaging, global positioning, bundle adjustment) on
    keyframes `names` with `keypoints` (frame → (n, 2) pixels of `camera`) and matches between
    keyframe `pairs` (keypoint indices, (m, 2)). One shared camera, held fixed when the
    intrinsics are known; otherwise calibrated over the view graph from the fundamental
    matrices first (its focal length only a starting value, unless `trust_prior`: an untrusted
    start far from the truth is corrected by the calibration, a trusted one is largely kept),
    then refined with its distortion. By default a start for our own adjustment (a bounded set of
    tracks, no retriangulation); `as_colmap`: the whole pipeline as COLMAP runs it, an answer of
    its own. Returns the models found (largest first), each {frame: world_from_cam}, the
    refined camera of the largest, and a report."""
    work.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    database.unlink(missing_ok=True)
    camera = copy_camera(camera)
    camera.has_prior_focal_length = intrinsics_known or trust_prior
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.max_error = 2.0
    verify.ransac.random_seed = seed  # deterministic: the same result from every run
    report = {"pairs": len(pairs)}
    # COLMAP's own errors kept off stderr too: a mapper that fails says so in `report` (no model), and
    # the reconstruction goes on from another start and tells the user in its own words
    with _quiet(0 if os.environ.get("FLOWCAM_COLMAP_LOG") else 3):
        db = pycolmap.Database.open(str(database))
        try:
            camera_id = db.write_camera(camera)
            image_ids = []
            for name, xy in zip(names, keypoints):
                image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
                db.write_keypoints(image_id, np.asarray(xy, np.float32).reshape(-1, 2))
                image_ids.append(image_id)
            estimate = (pycolmap.estimate_calibrated_two_view_geometry if intrinsics_known
                        else pycolmap.estimate_two_view_geometry)

            def geometry_of(k):  # pycolmap releases the GIL here, and each call seeds its own RANSAC
                (a, b), m = pairs[k], np.asarray(matches[k], np.uint32).reshape(-1, 2)
                return m, estimate(camera, np.asarray(keypoints[a], np.float64), camera,
                                   np.asarray(keypoints[b], np.float64), m, verify)

            verified = 0
            workers = configured_threads() or available_cores()
            with ThreadPoolExecutor(workers, thread_name_prefix="two-view") as pool:
                geometries = pool.map(geometry_of, range(len(pairs)))
                for (a, b), (m, geometry) in zip(pairs, geometries):
                    db.write_matches(image_ids[a], image_ids[b], m)
                    if len(geometry.inlier_matches) < 15:
                        continue
                    db.write_two_view_geometry(image_ids[a], image_ids[b], geometry)
                    verified += 1
            report["verified_pairs"] = verified
        finally:
            db.close()
        if not intrinsics_known:
            calibration = pycolmap.ViewGraphCalibrationOptions()
            calibration.random_seed = seed
            report["view_graph_calibrated"] = bool(pycolmap.calibrate_view_graph(str(database), calibration))
        options = pycolmap.GlobalPipelineOptions()
        options.random_seed = seed
        options.mapper.random_seed = seed
        for part in ("rotation_averaging", "global_positioning", "retriangulation"):  # each has its own seed
            getattr(options.mapper, part).random_seed = seed
        threads = _ceres_threads()
        options.num_threads = threads
        options.mapper.num_threads = threads
        options.mapper.bundle_adjustment.refine_focal_length = not intrinsics_known
        options.mapper.bundle_adjustment.refine_extra_params = not intrinsics_known
        if not as_colmap:
            # a start for our own adjustment (which re-triangulates every track): positions from a
            # bounded set of tracks are enough, and its retriangulation would be done twice
            options.mapper.keep_max_num_tracks = GLOBAL_MAPPER_TRACKS
            options.mapper.skip_retriangulation = True
        models = pycolmap.global_mapping(str(database), str(work), str(work / "models"), options)
    by_name = {name: frame for frame, name in enumerate(names)}
    found = []
    for rec in sorted(models.values(), key=lambda r: -r.num_reg_images()):
        cameras = {}
        for image in rec.images.values():
            if image.has_pose and image.name in by_name:
                matrix = np.eye(4)
                matrix[:3] = image.cam_from_world().inverse().matrix()
                cameras[by_name[image.name]] = matrix
        if cameras:
            found.append((cameras, rec))
    report["models"] = [len(c) for c, _ in found]
    if not found:
        return [], None, report
    mapped = copy_camera(found[0][1].cameras[next(iter(found[0][1].cameras))])
    report["camera"] = {"model": mapped.model.name, "params": [float(v) for v in mapped.params]}
    return [c for c, _ in found], mapped, report


def undistort(model_dir: Path, images_dir: Path, out: Path) -> None:
    """COLMAP's image undistorter: out/images (undistorted), out/sparse (PINHOLE), out/stereo (the
    dense workspace's configuration), and COLMAP's run scripts."""
    with _quiet():
        pycolmap.undistort_images(str(out), str(model_dir), str(images_dir), output_type="COLMAP",
                                  num_threads=_ceres_threads())


def _normals(depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Unit normals (h, w, 3) of a z-depth map in its camera, facing the camera; 0 where invalid."""
    height, width = depth.shape
    ys, xs = np.mgrid[0:height, 0:width] + 0.5
    points = np.stack([(xs - intrinsics[0, 2]) / intrinsics[0, 0] * depth,
                       (ys - intrinsics[1, 2]) / intrinsics[1, 1] * depth, depth], -1)
    normal = np.cross(np.gradient(points, axis=1), np.gradient(points, axis=0))
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12
    normal[normal[..., 2] > 0] *= -1
    normal[depth <= 0] = 0
    return normal.astype(np.float32)


def dense_workspace(model: pycolmap.Reconstruction, images: list[np.ndarray], names: list[str],
                    depth: list[np.ndarray], out: Path) -> int:
    """A COLMAP dense workspace in `out` (what `colmap image_undistorter` writes: images/,
    sparse/ with a PINHOLE camera, stereo/ with patch-match.cfg and fusion.cfg), filled with our
    depth maps as geometric depth and normal maps in COLMAP's format, and fused by COLMAP's stereo
    fusion into out/fused.ply. `model` and `images` at the depth maps' size. Returns the number
    of fused points."""
    import tempfile

    from . import video

    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".dense-") as tmp:
        tmp = Path(tmp)
        (tmp / "images").mkdir()
        (tmp / "sparse").mkdir()
        for name, image in zip(names, images):
            video.write_image(tmp / "images" / name, image)
        model.write_binary(str(tmp / "sparse"))
        undistort(tmp / "sparse", tmp / "images", out)
    undistorted = pycolmap.Reconstruction(str(out / "sparse"))
    camera = undistorted.cameras[next(iter(undistorted.cameras))]
    k_u = np.array(camera.calibration_matrix(), np.float64)
    source = model.cameras[1]
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width] + 0.5
    normalized = np.stack([(xs.ravel() - k_u[0, 2]) / k_u[0, 0], (ys.ravel() - k_u[1, 2]) / k_u[1, 1],
                           np.ones(xs.size)], 1)
    where = source.img_from_cam(normalized)  # the pixel of our (distorted) depth map each one shows
    col = np.floor(where[:, 0]).astype(np.int64)
    row = np.floor(where[:, 1]).astype(np.int64)
    for name, d in zip(names, depth):
        inside = (col >= 0) & (col < d.shape[1]) & (row >= 0) & (row < d.shape[0])
        z = np.zeros(xs.size, np.float32)
        z[inside] = d[row[inside], col[inside]]
        z = z.reshape(camera.height, camera.width)
        valid = z[z > 0]
        low, high = (float(valid.min()), float(valid.max())) if len(valid) else (0.0, 1.0)
        pycolmap.DepthMap.from_array(z, low, high).write(str(out / "stereo" / "depth_maps" / f"{name}.geometric.bin"))
        pycolmap.NormalMap.from_array(_normals(z, k_u)).write(
            str(out / "stereo" / "normal_maps" / f"{name}.geometric.bin"))
    options = pycolmap.StereoFusionOptions()
    options.num_threads = _ceres_threads()
    with _quiet():
        fused = pycolmap.stereo_fusion(str(out / "fused.ply"), str(out), input_type="geometric", options=options,
                                       output_type="PLY")
    return int(fused.num_points3D()) if fused is not None else 0
