"""Stage 8, the export: the files NeRF, Gaussian-splatting and photogrammetry tools read.

    DIR/images/NAME                          keyframes (every frame with --frames all): frame_000123.png,
                                             or an image folder's file names, bytes and EXIF kept where possible
    DIR/images_2/NAME, images_4/, images_8/  the same downscaled (--downscales; ns-process-data's layout,
                                             width and height divided and rounded down)
    DIR/sparse/0/{cameras,images,points3D}.bin  COLMAP model (+ .txt with --text), written pixels;
                                             sparse/1, … when the video came apart into pieces
    DIR/colmap/sparse/0                      a relative link to sparse/0 (a copy where links cannot be
                                             made): where nerfstudio's ColmapDataParser looks
    DIR/sparse_pc.ply                        the sparse points (nerfstudio's ply_file_path)
    DIR/depth/STEM.npy, STEM.png, preview/   z-depth: .npy float32 at the depth maps' size, the 16-bit PNG
                                             (thousandths of a unit) and confidence at the images' size
    DIR/dense/                               a COLMAP dense workspace, fused.ply (with --dense-depth)
    DIR/undistorted/{images,sparse,stereo}   undistorted images and a PINHOLE model (with --undistort)
    DIR/transforms.json                      nerfstudio / instant-ngp: OpenGL camera-to-world
    DIR/trajectory.tum                       camera-to-world, TUM, time in seconds
    DIR/trajectory_frames.tum                the same, indexed by source frame number
    DIR/trajectory.png                       the path, for a person
    DIR/summary.json                         settings, frames, intrinsics, timings, warnings
    DIR/work/                                the stages' results (reused by finetune and render)

Everything is written into the output folder's partial area and moved into place at the end
(`workspace.OutputFolder`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import colmap, video
from .depth import depth_names, depth_pngs_at, publish_maps
from .errors import ConfigError, ExportError
from .evaluation import plot_trajectories
from .runtime import in_order
from .workspace import write_json_atomic

SUMMARY = "summary.json"
MIN_POINT_ANGLE_DEG = 1.5  # points seen under a smaller triangulation angle are not written (COLMAP's mapper default)
MIN_POINT_SHARE = 0.5  # unless fewer than this share of the points would be left (little parallax: all are kept)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
IMAGE_SIZES = ("original", "working")
IMAGE_NAMES = ("auto", "source", "frame")
MAX_DOWNSCALES = 4  # images_16 at most
NERFSTUDIO_COLMAP = Path("colmap") / "sparse" / "0"  # ColmapDataParser's default colmap_path


@dataclass(frozen=True)
class ExportOptions:
    """What is written beside the model (`flowcam poses --image-size, --image-names, --downscales,
    --text, --dense-depth, --undistort`)."""

    image_size: str = "original"  # written images: "original" input size or "working" size
    image_names: str = "auto"  # "source" file names (image folders), "frame" numbers, or auto
    downscales: int = 3  # also images_2, images_4, … images_{2^n} (gsplat's and nerfstudio's defaults read them)
    text: bool = False  # also write the COLMAP model as text
    dense_depth: bool = False  # also write COLMAP dense depth maps (stereo/depth_maps/*.bin)
    undistort: bool = False  # also write undistorted images with a PINHOLE model (DIR/undistorted)

    def check(self) -> None:
        if not 0 <= self.downscales <= MAX_DOWNSCALES:
            raise ConfigError(f"--downscales {self.downscales}: choose 0 (none) to {MAX_DOWNSCALES}")
        for name, allowed in (("image_size", IMAGE_SIZES), ("image_names", IMAGE_NAMES)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"--{name.replace('_', '-')} {getattr(self, name)!r}: choose one of {', '.join(allowed)}")

    def written_size(self, working: tuple[int, int], original: tuple[int, int]) -> tuple[int, int]:
        """(width, height) of the written images and camera."""
        return tuple(working) if self.image_size == "working" else tuple(original)


def downscaled_sizes(size: tuple[int, int], downscales: int) -> dict[int, tuple[int, int]]:
    """factor -> (width, height) of images_{factor}: 2, 4, … 2^downscales, rounded down as
    ns-process-data and nerfstudio's ColmapDataParser do (a factor that leaves no pixel is left out)."""
    out = {}
    for n in range(1, downscales + 1):
        factor = 2 ** n
        if size[0] // factor >= 1 and size[1] // factor >= 1:
            out[factor] = (size[0] // factor, size[1] // factor)
    return out


def image_name(index: int) -> str:
    return f"frame_{index:06d}.png"


def image_names(indices: list[int], names: list[str], kind: str, mode: str = "auto") -> list[str]:
    """The written keyframe names: `frame` → frame_000123.png (the source frame number), `source`
    → the image file's own name (image folders; others stay png: frame_000123.tif → .png).
    `auto`: source names for image folders, frame numbers for videos."""
    if mode not in IMAGE_NAMES:
        raise ExportError(f"--image-names {mode!r}: choose auto, source or frame")
    if mode == "frame" or kind != "images":
        return [image_name(i) for i in indices]
    out = []
    for name in names:
        path = Path(name)
        out.append(path.name if path.suffix.lower() in IMAGE_SUFFIXES else f"{path.stem}.png")
    if len(set(n.lower() for n in out)) != len(out):  # e.g. a.tif and a.png both became a.png
        return [image_name(i) for i in indices]
    return out


def tum_lines(stamps: list[float], world_from_cam: np.ndarray, header: str) -> str:
    """TUM rows 'time tx ty tz qx qy qz qw' (camera-to-world)."""
    import torch

    from . import geometry

    quats = geometry.quat_xyzw_from_rotation(torch.from_numpy(world_from_cam[:, :3, :3])).numpy()
    rows = [f"# {header}", "# time tx ty tz qx qy qz qw (camera-to-world, OpenCV axes)"]
    for stamp, matrix, q in zip(stamps, world_from_cam, quats):
        t = matrix[:3, 3]
        time_text = f"{stamp:.6f}" if isinstance(stamp, float) else f"{stamp}"
        rows.append(f"{time_text} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    return "\n".join(rows) + "\n"


def trajectory_times(indices: list[int], timestamps: list[float | None], fps: float | None) -> tuple[list[float], str]:
    """Seconds for the TUM file: the container's presentation times, else index / fps; for image
    folders (no times) the frame number, said so in the header."""
    if all(t is not None for t in timestamps):
        return [float(t) for t in timestamps], "time = presentation time of the source frame, in seconds"
    if fps:
        return [i / fps for i in indices], f"time = source frame number / {fps:g} fps, in seconds"
    return [float(i) for i in indices], "time = source frame number (the input has no timestamps)"


def instant_ngp_frame(world_from_cam: np.ndarray, points: np.ndarray) -> dict:
    """instant-ngp's scene box for this scene: a point p of ours lies at p * scale + offset in
    its unit cube, whose box spans 0.5 ± aabb_scale / 2. The points' middle goes to the cube's
    centre, the bulk of them (90 %) inside the unit cube, and aabb_scale (a power of two) is big
    enough for 98 % of the points and every camera."""
    centres = world_from_cam[:, :3, 3]
    if len(points) < 10:
        points = centres
    middle = np.median(points, axis=0)
    spread = np.abs(points - middle).max(1)
    bulk = float(np.percentile(spread, 90)) or 1.0
    scale = 0.5 / bulk
    reach = max(float(np.percentile(spread, 98)), float(np.abs(centres - middle).max()))
    aabb = 2 ** math.ceil(math.log2(max(1.0, 2 * reach * scale * 1.05)))
    return {"aabb_scale": int(min(aabb, 128)), "scale": scale, "offset": (0.5 - scale * middle).tolist()}


def transforms_json(names: list[str], world_from_cam: np.ndarray, camera: dict, size: tuple[int, int],
                    depth_files: list[str] | None, points: np.ndarray, image_ids: list[int] | None = None) -> dict:
    """nerfstudio's transforms.json (also read by instant-ngp): OpenGL camera-to-world per frame;
    our world frame is the COLMAP model's, so applied_transform is the identity. depth_file_path
    points at 16-bit PNGs in thousandths of a scene unit (nerfstudio's default depth_unit_scale_factor)."""
    import torch

    from . import geometry

    opengl = geometry.opengl_from_opencv(torch.from_numpy(world_from_cam)).numpy()
    image_ids = image_ids or list(range(1, len(names) + 1))
    frames = []
    for i, (name, matrix) in enumerate(zip(names, opengl)):
        frame = {"file_path": f"images/{name}", "transform_matrix": matrix.tolist(), "colmap_im_id": image_ids[i]}
        if depth_files is not None:
            frame["depth_file_path"] = f"depth/{depth_files[i]}"
        frames.append(frame)
    return {
        "camera_model": "OPENCV",
        "fl_x": camera["fx"], "fl_y": camera["fy"], "cx": camera["cx"], "cy": camera["cy"],
        "w": int(size[0]), "h": int(size[1]),
        "camera_angle_x": 2 * math.atan(size[0] / (2 * camera["fx"])),  # for loaders that read only these
        "camera_angle_y": 2 * math.atan(size[1] / (2 * camera["fy"])),
        "k1": camera.get("k1", 0.0), "k2": camera.get("k2", 0.0), "p1": camera.get("p1", 0.0),
        "p2": camera.get("p2", 0.0),  # the real coefficients (zero for a pinhole camera)
        "applied_transform": np.eye(4)[:3].tolist(),
        "ply_file_path": "sparse_pc.ply",
        **instant_ngp_frame(world_from_cam, points),
        "frames": frames,
    }


def write_images(folder: Path, names: list[str], images, source_files: list[Path | None] | None, size_out,
                 on_image=None, downscales: int = 0) -> dict:
    """Keyframe images (an iterable of RGB uint8 in keyframe order) into folder/images, and
    downscaled into folder/images_2, … (`downscaled_sizes`), under the same names."""
    smaller = downscaled_sizes(size_out, downscales)
    for sub in ["images"] + [f"images_{f}" for f in smaller]:
        (folder / sub).mkdir(parents=True, exist_ok=True)
    def write(item) -> str:  # in a worker thread
        k, (name, image) = item
        if (image.shape[1], image.shape[0]) != tuple(size_out):
            image = video.resize(image, size_out)
        source = source_files[k] if source_files else None
        kind = video.write_keyframe_image(folder / "images" / name, image, source)
        for factor, size in smaller.items():
            video.write_image(folder / f"images_{factor}" / name, video.resize(image, size))
        return kind

    written, how = 0, {}
    for kind in in_order(write, enumerate(zip(names, images))):
        how[kind] = how.get(kind, 0) + 1
        written += 1
        if on_image is not None:
            on_image()
    if written != len(names):
        raise ExportError(f"wrote {written} of {len(names)} images: the input changed while reading it")
    return how


def write_dense_workspace(folder: Path, model_working, images, names: list[str], depth_folder: Path) -> int:
    """DIR/dense: COLMAP's dense workspace at the working size with our depth and normal maps
    (maps of a smaller --depth-size enlarged to it, nearest pixel), and COLMAP's stereo fusion of
    them (DIR/dense/fused.ply). Returns the fused points."""
    camera = model_working.cameras[1]
    size = (int(camera.width), int(camera.height))
    depth = [video.resize_nearest(np.load(depth_folder / depth_names(n)[0]), size) for n in names]
    return colmap.dense_workspace(model_working, list(images), names, depth, folder / "dense")


def write_scene(folder: Path, *, names: list[str], indices: list[int], times: tuple[list[float], str],
                model_working, size_out: tuple[int, int], world_from_cam: np.ndarray,
                pieces: list[list[int]] | None = None, options: ExportOptions = ExportOptions()) -> dict:
    """The COLMAP model (rescaled to the written size), PLY, transforms.json, trajectories and
    plot into `folder` (the images and depth maps are written by their own stages). A video that
    came apart (`pieces`: keyframe positions per model, largest first) gets one model per piece,
    sparse/0, sparse/1, …; the PLY, transforms.json, the trajectories and the plot are sparse/0's.
    Returns the written camera's parameters."""
    depth_files = [depth_names(n)[1] for n in names]
    width, height = size_out
    model = model_working
    camera = model.cameras[1]
    if (camera.width, camera.height) != (width, height):
        model = colmap.rescaled(model, size_out)
    pieces = pieces or [list(range(len(names)))]
    main = pieces[0]
    whole = len(pieces) == 1 and len(pieces[0]) == len(names)  # else some keyframes are in no model
    models = [model] if whole else [colmap.piece_model(model, piece) for piece in pieces]
    for n, piece_model in enumerate(models):
        colmap.write_model(piece_model, folder / "sparse" / str(n), text=options.text)
    link_nerfstudio_model(folder)
    model_main = models[0]
    colmap.write_ply(model_main, folder / "sparse_pc.ply")
    if options.undistort:  # a PINHOLE copy for consumers that need one (3D Gaussian Splatting)
        colmap.undistort(folder / "sparse" / "0", folder / "images", folder / "undistorted")
    points = np.array([p.xyz for p in model_main.points3D.values()]).reshape(-1, 3)
    written = colmap.camera_record(model.cameras[1])
    world = world_from_cam[main]
    write_json_atomic(folder / "transforms.json",
                      transforms_json([names[k] for k in main], world, written, size_out,
                                      [depth_files[k] for k in main], points, image_ids=[k + 1 for k in main]))
    stamps, header = times
    (folder / "trajectory.tum").write_text(tum_lines([stamps[k] for k in main], world, header))
    (folder / "trajectory_frames.tum").write_text(
        tum_lines([indices[k] for k in main], world, "time = source frame number (not seconds: see trajectory.tum)"))
    title = f"camera path ({len(main)} keyframes)" + (f", sparse/0 of {len(pieces)} models" if len(pieces) > 1 else "")
    plot_trajectories(world[:, :3, 3], None, folder / "trajectory.png", title=title, unit="scene units",
                      labels=("estimated camera centres", ""))
    return written


def _with_frames(names, indices, timestamps, world, pieces, model, frames, frame_names, scale):
    """The keyframes' lists, cameras (scene units), pieces and model with the registered frames
    merged in, in frame order."""
    if len(set(n.lower() for n in names) | set(n.lower() for n in frame_names)) != len(names) + len(frame_names):
        raise ExportError("two frames would be written under the same image name",
                          "pass --image-names frame (names from the frame numbers)")
    extra = frames.world_from_cam.copy()
    extra[:, :3, 3] *= scale
    entries = [(i, k, None) for k, i in enumerate(indices)] + [(i, None, n) for n, i in enumerate(frames.indices)]
    entries.sort(key=lambda e: e[0])
    position = {("k", k) if k is not None else ("f", n): p for p, (_, k, n) in enumerate(entries)}
    all_world = np.stack([world[k] if k is not None else extra[n] for _, k, n in entries])
    order = [(k + 1 if k is not None else None, names[k] if k is not None else frame_names[n],
              np.linalg.inv(all_world[p])) for p, (_, k, n) in enumerate(entries)]
    merged_pieces = []
    for number, piece in enumerate(pieces):
        members = [position[("k", k)] for k in piece] + [position[("f", n)] for n, p in enumerate(frames.piece)
                                                         if p == number]
        merged_pieces.append(sorted(members))
    return ([o[1] for o in order], [e[0] for e in entries],
            [timestamps[k] if k is not None else frames.timestamps[n] for _, k, n in entries],
            all_world, merged_pieces, colmap.with_images(model, order))


def _written_at(path: Path, size: tuple[int, int]) -> np.ndarray:
    """A written image read back at `size` (a registered frame's, for the dense workspace)."""
    image = video.read_image(path)
    if image is None:
        raise ExportError(f"cannot read back {path.name}, just written", "rerun with --overwrite")
    return video.resize(image, size)


def link_nerfstudio_model(folder: Path) -> str:
    """folder/colmap/sparse/0, where nerfstudio's ColmapDataParser looks by default: a relative
    link to sparse/0 (it moves with the folder), or a copy where the file system makes no links.
    Returns "link" or "copy"."""
    import os
    import shutil

    target = folder / NERFSTUDIO_COLMAP
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.symlink(os.path.relpath(folder / "sparse" / "0", target.parent), target, target_is_directory=True)
        return "link"
    except (OSError, NotImplementedError):  # Windows without the privilege, some network file systems
        shutil.copytree(folder / "sparse" / "0", target)
        return "copy"


def write_summary(folder: Path, summary: dict) -> None:
    """summary.json, written to a temporary file and renamed (never half-written)."""
    write_json_atomic(folder / SUMMARY, summary)


def export_scene(folder: Path, keyframes, names: list[str], reconstruction, maps, size_out: tuple[int, int],
                 options: ExportOptions, reporter, images=None, source_files: list[Path] | None = None,
                 frames=None, frame_names: list[str] | None = None) -> dict:
    """The stage, into `folder` (the run's partial result): the images (`images`, an iterable of RGB
    images in frame order; None: already there), the model in scene units (points seen under less
    than MIN_POINT_ANGLE_DEG of triangulation angle left out, unless under MIN_POINT_SHARE would
    be left), transforms.json, the trajectories, and COLMAP's dense workspace with
    `options.dense_depth`. With `frames` (a `frames.FrameSet`, named `frame_names`), its frames
    join the keyframes in frame order: in the model (images without keypoints), transforms.json,
    the trajectories, the images and the dense workspace. Returns what summary.json records of it."""
    world = reconstruction.world_from_cam.copy()
    world[:, :3, 3] *= maps.scene_scale
    model, left_out = colmap.without_low_angle_points(colmap.scaled(reconstruction.model(), maps.scene_scale),
                                                      MIN_POINT_ANGLE_DEG, MIN_POINT_SHARE)
    indices, timestamps, pieces = list(keyframes.indices), list(keyframes.timestamps), reconstruction.pieces
    keyframe_of = {name: k for k, name in enumerate(names)}
    if frames is not None and len(frames):
        names, indices, timestamps, world, pieces, model = _with_frames(
            names, indices, timestamps, world, pieces, model, frames, frame_names, maps.scene_scale)
    record: dict = {"points_written": {
        "points3D": model.num_points3D(), "left_out": left_out, "min_angle_deg": MIN_POINT_ANGLE_DEG,
        "rule": f"points whose observing rays meet at under {MIN_POINT_ANGLE_DEG:g}° are left out (their "
                f"depth is hardly determined), unless under {100 * MIN_POINT_SHARE:.0f} % would be left"}}
    with reporter.stage("export", total=len(names)) as advance:
        how = None if images is None else write_images(folder, names, images, source_files, size_out,
                                                       on_image=lambda: advance(1), downscales=options.downscales)
        written = write_scene(
            folder, names=names, indices=indices,
            times=trajectory_times(indices, timestamps, keyframes.source.get("fps")),
            model_working=model, size_out=size_out, world_from_cam=world, pieces=pieces, options=options)
        for stage_maps in (maps.folder, frames.folder if frames is not None else None):  # from the stages' folders
            publish_maps(stage_maps, folder / "depth")
        depth_pngs_at(folder / "depth", names, size_out)  # the PNGs a consumer reads beside the images, at their size
        if images is None:  # (already there: the stage's count is of the scene written for them)
            advance(len(names))
        if options.dense_depth:  # of sparse/0
            main = pieces[0]
            shown = [names[k] for k in main]
            images_working = (keyframes.images[keyframe_of[n]] if n in keyframe_of else  # a registered frame
                              _written_at(folder / "images" / n, tuple(keyframes.working_size)) for n in shown)
            record["dense_workspace"] = {"folder": "dense", "fused_points": write_dense_workspace(
                folder, colmap.piece_model(model, main) if len(main) < len(names) else model,
                images_working, shown, folder / "depth")}
    record["intrinsics_written"] = written
    record["consumer_layout"] = {
        "nerfstudio_colmap_path": f"{NERFSTUDIO_COLMAP.as_posix()} "
                                  f"({'link to' if (folder / NERFSTUDIO_COLMAP).is_symlink() else 'copy of'} sparse/0)",
        "downscaled_images": {f"images_{f}": list(s) for f, s in downscaled_sizes(size_out, MAX_DOWNSCALES).items()
                              if (folder / f"images_{f}").is_dir()},
        "depth_png_size": list(size_out)}
    if how is not None:
        record["images_written"] = how
    return record
