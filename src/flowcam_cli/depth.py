"""Stage 6, depth maps at the working size, in the scene's units.

Each keyframe's depth is the network's rendered depth, upsampled by normalised interpolation
(invalid pixels never pull valid ones towards 0) and scaled so that its median agrees with the
refined sparse points seen in that keyframe.

The scene unit is chosen here: poses, points and depth are all multiplied by `scene_scale` so
that the 99th percentile of the depth is DEPTH_UNIT_TARGET units. Then depth in thousandths of a
unit fits a 16-bit PNG (up to 65.5 units) with 1 % precision down to 0.1 unit, which is what
nerfstudio reads by default (`depth_unit_scale_factor` 1e-3).

Written per keyframe into the output's depth/ folder: NAME.npy (float32 z-depth, 0 = invalid),
NAME.png (uint16, thousandths of a unit, 0 = invalid) and preview/NAME.png (colours, not data).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import video

VERSION = 1
DEPTH_UNIT_TARGET = 20.0  # the 99th percentile of the depth, in scene units
PNG_UNIT = 1e-3  # a 16-bit depth PNG counts thousandths of a scene unit


def depth_names(image_name: str) -> tuple[str, str, str]:
    """The files of one keyframe's depth: data (.npy), 16-bit PNG and colour preview."""
    stem = Path(image_name).stem
    return f"{stem}.npy", f"{stem}.png", f"preview/{stem}.png"


def upsample_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(hd, wd) → (height, width) by normalised bilinear interpolation: valid (> 0) pixels are
    averaged among themselves, so invalid ones never pull depths towards 0 at object borders;
    pixels with less than half valid support stay 0 (invalid)."""
    valid = (depth > 0).astype(np.float32)
    weight = video.resize(valid, size)
    total = video.resize(depth * valid, size)
    return np.where(weight > 0.5, total / np.maximum(weight, 1e-6), 0.0).astype(np.float32)


def point_scale(depth: np.ndarray, xy: np.ndarray, z_points: np.ndarray, size: tuple[int, int]) -> float:
    """The factor that makes a depth map (any resolution covering an image of `size`) agree with
    points seen at pixels xy at depths z_points (median ratio; 1 with fewer than 5 points)."""
    hd, wd = depth.shape
    col = np.clip((xy[:, 0] * wd / size[0]).astype(int), 0, wd - 1)
    row = np.clip((xy[:, 1] * hd / size[1]).astype(int), 0, hd - 1)
    z_map = depth[row, col]
    ok = (z_map > 0) & (z_points > 0)
    return float(np.median(z_points[ok] / z_map[ok])) if ok.sum() >= 5 else 1.0


def choose_scene_scale(depths: list[np.ndarray]) -> float:
    """The factor that puts the 99th percentile of all valid depth at DEPTH_UNIT_TARGET units."""
    valid = np.concatenate([d[d > 0].ravel() for d in depths]) if depths else np.zeros(0)
    if not len(valid):
        return 1.0
    high = float(np.percentile(valid, 99))
    return DEPTH_UNIT_TARGET / high if high > 0 else 1.0


@dataclass
class DepthMaps:
    scene_scale: float  # scene units per reconstruction unit
    point_scale_per_frame: list[float]
    names: list[str]  # image names, in keyframe order
    stats: dict = field(default_factory=dict)


def write_depth(depth_low: np.ndarray, observations: list[tuple[np.ndarray, np.ndarray]], size: tuple[int, int],
                image_names: list[str], out: Path, *, rescale_to_points: bool, reporter) -> DepthMaps:
    """The stage: every keyframe's depth map (see the module docstring) into `out`."""
    factors = [point_scale(d, xy, z, size) if rescale_to_points else 1.0
               for d, (xy, z) in zip(depth_low, observations)]
    scene_scale = choose_scene_scale([d * f for d, f in zip(depth_low, factors)])
    (out / "preview").mkdir(parents=True, exist_ok=True)
    clipped = 0
    with reporter.stage("depth", total=len(image_names)) as advance:
        for name, low, factor in zip(image_names, depth_low, factors):
            depth = upsample_depth(low, size) * (factor * scene_scale)
            data, png, preview = depth_names(name)
            np.save(out / data, depth.astype(np.float32))
            millis = np.round(depth / PNG_UNIT)
            clipped += int((millis > 65535).sum())
            video.write_image(out / png, np.where(millis > 65535, 0, millis).astype(np.uint16))
            video.write_image(out / preview, video.colorize_depth(depth))
            advance(1)
    return DepthMaps(scene_scale, factors, list(image_names),
                     {"method": "network depth, scaled per frame to the sparse points" if rescale_to_points
                      else "network depth", "png_unit": PNG_UNIT, "png_clipped_pixels": clipped})
