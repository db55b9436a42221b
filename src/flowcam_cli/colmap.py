"""COLMAP models through pycolmap (this module is pycolmap's one home in the project).

COLMAP stores each image's ``cam_from_world`` (world-to-camera, OpenCV axes); this module hands
out our canonical ``world_from_cam``. Image ids are not frame order: images are keyed by their
source frame number, the last run of digits in the file stem (``frame_000123.png`` -> 123).
"""

from __future__ import annotations

import re
import signal
from pathlib import Path

import numpy as np


def _import_pycolmap():
    """pycolmap installs glog's failure handler for SIGTERM (a native stack dump instead of a clean
    stop): keep the handlers Python had for the signals we handle."""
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

THREADS = {"ceres": -1}  # Ceres threads (-1: all cores); `set_threads` from --threads
ITERATION_CHUNK = 10  # bundle adjustment runs in chunks of this many iterations, for progress


def set_threads(count: int | None) -> None:
    THREADS["ceres"] = -1 if not count else int(count)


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


def build_reconstruction(
    world_from_cam: np.ndarray,
    names: list[str],
    intrinsics: np.ndarray,
    size: tuple[int, int],
    observations: tuple[np.ndarray, np.ndarray, np.ndarray],
    points: np.ndarray,
    colors: np.ndarray,
    *,
    shared_focal: bool = False,
) -> pycolmap.Reconstruction:
    """A COLMAP model with one shared pinhole camera.

    world_from_cam (frame, 4, 4); names (frame,) image file names; intrinsics (3, 3) in pixels of
    size (width, height); observations = (point index (obs,), frame index (obs,), xy (obs, 2) in
    pixels, centres at +0.5 as COLMAP's); points (point, 3) world; colors (point, 3) uint8.
    `shared_focal`: a SIMPLE_PINHOLE camera (one focal), which bundle adjustment can refine
    without fx and fy drifting apart; otherwise PINHOLE."""
    width, height = size
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    if shared_focal:
        camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=width, height=height,
                                 params=[(fx + fy) / 2, cx, cy], camera_id=1)
    else:
        camera = pycolmap.Camera(model="PINHOLE", width=width, height=height,
                                 params=[fx, fy, cx, cy], camera_id=1)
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


def bundle_adjust(rec: pycolmap.Reconstruction, *, refine_focal: bool, loss_scale_px: float = 2.0,
                  max_iterations: int = 50, on_iterations=None) -> dict:
    """Refine poses and points (and the focal length when asked) with a robust (Cauchy) loss.
    The first two cameras fix the gauge (the first pose, and the scale by the second's position).
    Solved in chunks of ITERATION_CHUNK iterations until converged or `max_iterations` ran, so
    that `on_iterations(n)` reports progress."""
    options = pycolmap.BundleAdjustmentOptions(
        refine_focal_length=refine_focal, refine_principal_point=False, refine_extra_params=False,
        print_summary=False,
    )
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = loss_scale_px
    options.ceres.solver_options.function_tolerance = 1e-6  # relative cost change: converged
    options.ceres.solver_options.num_threads = THREADS["ceres"]
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    # Ceres logs recoverable step failures as warnings on stderr: keep them out of the output
    level, pycolmap.logging.minloglevel = pycolmap.logging.minloglevel, 2
    iterations, steps, reports, usable, termination = 0, 0, [], True, "NO_CONVERGENCE"
    try:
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
    finally:
        pycolmap.logging.minloglevel = level
    return {"usable": usable, "termination": termination, "converged": termination == "CONVERGENCE",
            "iterations": int(steps), "report": reports[-1] if reports else ""}


def point_observations(rec: pycolmap.Reconstruction, frame_count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each image (id = frame + 1): the pixels (obs, 2) of its observations of 3D points and
    those points' z-depth (obs,) in that camera."""
    out = []
    for frame in range(frame_count):
        image = rec.images[frame + 1]
        cam_from_world = image.cam_from_world()
        xy, z = [], []
        for point2d in image.points2D:
            if point2d.has_point3D():
                xy.append(point2d.xy)
                z.append((cam_from_world * rec.points3D[point2d.point3D_id].xyz)[2])
        out.append((np.array(xy, np.float64).reshape(-1, 2), np.array(z, np.float64)))
    return out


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


def mean_reprojection_error(rec: pycolmap.Reconstruction) -> float:
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def remove_outliers(rec: pycolmap.Reconstruction, max_error_px: float) -> int:
    """Delete observations that reproject worse than max_error_px, or lie behind their camera;
    points left with fewer than two observations go too. Returns the observations removed."""
    removed = 0
    for point_id in list(rec.point3D_ids()):
        point = rec.points3D[point_id]
        # copy the ids: pycolmap hands out references into the track, which deletions shift
        elements = [(e.image_id, e.point2D_idx) for e in point.track.elements]
        bad = []
        for image_id, point2d_idx in elements:
            image = rec.images[image_id]
            local = image.cam_from_world() * point.xyz
            if local[2] <= 1e-6:
                bad.append((image_id, point2d_idx))
                continue
            projected = rec.cameras[image.camera_id].img_from_cam(local)
            if np.linalg.norm(projected - image.points2D[point2d_idx].xy) > max_error_px:
                bad.append((image_id, point2d_idx))
        if len(elements) - len(bad) < 2:
            removed += len(elements)
            rec.delete_point3D(point_id)
            continue
        for image_id, point2d_idx in bad:
            rec.delete_observation(image_id, point2d_idx)
            removed += 1
    return removed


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
    """A copy whose camera and 2D points are for images resized to size (width, height)."""
    out = pycolmap.Reconstruction(rec)
    camera = out.cameras[1]
    sx, sy = size[0] / camera.width, size[1] / camera.height
    params = np.array(camera.params, np.float64)
    if camera.model.name == "SIMPLE_PINHOLE":
        params = [params[0] * sx, params[1] * sx, params[2] * sy]
        if abs(sx - sy) > 1e-3:  # non-uniform resize: needs two focal lengths
            params = [params[0], params[0] * sy / sx, params[1], params[2]]
            camera = pycolmap.Camera(model="PINHOLE", width=size[0], height=size[1], params=params, camera_id=1)
    else:
        params = [params[0] * sx, params[1] * sy, params[2] * sx, params[3] * sy]
    camera.width, camera.height = size
    camera.params = params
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


def write_model(rec: pycolmap.Reconstruction, folder: Path, *, text: bool = False) -> None:
    """cameras, images, points3D (+ rigs, frames) as .bin, and as .txt too when asked."""
    folder.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(folder))
    if text:
        rec.write_text(str(folder))
