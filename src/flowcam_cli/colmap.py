"""COLMAP models through pycolmap (this module is pycolmap's one home in the project).

COLMAP stores each image's ``cam_from_world`` (world-to-camera, OpenCV axes); this module hands
out our canonical ``world_from_cam``. Image ids are not frame order: images are keyed by their
source frame number, the last run of digits in the file stem (``frame_000123.png`` -> 123).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pycolmap

from flowcam_cli.errors import InputError


def frame_index_from_name(name: str) -> int:
    """Source frame number of an image: the last run of digits in its file stem."""
    runs = re.findall(r"\d+", Path(name).stem)
    if not runs:
        raise InputError(f"image name {name!r} carries no frame number",
                         hint="name images by their source frame number, e.g. frame_000123.png")
    return int(runs[-1])


def read_world_from_cam(model_dir: str | Path) -> dict[int, np.ndarray]:
    """Registered images of a COLMAP model folder -> {frame number: world_from_cam (4, 4)}."""
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError) as err:
        raise InputError(f"cannot read a COLMAP model from {model_dir}: {err}",
                         hint="expected cameras, images (and points3D) as .bin or .txt") from err
    world_from_cam: dict[int, np.ndarray] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        frame = frame_index_from_name(image.name)
        if frame in world_from_cam:
            raise InputError(f"two images in {model_dir} carry frame number {frame}",
                             hint="image names must be unique by their last number")
        matrix = np.eye(4)
        matrix[:3] = image.cam_from_world().inverse().matrix()
        world_from_cam[frame] = matrix
    return world_from_cam
