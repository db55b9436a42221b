"""Stage 6, depth maps at the working size (or smaller, `--depth-size`: a map pixel then takes
the mean flow of the working pixels it covers), in the scene's units: dense multi-view depth
from the refined cameras, filled with the network's depth where geometry cannot tell.

For each keyframe, every pixel is triangulated along its ray from its optical flow to up to
NEIGHBOURS keyframes on each side (flow chained through the keyframes between, both directions,
forward-backward consistent only), by linear least squares in its depth, with the refined
cameras (undistorted). A pixel's depth counts as measured where it reprojects within
MAX_REPROJECTION_PX into at least one neighbour under a triangulation angle of MIN_ANGLE_DEG,
and where the neighbours' own measured depth agrees with it (COLMAP's geometric consistency:
the point moved into a neighbour must land at that neighbour's depth within CONSISTENCY, or
within CONSISTENCY_SIGMAS times the two depths' predicted errors combined where that is more,
up to CONFIDENT_ERROR), and within the depth range of the keyframe's own sparse points (their
POINT_QUANTILES) widened POINT_RANGE times either way (`within_point_range`: where the camera
hardly moved, a few stray pixels measured near the camera once set the scale of a whole map's
fill). The consistency check, not the angle, is what rejects ill-conditioned depth: pixels of
small angle that pass it are still far better triangulated than the network fills them in, so
the angle floor is only a guard against degenerate rays; a poorly conditioned depth lowers the
confidence instead.
Where it is not measured (little parallax, occlusion, no texture, a single view), the network's
depth fills in, scaled to the measured pixels of that keyframe around it (a scale per cell of a
coarse grid, `network_fill`) — never the other way round.

Each keyframe gets a confidence in [0, 1]. A measured pixel's is the relative depth error its
triangulation predicts — the keyframe's flow noise (estimated from its own reprojection
residuals) over how far the pixel's reprojections move per unit of relative depth — mapped so
that CONFIDENT (0.5) falls at CONFIDENT_ERROR, lowered where some of the neighbours that measured
it disagree (`pixel_confidence`); FILL_CONFIDENCE for filled pixels; either lowered by
EDGE_CONFIDENCE near a depth discontinuity (`depth_edges`: occlusion borders, where flow blends
the two surfaces); 0 where there is no depth.

The scene unit is chosen here: poses, points and depth are all multiplied by `scene_scale` so
that the 99th percentile of the depth is DEPTH_UNIT_TARGET units. Then depth in thousandths of a
unit fits a 16-bit PNG (up to 65.5 units) with 1 % precision down to 0.1 unit, which is what
nerfstudio reads by default (`depth_unit_scale_factor` 1e-3).

Written per keyframe into the stage's own folder (work/depth/maps, so that a run with other
export options reuses them): STEM.npy (float32 z-depth, 0 = invalid), STEM.confidence.png
(uint8, confidence × 255) and preview/STEM.png (colours, not data). The export links them into
the output's depth/ folder (`publish_maps`), adds STEM.png (uint16, thousandths of a unit, 0 =
invalid) at the written images' size and writes the confidence PNG again at that size where it
differs (`depth_pngs_at`).

The module is longer than most: the triangulation, the cross-view check, the fill and the
confidence share their constants and one sliding window of keyframes, and stay together.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import video
from .errors import ConfigError, InputError
from .workspace import read_record, tuning, write_json_atomic

VERSION = 9  # 3: the network's depth scaled locally where it fills in; 4: measured from 0.5° of triangulation angle;
# 5: from 0.02°, confidence lowered at depth edges; 6: confidence from the predicted depth error; 7: 4 neighbours a side
# 8: measured only within the depth range of the keyframe's own sparse points (their 1st-99th percentiles)
# 9: the maps in the stage's folder (MAPS), linked into the export
MAPS = "maps"  # the keyframes' maps, inside the stage's folder (work/depth/maps)
DEPTH_UNIT_TARGET = 20.0  # the 99th percentile of the depth, in scene units
PNG_UNIT = 1e-3  # a 16-bit depth PNG counts thousandths of a scene unit
NEIGHBOURS = 4  # keyframes on each side the flow is chained to
MIN_ANGLE_DEG = 0.02  # below, a triangulated depth is too ill-conditioned to count as measured (at 640 px, its
# reprojection moves by about 0.1 px when its depth doubles: no flow resolves that)
CONFIDENT_ERROR = 0.04  # the relative depth error the flow's noise predicts where the confidence is CONFIDENT
AGREE_WEIGHT = 0.5  # a measured pixel none of its checking neighbours agrees with keeps 1 - this of its confidence
MIN_FLOW_NOISE_PX = 0.05  # the least flow error a keyframe's residuals may claim
MAX_REPROJECTION_PX = 1.5
TRIANGULATION_CHUNK = 32768  # pixels triangulated at a time
CONSISTENCY = 0.02  # relative depth difference a neighbour's measured depth may have, or
CONSISTENCY_SIGMAS = 2.0  # this many times the two depths' predicted errors combined, up to CONFIDENT_ERROR
FILL_CONFIDENCE = 0.2
CONFIDENT = 0.5  # the confidence from which a pixel counts as confident (summary.json's confident_share, the benchmark)
EDGE_SPAN = 2  # px: a depth edge is a step of EDGE_STEP in log depth across 2 * EDGE_SPAN pixels
EDGE_STEP = 0.15
EDGE_CONFIDENCE = 0.25  # the confidence within EDGE_SPAN of a depth edge is multiplied by this
SCALE_ROWS = 24  # the network's depth is scaled to the measured depth on a grid of this many rows
MIN_CELL_PIXELS = 20  # measured pixels a grid cell needs for a scale of its own
MIN_CELL_SIZE = 8  # px: fewer rows on small images
POINT_RANGE = 2.0  # a measured depth under 1/this of the keyframe's near sparse points or over this x its far ones
# is not measured (a few hundred bogus pixels where the camera hardly moved once scaled a whole map 100x off)
POINT_QUANTILES = (0.01, 0.99)  # near and far: these quantiles of the points' depths (COLMAP's stereo depth range)
MIN_RANGE_POINTS = 5  # sparse points a keyframe needs for that range (as `point_scale`)


DEPTH_METHODS = ("dense", "network")


@dataclass(frozen=True)
class DepthOptions:
    """How the depth maps are made (`flowcam poses --depth-method, --depth-size`)."""

    depth_method: str = "dense"  # "dense": multi-view depth from the refined cameras; "network": its depth, scaled
    depth_size: int = 0  # long side of the written depth maps (0: the working size; never larger)
    neighbours: int = tuning(NEIGHBOURS)
    min_angle_deg: float = tuning(MIN_ANGLE_DEG)

    def check(self) -> None:
        if self.depth_method not in DEPTH_METHODS:
            raise ConfigError(f"--depth-method {self.depth_method!r}: choose one of {', '.join(DEPTH_METHODS)}")
        if self.depth_size != 0 and self.depth_size < 16:
            raise ConfigError(f"--depth-size {self.depth_size}: at least 16 (0: the working size)")


def depth_names(image_name: str) -> tuple[str, str, str, str]:
    """The files of one keyframe's depth: data (.npy), 16-bit PNG, confidence PNG, colour preview."""
    stem = Path(image_name).stem
    return f"{stem}.npy", f"{stem}.png", f"{stem}.confidence.png", f"preview/{stem}.png"


def map_size(working_size: tuple[int, int], long_side: int = 0) -> tuple[int, int]:
    """(width, height) of the depth maps: the working size, or smaller with `long_side` pixels on
    its long side (0, or at least the working size's: the working size; the aspect ratio kept)."""
    width, height = working_size
    return tuple(int(v) for v in video.working_size(width, height, long_side or None))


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


# -- dense multi-view depth -------------------------------------------------------------------


def _compose(flow_ab: np.ndarray, valid_ab: np.ndarray, flow_bc: np.ndarray,
             valid_bc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flow a → c through b, and where both steps are consistent."""
    from .flow import warp

    moved = warp(np.concatenate([flow_bc, valid_bc[..., None].astype(np.float32)], -1),
                 np.asarray(flow_ab, np.float32))
    return flow_ab + moved[..., :2], valid_ab & (moved[..., 2] > 0.999)


_GRIDS: dict = {}


def _grid(shape: tuple[int, int]) -> np.ndarray:
    """Pixel centres (height * width, 2) of an image of shape (height, width)."""
    if shape not in _GRIDS:
        height, width = shape
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
        _GRIDS.clear()
        _GRIDS[shape] = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
    return _GRIDS[shape]


def neighbour_flows(flows, frame: int, frames: int, neighbours: int = NEIGHBOURS,
                    piece: np.ndarray | None = None) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(neighbour, flow frame → neighbour (h, w, 2), valid (h, w)) for up to `neighbours`
    keyframes on each side, chaining consecutive flows (`flows.one_way`: a `FlowSet` or a
    `OneWayCache` of one); with `piece` (frame,), the model each keyframe belongs to, only
    through keyframes of the frame's own model (the cameras of two models are not in one frame)."""
    same = (lambda j: True) if piece is None else (lambda j: piece[j] == piece[frame])
    out = []
    flow = valid = None
    for k in range(frame, min(frames - 1, frame + neighbours)):  # forwards
        if not same(k + 1):
            break
        f, v = flows.one_way(k)
        flow, valid = (f, v) if flow is None else _compose(flow, valid, f, v)
        out.append((k + 1, flow, valid))
    flow = valid = None
    for k in range(frame - 1, max(-1, frame - 1 - neighbours), -1):  # backwards: pair k joins k and k + 1
        if not same(k):
            break
        f, v = flows.one_way(k, backward=True)
        flow, valid = (f, v) if flow is None else _compose(flow, valid, f, v)
        out.append((k, flow, valid))
    return out


class OneWayCache:
    """A `FlowSet`'s `one_way` flows, each read from disk once while the last `size` read are
    kept (the keyframes of a sliding window chain the same pairs); safe across threads."""

    def __init__(self, flows, size: int):
        import threading
        from collections import OrderedDict

        self.flows, self.size, self.kept, self.lock = flows, size, OrderedDict(), threading.Lock()

    def one_way(self, i: int, backward: bool = False) -> tuple[np.ndarray, np.ndarray]:
        key = (i, backward)
        with self.lock:
            if key in self.kept:
                self.kept.move_to_end(key)
                return self.kept[key]
        value = self.flows.one_way(i, backward)
        with self.lock:
            self.kept[key] = value
            while len(self.kept) > self.size:
                self.kept.popitem(last=False)
        return value


class Triangulation(NamedTuple):
    """Per pixel of a keyframe (n,): what `triangulate_pixels` found."""

    z: np.ndarray  # depth along the ray (0: none)
    angle: np.ndarray  # the best triangulation angle, degrees
    agree: np.ndarray  # neighbours it reprojects into within MAX_REPROJECTION_PX
    sensitivity: np.ndarray  # px: how far its reprojections move, in all, per unit of relative depth
    residual: np.ndarray  # px²: its squared reprojection residuals, summed over those neighbours


def triangulate_pixels(rays: np.ndarray, matched: list[np.ndarray], neighbours_from_cam: list[np.ndarray],
                       k: np.ndarray, valid: list[np.ndarray], chunk: int = TRIANGULATION_CHUNK) -> Triangulation:
    """Depth along each ray (n, 3: z = 1 directions in the keyframe's camera) from its matched
    pixels (n, 2) in the neighbours (cam_j_from_cam (4, 4) each; pinhole K), by least squares
    over the neighbours where `valid`, with what conditions it (`Triangulation`): over the
    neighbours it reprojects into within MAX_REPROJECTION_PX, the root of the summed squared
    motion of its reprojection per unit of log depth (a flow error of s px then moves the depth
    by about s / sensitivity of itself) and the summed squared residuals. Pixels are independent:
    they are worked through `chunk` at a time, which keeps the temporaries in the cores' caches."""
    parts = [_triangulate(rays[s:s + chunk], [q[s:s + chunk] for q in matched], neighbours_from_cam, k,
                          [ok[s:s + chunk] for ok in valid]) for s in range(0, max(len(rays), 1), chunk)]
    if len(parts) == 1:
        return parts[0]
    return Triangulation(*(np.concatenate(column) for column in zip(*parts)))


def _triangulate(rays: np.ndarray, matched: list[np.ndarray], neighbours_from_cam: list[np.ndarray],
                 k: np.ndarray, valid: list[np.ndarray]) -> Triangulation:
    """`triangulate_pixels` on one chunk of pixels (coordinates as rows: each a contiguous array)."""
    n = len(rays)
    rows = np.ascontiguousarray(rays.T)  # (3, n)
    a_sum = np.zeros(n)
    b_sum = np.zeros(n)
    directions, pixels = [], []
    for q, pose, ok in zip(matched, neighbours_from_cam, valid):
        rot, t = pose[:3, :3], pose[:3, 3]
        projected_dir = (k @ rot) @ rows  # (3, n): K R r; the point at depth z projects to z K R r + K t
        qx, qy = q.T.copy()
        directions.append(projected_dir)
        pixels.append((qx, qy))
        kt = k @ t
        for axis, coordinate in ((0, qx), (1, qy)):
            a = coordinate * projected_dir[2] - projected_dir[axis]
            b = coordinate * kt[2] - kt[axis]
            a_sum += np.where(ok, a * a, 0.0)
            b_sum += np.where(ok, a * b, 0.0)
    z = np.where(a_sum > 1e-12, -b_sum / np.maximum(a_sum, 1e-12), 0.0)
    cos_best = np.ones(n)  # |cos| of the widest triangulation angle so far (1: none)
    agree = np.zeros(n, np.int64)
    sensitivity, residual = np.zeros(n), np.zeros(n)
    points = rows * z
    length2 = points[0] * points[0] + points[1] * points[1] + points[2] * points[2]
    for (qx, qy), pose, ok, projected_dir in zip(pixels, neighbours_from_cam, valid, directions):
        moved = projected_dir * z  # d(projection) / d(log z)
        projection = moved + (k @ pose[:3, 3])[:, None]
        front = projection[2] > 1e-9
        w = np.where(front, projection[2], 1.0)
        u, v = projection[0] / w, projection[1] / w
        squared = (u - qx) ** 2 + (v - qy) ** 2
        fits = ok & front & (squared <= MAX_REPROJECTION_PX ** 2)
        du, dv = (moved[0] - u * moved[2]) / w, (moved[1] - v * moved[2]) / w
        sensitivity += np.where(fits, du * du + dv * dv, 0.0)
        residual += np.where(fits, squared, 0.0)
        centre = -pose[:3, :3].T @ pose[:3, 3]  # the neighbour's centre in this camera
        along = centre @ points  # cos of the angle between p and c - p, without forming c - p
        cos = (along - length2) / (np.sqrt(length2 * np.maximum(centre @ centre - 2 * along + length2, 0)) + 1e-12)
        cos_best = np.where(fits, np.minimum(cos_best, np.abs(cos)), cos_best)  # the acute angle between the rays
        agree += fits
    angle = np.degrees(np.arccos(np.minimum(cos_best, 1.0)))
    z = np.where(z > 0, z, 0.0)
    return Triangulation(z, angle, agree, np.sqrt(sensitivity), residual)


def flow_noise_px(found: Triangulation, measured: np.ndarray) -> float:
    """The flow's error in one keyframe, estimated from its measured pixels' reprojection
    residuals: a pixel seen in m neighbours fits 2m coordinates with one depth, so its summed
    squared residual has 2m - 1 degrees of freedom (at least MIN_FLOW_NOISE_PX)."""
    if not measured.any():
        return MIN_FLOW_NOISE_PX
    dof = np.maximum(2 * found.agree[measured] - 1, 1).sum()
    return max(float(np.sqrt(found.residual[measured].sum() / dof)), MIN_FLOW_NOISE_PX)


def predicted_error(found: Triangulation, measured: np.ndarray) -> np.ndarray:
    """(n,): the relative depth error the keyframe's flow noise predicts for each pixel (the
    noise over its sensitivity; infinite where it has none)."""
    noise = flow_noise_px(found, measured)
    return np.where(found.sensitivity > 0, noise / np.maximum(found.sensitivity, 1e-12), np.inf)


def pixel_confidence(error: np.ndarray, consistent: np.ndarray, checked: np.ndarray) -> np.ndarray:
    """(n,) in [0, 1] for measured pixels: 1 / (1 + (e / CONFIDENT_ERROR)²) of the relative
    depth error e the flow's noise predicts (`predicted_error`), so CONFIDENT (0.5) falls
    where that error is CONFIDENT_ERROR; times 1 - AGREE_WEIGHT x the share of the checking
    neighbours (`checked`: those whose own measured depth was there) that disagree with it
    (`consistent`: those that agree). On the synthetic clips the pixels' actual error falls
    steadily with this confidence (benchmarks/README.md, "Confident pixels")."""
    agreeing = consistent / np.maximum(checked, 1)
    return (1 - AGREE_WEIGHT + AGREE_WEIGHT * agreeing) / (1.0 + (error / CONFIDENT_ERROR) ** 2)


@dataclass
class DepthMaps:
    """The stage's result: the maps themselves are in `folder` (work/depth/maps), this record (in
    work/depth/depth.json) says how they relate to the reconstruction."""

    scene_scale: float  # scene units per reconstruction unit
    point_scale_per_frame: list[float]  # network depth → reconstruction units, per keyframe
    names: list[str]  # image names, in keyframe order
    stats: dict = field(default_factory=dict)
    size: list[int] = field(default_factory=list)  # (width, height) of the maps; empty: the working size
    folder: Path | None = field(default=None, repr=False)  # the maps' folder; None: already in the export's depth/

    def save(self, folder: Path) -> None:
        """The record (not the maps' folder: the work area moves when the result is committed)."""
        write_json_atomic(Path(folder) / "depth.json", {k: v for k, v in asdict(self).items() if k != "folder"})

    @staticmethod
    def load(folder: Path) -> DepthMaps:
        """The record in `folder` (a run's work/depth), whose maps are in folder/MAPS (they must be there)."""
        record = read_record(Path(folder) / "depth.json", "the depth record")
        maps = Path(folder) / MAPS
        if not maps.is_dir():
            raise InputError("the depth maps of the interrupted run are missing")
        return DepthMaps(**record, folder=maps)


def publish_maps(folder: Path | None, target: Path) -> None:
    """A stage's maps (the keyframes' in work/depth/maps, the frames' in work/frames/maps) into the
    export's depth folder `target`, hard-linked (`workspace.link_tree`: copied where the file
    system makes no links): they cost no space twice, and `depth_pngs_at` writes no file in place,
    so the stage's own stay as they were (a later run may reuse them). Nothing to do where the maps
    are there already (`folder` None or `target`)."""
    from .workspace import link_tree

    if folder is not None and Path(folder).resolve() != Path(target).resolve():
        link_tree(Path(folder), Path(target))


def within_point_range(z: np.ndarray, point_z: np.ndarray | None, widen: float = POINT_RANGE) -> np.ndarray:
    """(n,) bool: depths `z` within the range the keyframe's own sparse points' depths `point_z`
    span — from their POINT_QUANTILES, as COLMAP bounds its stereo's depth range, so that a stray
    point does not stretch it — widened `widen` times either way: the adjusted model's geometry
    bounds what dense depth may measure (all True with fewer than MIN_RANGE_POINTS points)."""
    point_z = None if point_z is None else point_z[point_z > 0]
    if point_z is None or len(point_z) < MIN_RANGE_POINTS:
        return np.ones(len(z), bool)
    near, far = np.quantile(point_z, POINT_QUANTILES)
    return (z >= near / widen) & (z <= far * widen)


def network_fill(network: np.ndarray, measured: np.ndarray, fallback_scale: float, *,
                 rows: int = SCALE_ROWS, min_pixels: int = MIN_CELL_PIXELS) -> np.ndarray:
    """The network's depth (already at the working size, (h, w)) scaled to the measured depth of
    the keyframe locally: on a grid of `rows` rows (fewer where cells would be under
    MIN_CELL_SIZE pixels) of square-ish cells, each cell's scale is the
    median ratio measured / network of its measured pixels (where it has `min_pixels`), cells
    without take the nearest cell's, and the scale field is interpolated bilinearly. The
    network's depth is right about shapes more than about relative distances across the image,
    so a local scale fills far better than one per keyframe (benchmarks/README.md, "Depth accuracy"). Without enough
    measured pixels, one scale: `fallback_scale`."""
    import cv2

    ok = (network > 0) & (measured > 0)
    if ok.sum() < 50:
        return network * fallback_scale
    height, width = network.shape
    rows = max(1, min(rows, height // MIN_CELL_SIZE))
    cols = max(1, round(rows * width / height))
    ys, xs = np.nonzero(ok)
    ratio = np.log(measured[ok] / network[ok])
    cell = np.minimum(ys * rows // height, rows - 1) * cols + np.minimum(xs * cols // width, cols - 1)
    by_cell = ratio[np.argsort(cell.astype(np.int16 if rows * cols < 2 ** 15 else np.int64), kind="stable")]
    counts = np.bincount(cell, minlength=rows * cols)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    known = counts >= min_pixels
    grid = np.zeros(rows * cols, np.float32)
    for c in np.flatnonzero(known):  # each cell's median (the lower one of an even count)
        middle = (counts[c] - 1) // 2
        grid[c] = np.partition(by_cell[starts[c]:starts[c] + counts[c]], middle)[middle]
    known, grid = known.reshape(rows, cols), grid.reshape(rows, cols)
    if not known.any():
        return network * float(np.exp(np.median(ratio)))
    if not known.all():  # the nearest known cell's scale
        _, label = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
        values = np.zeros(label.max() + 1, np.float32)
        values[label[known]] = grid[known]
        grid = values[label]
    field = cv2.resize(grid, (width, height), interpolation=cv2.INTER_LINEAR)
    return network * np.exp(field)


def dense_depth(flows, world_from_cam: np.ndarray, camera, network_depth: np.ndarray, point_scales: list[float],
                options: DepthOptions = DepthOptions(), *, size: tuple[int, int], on_frame=None,
                piece: np.ndarray | None = None, workers: int = 2, point_depths: list[np.ndarray] | None = None,
                unroll=None):
    """Yield, per keyframe: (measured depth, the filled depth, confidence) at the maps' size
    (`map_size(size, options.depth_size)`: the working size `size`, that of the flow and the
    camera, or smaller, where a map pixel takes the mean flow of the working pixels it covers
    where all of them are valid) (see the module docstring). Measured maps are kept for a sliding window only, for the
    geometric consistency check. `piece` (frame,): the model of each keyframe, when the video
    came apart (neighbours only within a model). `point_depths`: per keyframe, the depths of the
    sparse points it sees; a measured depth outside their range (`within_point_range`) is not
    measured. `unroll(xy, frames)`: where the reconstruction undid a rolling shutter
    (`Reconstruction.unrolled`), each pixel and its match are moved alike before they are
    triangulated (the map stays on the image's pixel grid). With `workers` > 1, `workers` threads
    triangulate the keyframes after the window while this one checks and fills, a lighter part
    that leaves its core mostly to them (numpy releases the GIL; `write_depth` holds numpy's BLAS
    to one thread meanwhile, whose threads only spin on these tall, thin products). Each
    consecutive pair's flow is read once (`OneWayCache`). The maps are the same either way."""
    import functools
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    from . import colmap

    neighbours, min_angle = options.neighbours, options.min_angle_deg
    width, height = out_size = map_size(size, options.depth_size)
    sx, sy = width / size[0], height / size[1]  # map pixels per working pixel
    frames = len(world_from_cam)
    k = np.array(camera.calibration_matrix(), np.float64)
    grid = _grid((height, width)).astype(np.float64) / [sx, sy]  # the map's pixel centres, in working pixels
    pinhole = colmap.pinhole_pixels(camera, grid)
    k_inv = np.linalg.inv(k)
    rays = np.concatenate([pinhole, np.ones((len(grid), 1))], 1) @ k_inv.T
    offsets = colmap.undistortion_map(camera)  # None for a pinhole camera (the model is at the working size)
    cam_from_world = np.linalg.inv(world_from_cam)
    cache = OneWayCache(flows, 2 * (2 * neighbours + workers + 1))  # both ways over the keyframes in flight

    @functools.lru_cache(maxsize=4 * neighbours + 2 * workers + 4)
    def shift_field(frame: int) -> np.ndarray:  # (height, width, 2) how far the undoing moves each map pixel
        return (unroll(grid, np.full(len(grid), frame)) - grid).reshape(height, width, 2).astype(np.float32)

    def moved(xy: np.ndarray, frame: int) -> np.ndarray:  # the field sampled at `xy` (it is smooth: once a frame)
        if unroll is None:
            return xy
        at = (xy * [sx, sy] - 0.5).astype(np.float32).reshape(height, width, 2)  # (remap's maps: under 32767 a side)
        shift = cv2.remap(shift_field(frame), at[..., 0], at[..., 1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        return xy + shift.reshape(-1, 2)

    def rays_of(f: int) -> np.ndarray:  # keyframe f's pixels' rays (z = 1), the shutter undone
        if unroll is None:
            return rays
        own = grid + shift_field(f).reshape(-1, 2)
        return np.concatenate([colmap.pinhole_pixels(camera, own), np.ones((len(grid), 1))], 1) @ k_inv.T

    def triangulated(f: int):
        matched, poses, valid, near = [], [], [], []
        own = rays_of(f)
        for j, flow, ok in neighbour_flows(cache, f, frames, neighbours, piece):
            if out_size != tuple(size):
                flow, ok = video.resize(flow, out_size), video.resize(ok.astype(np.float32), out_size) > 0.999
            matched.append(colmap.pinhole_pixels_by_map(offsets, moved(grid + flow.reshape(-1, 2).astype(np.float64),
                                                                       j)))
            poses.append(cam_from_world[j] @ world_from_cam[f])
            valid.append(ok.ravel())
            near.append(j)
        if matched:
            found = triangulate_pixels(own, matched, poses, k, valid)
        else:
            empty = np.zeros(len(grid))
            found = Triangulation(empty, empty, np.zeros(len(grid), np.int64), empty, empty)
        measured = (found.z > 0) & (found.agree >= 1) & (found.angle >= min_angle)
        return near, measured, predicted_error(found, measured), np.where(measured, found.z, 0.0), own

    pool = ThreadPoolExecutor(workers, thread_name_prefix="depth") if workers > 1 else None
    raw: dict = {}  # keyframe → (neighbours, measured, predicted error, measured depth, its rays), or its future

    def start(f: int):
        if f not in raw:
            raw[f] = pool.submit(triangulated, f) if pool is not None else triangulated(f)

    def measure(f: int):
        start(f)
        return raw[f].result() if pool is not None else raw[f]

    try:
        for f in range(frames):
            for stale in [key for key in raw if key < f - neighbours]:
                del raw[stale]
            if pool is not None:
                for ahead in range(f, min(frames, f + neighbours + workers)):
                    start(ahead)
            near, measured, error, z, own = measure(f)
            consistent, checked = np.zeros(len(z), np.int64), np.zeros(len(z), np.int64)
            at = np.flatnonzero(measured)  # only a measured pixel's agreement counts
            others = []
            for j in near:
                _, _, error_j, measured_j, _ = measure(j)
                others.append((cam_from_world[j] @ world_from_cam[f], measured_j, error_j))
            consistent[at], checked[at] = cross_check(own[at] * z[at, None], error[at], others, k, camera,
                                                      (sx, sy), (height, width))
            keep = measured & (consistent >= 1)
            if point_depths is not None and f < len(point_depths):
                keep &= within_point_range(z, point_depths[f])
            depth = np.where(keep, z, 0.0).reshape(height, width)
            network = upsample_depth(network_depth[f], out_size)
            fill = network_fill(network, depth, point_scales[f] if f < len(point_scales) else 1.0)
            filled = np.where(depth > 0, depth, fill).astype(np.float32)
            confidence = np.where(keep, pixel_confidence(error, consistent, checked), 0.0).reshape(height, width)
            confidence = np.where((depth <= 0) & (fill > 0), FILL_CONFIDENCE, confidence)
            confidence = np.where(depth_edges(filled), confidence * EDGE_CONFIDENCE, confidence).astype(np.float32)
            if on_frame is not None:
                on_frame()
            yield depth.astype(np.float32), filled, confidence
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def cross_check(points: np.ndarray, error: np.ndarray, others: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                k: np.ndarray, camera, scale: tuple[float, float], shape: tuple[int, int],
                chunk: int = TRIANGULATION_CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's geometric consistency for points (n, 3) of a keyframe, in its camera, whose depths
    have the predicted relative errors `error` (n,): for each neighbour in `others` —
    (cam_j_from_cam (4, 4), its measured depth (h * w,), 0 where none, and that depth's predicted
    errors (h * w,)) — the point is moved into it and looked up in its map of `shape` (h, w),
    whose pixels are `scale` (sx, sy) of the camera's. Returns (n,) each: how many neighbours
    agree with the point's depth there within CONSISTENCY, or CONSISTENCY_SIGMAS x the two
    predicted errors combined where that is more, up to CONFIDENT_ERROR; and how many had
    measured a depth there. Worked through `chunk` points at a time (see `triangulate_pixels`)."""
    from . import colmap

    height, width = shape
    sx, sy = scale
    pinhole = colmap.is_pinhole(camera)
    if not pinhole:  # a lens's polynomial folds points far beyond the image back into it: only those within reach
        corners = np.array([[0, 0], [camera.width, 0], [0, camera.height], [camera.width, camera.height]], np.float64)
        normalized = (colmap.pinhole_pixels(camera, corners) - k[:2, 2]) / [k[0, 0], k[1, 1]]
        reach2 = 1.1 * float((normalized ** 2).sum(1).max())
        lens = colmap.image_from_normalized(camera)
    consistent, checked = np.zeros(len(points), np.int64), np.zeros(len(points), np.int64)
    for s in range(0, len(points), chunk):
        rows = np.ascontiguousarray(points[s:s + chunk].T)  # (3, m)
        own_error2 = error[s:s + chunk] ** 2
        for pose, measured_j, error_j in others:
            if pinhole:
                projection = (k @ pose[:3, :3]) @ rows + (k @ pose[:3, 3])[:, None]
            else:  # in the neighbour's camera, then through its lens
                projection = pose[:3, :3] @ rows + pose[:3, 3:4]
            seen_at = projection[2]
            front = seen_at > 1e-9
            w = np.where(front, seen_at, 1.0)
            x, y = projection[0] / w, projection[1] / w
            if not pinhole:
                front &= x * x + y * y <= reach2
                x, y = lens(np.where(front, x, 0.0), np.where(front, y, 0.0))
            col = np.floor(x * sx).astype(np.int64)
            row = np.floor(y * sy).astype(np.int64)
            inside = front & (col >= 0) & (col < width) & (row >= 0) & (row < height)
            flat = np.where(inside, row * width + col, 0)
            there = np.where(inside, measured_j[flat], 0.0)
            tolerance = np.clip(CONSISTENCY_SIGMAS * np.sqrt(own_error2 + error_j[flat] ** 2), CONSISTENCY,
                                CONFIDENT_ERROR)
            agrees = np.abs(there - seen_at) <= tolerance * np.maximum(seen_at, 1e-9)
            consistent[s:s + chunk] += (there > 0) & agrees
            checked[s:s + chunk] += there > 0
    return consistent, checked


def depth_edges(depth: np.ndarray, span: int = EDGE_SPAN, step: float = EDGE_STEP) -> np.ndarray:
    """(h, w) bool: the pixels within `span` of a depth discontinuity — where the log depth
    changes by more than `step` across 2 * span pixels, along a row or a column. Flow is smooth
    across an object's silhouette, so the depth there is a blend of the two surfaces, many times
    less accurate than elsewhere (benchmarks/README.md, "Depth accuracy"); a ramp that steep is also where
    a surface is seen so obliquely that its depth is poorly conditioned."""
    import cv2

    valid = depth > 0
    log = np.log(np.where(valid, depth, 1.0))
    edge = np.zeros(depth.shape, bool)
    both = valid[:, 2 * span:] & valid[:, :-2 * span]
    edge[:, span:-span] |= both & (np.abs(log[:, 2 * span:] - log[:, :-2 * span]) > step)
    both = valid[2 * span:] & valid[:-2 * span]
    edge[span:-span] |= both & (np.abs(log[2 * span:] - log[:-2 * span]) > step)
    size = 2 * span + 1
    return cv2.dilate(edge.astype(np.uint8), np.ones((size, size), np.uint8)) > 0


def save_map(out: Path, name: str, depth: np.ndarray, confidence: np.ndarray) -> int:
    """One map's data, confidence and preview into `out` at the map's size (see the module
    docstring; its 16-bit PNG is the export's, `depth_pngs_at`); returns the pixels too deep for
    that PNG (written there as 0)."""
    data, _, conf, preview = depth_names(name)
    np.save(out / data, depth.astype(np.float32))
    video.write_image(out / conf, np.round(np.clip(confidence, 0, 1) * 255).astype(np.uint8))
    video.write_image(out / preview, video.colorize_depth(depth))
    return _png_millis(depth)[1]


def _png_millis(depth: np.ndarray) -> tuple[np.ndarray, int]:
    """The 16-bit PNG's values of a depth map (thousandths of a unit, 0 where too deep) and how
    many pixels were too deep."""
    millis = np.round(depth / PNG_UNIT)
    return np.where(millis > 65535, 0, millis).astype(np.uint16), int((millis > 65535).sum())


def _read_confidence_png(folder: Path, name: str) -> np.ndarray | None:
    """A map's confidence PNG as written (uint8), None where it is missing or unreadable."""
    import cv2

    try:
        data = np.fromfile(str(folder / depth_names(name)[2]), np.uint8)
    except OSError:
        return None
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None


def read_confidence(folder: Path, name: str, shape: tuple[int, int]) -> np.ndarray | None:
    """A map's confidence in [0, 1] at `shape` (height, width) — its PNG may be at the image size
    (`depth_pngs_at`) — by nearest neighbour; None where its PNG is missing."""
    confidence = _read_confidence_png(folder, name)
    if confidence is None:
        return None
    if confidence.shape != tuple(shape):
        confidence = video.resize_nearest(confidence, (shape[1], shape[0]))
    return confidence.astype(np.float32) / 255.0


def depth_pngs_at(folder: Path, names: list[str], size: tuple[int, int]) -> None:
    """Write each map's 16-bit depth PNG in `folder` at `size` (the written images'; instant-ngp
    refuses a depth image of another size), nearest pixel from its .npy, and rewrite its
    confidence PNG (written at the map's size) at that size where the map's differs; the .npy
    stays at the map's size."""
    from .runtime import in_order

    def write(name: str) -> None:  # each file replaced, never written in place: it may be a link to the stage's
        data, png, conf, _ = depth_names(name)
        depth = np.load(folder / data)
        if depth.shape != (size[1], size[0]):
            depth = video.resize_nearest(depth, size)
            confidence = _read_confidence_png(folder, name)
            if confidence is not None:
                (folder / conf).unlink()
                video.write_image(folder / conf, video.resize_nearest(confidence, size))
        (folder / png).unlink(missing_ok=True)
        video.write_image(folder / png, _png_millis(depth)[0])

    for _ in in_order(write, names):
        pass


def piece_of_frames(pieces: list[list[int]] | None, frames: int) -> np.ndarray | None:
    """(frame,) the model each keyframe is in, for `dense_depth`; None when the video held together."""
    if not pieces or len(pieces) < 2:
        return None
    piece = np.full(frames, -1)
    for n, members in enumerate(pieces):
        piece[members] = n
    return piece


def run_depth(network_depth: np.ndarray, reconstruction, flows, names: list[str], out: Path,
              options: DepthOptions, reporter, workers: int = 2,
              picture: tuple[int, int, int, int] | None = None) -> DepthMaps:
    """The stage: every keyframe's depth map and confidence (see the module docstring) into `out`,
    from the network's depth maps and the `reconstruction.Reconstruction`: dense where the
    cameras were adjusted and `depth_method` is "dense", else the network's depth scaled per
    keyframe to the sparse points (unscaled without an adjustment). `workers`: threads for the
    dense depth. `picture` (x0, y0, x1, y1 at the working size; None: all of it): bars around
    it have no depth (0, confidence 0), and the shares count its pixels only."""
    from . import colmap

    model = reconstruction.model()
    adjusted = reconstruction.stats.adjusted
    size = tuple(flows.size)
    dense = adjusted and options.depth_method == "dense" and len(names) >= 2
    cameras = (reconstruction.world_from_cam, colmap.read_camera(model), reconstruction.pieces,
               reconstruction.unrolled if reconstruction.unroll is not None else None) if dense else None
    return write_depth(network_depth, colmap.point_observations(model, len(names)), size, names, out, options,
                       rescale_to_points=adjusted, reporter=reporter, flows=flows, cameras=cameras, workers=workers,
                       picture=picture)


def write_depth(depth_low: np.ndarray, observations: list[tuple[np.ndarray, np.ndarray]], size: tuple[int, int],
                image_names: list[str], out: Path, options: DepthOptions = DepthOptions(), *,
                rescale_to_points: bool, reporter, flows=None, cameras: tuple | None = None,
                workers: int = 2, picture: tuple[int, int, int, int] | None = None) -> DepthMaps:
    """The maps into `out`, at the working size `size` or smaller (`options.depth_size`, see
    `map_size`): dense from `flows` and `cameras` (world_from_cam, the pycolmap camera, the
    pieces, and the rolling shutter's undoing or None: `dense_depth`'s `unroll`), else the
    network's depth `depth_low` scaled per keyframe to the sparse points seen at `observations`
    (with `rescale_to_points`); 0 outside `picture` (see `run_depth`)."""
    import time
    from contextlib import nullcontext

    from threadpoolctl import threadpool_limits

    tick = time.perf_counter()
    out_size = map_size(size, options.depth_size)
    factors = [point_scale(d, xy, z, size) if rescale_to_points else 1.0
               for d, (xy, z) in zip(depth_low, observations)]
    (out / "preview").mkdir(parents=True, exist_ok=True)
    frames = len(image_names)
    dense = flows is not None and cameras is not None and frames >= 2
    measured_share, confident_share = [], []
    inside = None
    if picture is not None:  # the picture at the maps' size
        x0, y0, x1, y1 = video.box_inside(picture, size, out_size)
        inside = np.zeros(out_size[::-1], bool)
        inside[y0:y1, x0:x1] = True

    def within(values: np.ndarray) -> np.ndarray:  # the pixels the shares count
        return values if inside is None else values[inside]

    # the unit is chosen from a first, cheap look (the network's depth at the points' scale)
    scene_scale = choose_scene_scale([d * f for d, f in zip(depth_low, factors)])
    clipped = 0
    single_blas = threadpool_limits(1, user_api="blas") if dense and workers > 1 else nullcontext()
    with reporter.stage("depth", total=frames) as advance, single_blas:
        if dense:
            world_from_cam, camera, pieces, unroll = cameras
            maps = dense_depth(flows, world_from_cam, camera, depth_low, factors, options, size=size,
                               piece=piece_of_frames(pieces, frames), workers=workers,
                               point_depths=[z for _, z in observations], unroll=unroll)
        else:
            maps = ((None, upsample_depth(low, out_size) * factor, None) for low, factor in zip(depth_low, factors))
        for name, (measured, filled, confidence) in zip(image_names, maps):
            depth = filled * scene_scale
            if confidence is None:
                confidence = np.where(depth > 0, FILL_CONFIDENCE, 0.0).astype(np.float32)
            if inside is not None:
                depth, confidence = np.where(inside, depth, 0.0), np.where(inside, confidence, 0.0)
            if measured is not None:
                measured_share.append(float((within(measured) > 0).mean()))
            confident_share.append(float((within(confidence) >= CONFIDENT).mean()))
            clipped += save_map(out, name, depth, confidence)
            advance(1)
    stats = {"method": ("dense: flow to neighbouring keyframes triangulated with the refined cameras, checked "
                        "across views, the network's depth where not measured") if dense else
             ("network depth, scaled per frame to the sparse points" if rescale_to_points else "network depth"),
             "png_unit": PNG_UNIT, "png_clipped_pixels": clipped,
             "seconds_per_keyframe": round((time.perf_counter() - tick) / max(frames, 1), 3)}
    if measured_share:
        stats["measured_share"] = float(np.mean(measured_share))
    if confident_share:
        stats["confident_share"] = float(np.mean(confident_share))
        stats["confident_from"] = CONFIDENT
        if dense:  # what that confidence means for a measured pixel
            stats["confident_predicted_error"] = CONFIDENT_ERROR
    return DepthMaps(scene_scale, factors, list(image_names), stats, list(out_size), folder=Path(out))
