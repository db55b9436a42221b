"""Writing an output folder (DESIGN §4), atomically.

    DIR/images/frame_000123.png             keyframes, named by source frame number
    DIR/sparse/0/{cameras,images,points3D}.bin  COLMAP model (+ .txt with --text)
    DIR/depth/frame_000123.npy              float32 z-depth, model units, 0 = invalid
    DIR/depth/frame_000123.png              colour preview (not data)
    DIR/stereo/depth_maps/*.geometric.bin   COLMAP dense depth (with --dense-depth)
    DIR/sparse_pc.ply                       the sparse points (nerfstudio's ply_file_path)
    DIR/transforms.json                     nerfstudio: OpenGL camera-to-world
    DIR/trajectory.tum                      camera-to-world, index = source frame number
    DIR/trajectory.png                      the path, for a person
    DIR/summary.json                        settings, frames, intrinsics, timings, warnings
    DIR/cache/                              what `finetune` and `render` reuse (flow, keyframes)

Everything is written into a temporary folder beside DIR and renamed at the end, so an
interrupted run never leaves a half-written folder that looks complete, and an existing DIR is
only replaced (with --overwrite) once the new result is whole.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from . import colmap, geometry, video
from .errors import ExportError
from .evaluation import plot_trajectories

SUMMARY = "summary.json"


def image_name(index: int) -> str:
    return f"frame_{index:06d}.png"


def check_output(out: Path, overwrite: bool, marker: str = SUMMARY) -> None:
    """Refuse a non-empty DIR unless --overwrite, and never replace a folder flowcam did not
    write (one without its `marker` file)."""
    if out.exists() and not out.is_dir():
        raise ExportError(f"output {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise ExportError(f"output folder {out} is not empty", "choose another --out or pass --overwrite")
        if not (out / marker).is_file():
            raise ExportError(
                f"{out} was not written by flowcam (no {marker}); refusing to replace it even with --overwrite",
                "choose another --out",
            )


class AtomicFolder:
    """A temporary folder beside `out` that becomes `out` on `commit()`; removed on failure."""

    def __init__(self, out: Path, overwrite: bool, marker: str = SUMMARY):
        check_output(out, overwrite, marker)
        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))

    def commit(self) -> None:
        backup = None
        if self.out.exists():
            backup = self.out.with_name(f".{self.out.name}.old-{self.path.name.rsplit('-', 1)[-1]}")
            self.out.rename(backup)
        try:
            self.path.rename(self.out)
        except OSError:
            if backup is not None:
                backup.rename(self.out)
            raise
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)

    def discard(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> AtomicFolder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.discard()


def write_colmap_depth(path: Path, depth: np.ndarray) -> None:
    """COLMAP's dense depth-map format: a text header 'width&height&channels&', then float32
    values row by row (COLMAP's Mat<float> layout)."""
    height, width = depth.shape
    with open(path, "wb") as f:
        f.write(f"{width}&{height}&1&".encode())
        f.write(np.ascontiguousarray(depth, np.float32).tobytes())


def tum_lines(indices: list[int], world_from_cam: np.ndarray) -> str:
    """TUM rows 'index tx ty tz qx qy qz qw' (camera-to-world)."""
    quats = geometry.quat_xyzw_from_rotation(torch.from_numpy(world_from_cam[:, :3, :3])).numpy()
    rows = ["# index tx ty tz qx qy qz qw (camera-to-world, OpenCV axes; index = source frame number)"]
    for index, matrix, q in zip(indices, world_from_cam, quats):
        t = matrix[:3, 3]
        rows.append(f"{index} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    return "\n".join(rows) + "\n"


def transforms_json(names: list[str], world_from_cam: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int],
                    depth_names: list[str] | None) -> dict:
    """nerfstudio's transforms.json: OpenGL camera-to-world per frame; our world frame is the
    COLMAP model's, so applied_transform is the identity."""
    opengl = geometry.opengl_from_opencv(torch.from_numpy(world_from_cam)).numpy()
    frames = []
    for i, (name, matrix) in enumerate(zip(names, opengl)):
        frame = {"file_path": f"images/{name}", "transform_matrix": matrix.tolist(), "colmap_im_id": i + 1}
        if depth_names is not None:
            frame["depth_file_path"] = f"depth/{depth_names[i]}"
        frames.append(frame)
    return {
        "camera_model": "OPENCV",
        "fl_x": float(intrinsics[0, 0]),
        "fl_y": float(intrinsics[1, 1]),
        "cx": float(intrinsics[0, 2]),
        "cy": float(intrinsics[1, 2]),
        "w": int(size[0]),
        "h": int(size[1]),
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "applied_transform": np.eye(4)[:3].tolist(),
        "ply_file_path": "sparse_pc.ply",
        "frames": frames,
    }


def write_scene(folder: Path, *, indices: list[int], images_out, size_out: tuple[int, int], working_size: tuple[int, int],
                world_from_cam: np.ndarray, reconstruction, depth: np.ndarray, text: bool, dense_depth: bool,
                on_image=None) -> dict:
    """Write images, COLMAP model, depth, transforms.json, trajectory files into `folder`.

    images_out: an iterable of (height, width, 3) uint8 images at size_out, in keyframe order;
    reconstruction at working size (rescaled here to size_out); depth (frame, h, w) at working
    size. Returns the file counts for the summary."""
    names = [image_name(i) for i in indices]
    (folder / "images").mkdir(parents=True, exist_ok=True)
    written = 0
    for name, image in zip(names, images_out):
        if (image.shape[1], image.shape[0]) != tuple(size_out):
            image = video.resize(image, size_out)
        video.write_image(folder / "images" / name, image)
        written += 1
        if on_image is not None:
            on_image()
    if written != len(names):
        raise ExportError(f"wrote {written} of {len(names)} images: the input changed while reading it")

    model = reconstruction if tuple(size_out) == tuple(working_size) else colmap.rescaled(reconstruction, size_out)
    colmap.write_model(model, folder / "sparse" / "0", text=text)
    colmap.write_ply(model, folder / "sparse_pc.ply")
    _, intrinsics_out, _, _ = colmap.read_model(model, len(names))

    (folder / "depth").mkdir()
    depth_names = [n.replace(".png", ".npy") for n in names]
    for name, npy, d in zip(names, depth_names, depth):
        np.save(folder / "depth" / npy, d.astype(np.float32))
        video.write_image(folder / "depth" / name, video.colorize_depth(d))
    if dense_depth:
        dense = folder / "stereo" / "depth_maps"
        dense.mkdir(parents=True)
        for name, d in zip(names, depth):
            resized = d if tuple(size_out) == tuple(working_size) else video.resize_nearest(d, size_out)
            write_colmap_depth(dense / f"{name}.geometric.bin", resized)

    (folder / "transforms.json").write_text(
        json.dumps(transforms_json(names, world_from_cam, intrinsics_out, size_out, depth_names), indent=2)
    )
    (folder / "trajectory.tum").write_text(tum_lines(indices, world_from_cam))
    centres = world_from_cam[:, :3, 3]
    plot_trajectories(centres, None, folder / "trajectory.png", title=f"camera path ({len(names)} keyframes)",
                      unit="model units", labels=("estimated camera centres", ""))
    return {"images": written, "intrinsics_written": intrinsics_out}


def write_summary(folder: Path, summary: dict) -> None:
    """summary.json, written to a temporary file and renamed (never half-written)."""
    write_summary_as(folder, SUMMARY, summary)


def write_summary_as(folder: Path, name: str, summary: dict) -> None:
    tmp = folder / f".{name}.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=_json_default))
    tmp.replace(folder / name)


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value)}")
