"""Stage 7, every frame (`--frames all`, `--every N`): a pose and a depth map for the frames
between the keyframes, each registered against the keyframe model, never interpolated.

A frame's neighbours are the nearest keyframe before it and the nearest after it in the same
model (two on one side at the ends of the video). DIS flow from each neighbour to the frame
carries the neighbour's dense depth — its confident pixels, on a grid of about SAMPLES points —
into the frame (the nearer neighbour's flow checked forward-backward against the flow back to
it, the other's left to RANSAC): 3D points of the model's frame seen at 2D positions in the
frame. The flow back serves only that check and the frame's depth map, and a coarser preset
does it (`check_flow_preset`). Each correspondence is then refined at the working size by
Lucas-Kanade from the flow's estimate (`refine_matches`, a REFINE_WINDOW window; dropped where it
fails or moves farther than MAX_ERROR_PX): DIS `medium` ends at half resolution, and a frame a
few frames of jitter from its keyframes otherwise inherits that flow's error. The frame's camera is
their absolute pose (COLMAP's LO-RANSAC within MAX_ERROR_PX, then the inliers' refinement under
COLMAP's loss, `refine_pose`) with the keyframes, the intrinsics and the points held as they are:
a bounded adjustment of that one camera. A frame is left out, with its reason in summary.json,
when fewer than MIN_INLIERS correspondences or under MIN_INLIER_SHARE of them agree, or when its
camera centre lies farther from the segment between its neighbours' centres than MAX_OFF_PATH
times their distance (a solution that jumped). Where the reconstruction undid a rolling shutter
(`Reconstruction.unroll`), the keyframes' pixels are lifted along the rays the model sees them by
and the frame's observations are moved alike, by its neighbours' turn over the gap it lies in
(`Reconstruction.unrolled_between`).

Its depth map is the nearer neighbour's depth carried by the frame's consistent flow to it and
moved into the frame's camera, with that neighbour's confidence. The maps go into the output's
depth/ folder beside the keyframes'; the stage's record (work/frames/) holds the cameras, in
reconstruction units.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import video
from .errors import ConfigError, InputError
from .runtime import in_order
from .workspace import read_record, tuning, write_json_atomic

VERSION = 4  # 2: the correspondences refined by Lucas-Kanade; 3: the depth maps in the stage's folder (MAPS);
# 4: a rolling shutter the reconstruction undid, undone alike
MAPS = "maps"  # the frames' depth maps, inside the stage's folder (work/frames/maps); the export links them
FRAME_CHOICES = ("keyframes", "all")
SAMPLES = 3000  # correspondences per neighbour (a grid over its confident depth)
MAX_ERROR_PX = 2.0  # RANSAC's inlier bound, in working pixels
MIN_INLIERS = 40
MIN_INLIER_SHARE = 0.25
MAX_OFF_PATH = 1.0
REFINE_WINDOW = 9  # Lucas-Kanade's window (working pixels) refining each correspondence; 0: the flow as it is
REFINE_LEVELS = 0  # its pyramid levels above the working size (the flow's estimate is within about a pixel)
REFINE_ITERATIONS = 10
MEASURED = 0.25  # a depth confidence above the depth stage's fill (0.2): measured by multi-view geometry, its
# predicted error under about 7 % (depth.pixel_confidence)


@dataclass(frozen=True)
class FramesOptions:
    """Which frames get a pose (`flowcam poses --frames, --every`)."""

    frames: str = "keyframes"  # keyframes | all: which frames get a pose, an image and a depth map
    every: int = 1  # with frames "all" (implied by every > 1): every N-th decoded frame, and every keyframe
    frames_flow_preset: str = tuning("medium")  # the DIS preset of the flow to each frame (keyframes: --flow-preset)
    check_flow_preset: str = tuning("fast")  # that of the flow back to the nearer keyframe (its check, the depth)
    refine_window: int = tuning(REFINE_WINDOW)  # Lucas-Kanade's window refining the correspondences (0: off)

    def check(self) -> None:
        if self.frames not in FRAME_CHOICES:
            raise ConfigError(f"--frames {self.frames!r}: choose keyframes or all")
        if self.every < 1:
            raise ConfigError(f"--every {self.every}: at least 1")
        if self.refine_window < 0 or self.refine_window in (1, 2):
            raise ConfigError(f"refine_window {self.refine_window}: 0 (off) or at least 3 pixels (OpenCV's least)")
        from .flow import DIS_PRESETS

        for name in ("frames_flow_preset", "check_flow_preset"):
            if getattr(self, name) not in DIS_PRESETS:
                raise ConfigError(f"{name} {getattr(self, name)!r}: choose one of {', '.join(DIS_PRESETS)}")

    @property
    def wanted(self) -> bool:
        return self.frames == "all" or self.every > 1


@dataclass
class FrameSet:
    """The frames registered between the keyframes (the stage's result, in work/frames/)."""

    indices: list[int] = field(default_factory=list)  # source frame numbers, in order
    names: list[str] = field(default_factory=list)  # their source names (as KeyframeSet.names)
    timestamps: list[float | None] = field(default_factory=list)
    piece: list[int] = field(default_factory=list)  # the model (position in reconstruction.pieces) of each
    world_from_cam: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))  # reconstruction units
    stats: dict = field(default_factory=dict)
    folder: Path | None = field(default=None, repr=False)  # their depth maps; None: in the export's depth/ already

    def __len__(self) -> int:
        return len(self.indices)

    def save(self, folder: Path) -> None:
        np.save(Path(folder) / "world_from_cam.npy", self.world_from_cam)
        write_json_atomic(Path(folder) / "frames.json", {"version": VERSION, **{
            k: v for k, v in asdict(self).items() if k not in ("world_from_cam", "folder")}})

    @staticmethod
    def load(folder: Path) -> FrameSet:
        """The record in `folder` (a run's work/frames), whose depth maps are in folder/MAPS."""
        record = read_record(Path(folder) / "frames.json", "the registered frames", VERSION)
        record.pop("version")
        maps = Path(folder) / MAPS
        if not maps.is_dir():
            raise InputError("the registered frames' depth maps are missing")
        return FrameSet(**record, world_from_cam=np.load(Path(folder) / "world_from_cam.npy"), folder=maps)


# -- geometry (pure functions) -----------------------------------------------------------------


def neighbours(frame: int, keyframe_indices: list[int], allowed: list[int]) -> list[int]:
    """The keyframes (positions among `keyframe_indices`, only those in `allowed`) a frame is
    registered against: the nearest before and the nearest after, or the two nearest on the
    one side there is."""
    chosen = sorted(allowed, key=lambda k: keyframe_indices[k])
    before = [k for k in chosen if keyframe_indices[k] < frame]
    after = [k for k in chosen if keyframe_indices[k] > frame]
    if before and after:
        return [before[-1], after[0]]
    return before[-2:][::-1] if before else after[:2]


def distance_to_segment(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(point - a, ab) / max(float(np.dot(ab, ab)), 1e-30), 0.0, 1.0))
    return float(np.linalg.norm(point - (a + t * ab)))


def _sample(values: np.ndarray, pixels: np.ndarray, working: tuple[int, int]) -> np.ndarray:
    """`values` (a map that may be smaller than the working size) at working `pixels` (n, 2,
    centres at +0.5), nearest sample."""
    h, w = values.shape
    col = np.clip((pixels[:, 0] * w / working[0]).astype(np.int64), 0, w - 1)
    row = np.clip((pixels[:, 1] * h / working[1]).astype(np.int64), 0, h - 1)
    return values[row, col]


def lift(depth: np.ndarray, pixels: np.ndarray, pinhole: np.ndarray, world_from_cam: np.ndarray, k_inv: np.ndarray,
         working: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """World points (n, 3) at the camera's own `pixels` (n, 2; working pixels, centres at +0.5),
    whose undistorted pinhole pixels are `pinhole` (the same where the camera has no distortion),
    and whether each has depth. The depth map `depth` is indexed by the camera's own pixels, as
    the depth stage writes it, and may be smaller than the working size (nearest sample)."""
    z = _sample(depth, pixels, working)
    rays = np.c_[pinhole, np.ones(len(pinhole))] @ k_inv.T
    local = rays * z[:, None]
    return local @ world_from_cam[:3, :3].T + world_from_cam[:3, 3], z > 0


def refine_matches(image_a: np.ndarray, image_b: np.ndarray, start: np.ndarray, guess: np.ndarray,
                   window: int = REFINE_WINDOW, max_move_px: float = MAX_ERROR_PX) -> tuple[np.ndarray, np.ndarray]:
    """Where the pixels `start` (n, 2) of `image_a` lie in `image_b` (uint8, one size: RGB, or the
    grey (`video.to_gray`) made once for many calls), by Lucas-Kanade (OpenCV's, `window` square,
    REFINE_LEVELS pyramid levels) from the estimates `guess` (n, 2; both in the project's
    convention, centres at +0.5); and whether each is kept: tracked, and within `max_move_px` of
    its estimate."""
    import cv2

    if not len(start):
        return np.zeros((0, 2)), np.zeros(0, bool)
    gray_a, gray_b = (image if image.ndim == 2 else video.to_gray(image) for image in (image_a, image_b))
    points = np.ascontiguousarray(start - 0.5, np.float32).reshape(-1, 1, 2)  # OpenCV's centres at integers
    moved = np.ascontiguousarray(guess - 0.5, np.float32).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, REFINE_ITERATIONS, 0.01)
    moved, status, _ = cv2.calcOpticalFlowPyrLK(gray_a, gray_b, points, moved, winSize=(window, window),
                                                maxLevel=REFINE_LEVELS, criteria=criteria,
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    refined = moved.reshape(-1, 2).astype(np.float64) + 0.5
    kept = (status.ravel() == 1) & (np.linalg.norm(refined - guess, axis=1) < max_move_px)
    return refined, kept


def refine_pose(cam_from_world: np.ndarray, pixels: np.ndarray, points: np.ndarray, intrinsics: np.ndarray, *,
                loss_scale_px: float = 1.0, max_iterations: int = 20) -> np.ndarray:
    """The camera (cam_from_world, 4, 4) whose pinhole `intrinsics` (3, 3) see world `points`
    (n, 3) closest to `pixels` (n, 2) under a Cauchy loss of `loss_scale_px` (COLMAP's refinement
    of an absolute pose, its default scale): Gauss-Newton on the reweighted squares from the given
    camera, a rotation on the left and a translation, each step kept only where it lowers the
    loss; stops once a step moves the camera by under 1e-8 of the scene's depth."""
    import cv2

    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    rotation, translation = cam_from_world[:3, :3].copy(), cam_from_world[:3, 3].copy()

    def residuals(rotation, translation):
        local = points @ rotation.T + translation
        z = np.maximum(local[:, 2], 1e-12)
        r = np.c_[fx * local[:, 0] / z + cx, fy * local[:, 1] / z + cy] - pixels
        squares = (r * r).sum(1) / loss_scale_px**2
        return local, z, r, squares, float(np.log1p(squares).sum())

    local, z, r, squares, loss = residuals(rotation, translation)
    scale = float(np.median(z))
    zeros = np.zeros(len(points))
    for _ in range(max_iterations):
        x, y = local[:, 0], local[:, 1]
        a, b, c, d = fx / z, fy / z, -fx * x / z**2, -fy * y / z**2  # d(u, v) / d(local)
        jacobian = np.stack([  # rows u, v of each point; d / d(rotation on the left, translation)
            np.c_[c * y, a * z - c * x, -a * y, a, zeros, c],
            np.c_[d * y - b * z, -d * x, b * x, zeros, b, d]], 1).reshape(-1, 6)
        weighted = jacobian * np.repeat(1.0 / (1.0 + squares), 2)[:, None]
        try:
            step = -np.linalg.solve(weighted.T @ jacobian, weighted.T @ r.reshape(-1))
        except np.linalg.LinAlgError:  # points that do not determine a camera: keep the start
            break
        turn = cv2.Rodrigues(step[:3])[0]
        new_rotation, new_translation = turn @ rotation, turn @ translation + step[3:]
        candidate = residuals(new_rotation, new_translation)
        if candidate[-1] > loss:
            break
        rotation, translation = new_rotation, new_translation
        local, z, r, squares, loss = candidate
        if max(float(np.abs(step[:3]).max()) * scale, float(np.abs(step[3:]).max())) < 1e-8 * scale:
            break
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, translation
    return out


def thread_estimators(estimators: tuple, workers: int) -> tuple:
    """One thread's flow estimators: with several workers a copy of each that can copy itself (DIS
    keeps state), one copy where the same estimator comes twice; the estimators themselves for one."""
    if workers <= 1:
        return tuple(estimators)
    copies = {id(e): e.copy() if hasattr(e, "copy") else e for e in estimators}
    return tuple(copies[id(e)] for e in estimators)


# -- the stage --------------------------------------------------------------------------------


def register_frames(source, frame_range, keyframes, reconstruction, maps, depth_folder: Path, name_of,
                    estimators: tuple, options: FramesOptions, reporter, workers: int = 1) -> FrameSet:
    """The stage (see the module docstring): every `options.every`-th frame of `frame_range` that
    is no keyframe and not blank, decoded at the working size from `source` and registered, in
    `workers` threads (a few frames at a time: the memory stays bounded); its depth map goes into
    `depth_folder` under `name_of(frame number, source name)`. `estimators`: the flow to the frame
    and the flow back to its nearer keyframe (the same estimator twice where one serves both)."""
    from contextlib import nullcontext

    import cv2
    from threadpoolctl import threadpool_limits

    from .depth import save_map

    tick = time.perf_counter()
    (depth_folder / "preview").mkdir(parents=True, exist_ok=True)
    context = _Context(keyframes, reconstruction, maps, depth_folder, options.refine_window)
    skip = set(keyframes.indices) | set(keyframes.blank_frames)
    expected = (keyframes.frames_in_range + options.every - 1) // options.every
    out = FrameSet()
    cameras: list[np.ndarray] = []  # world_from_cam of the registered frames, reconstruction units
    left_out: list[dict] = []
    inlier_counts, shares = [], []
    local = threading.local()

    def solve(frame):
        if not hasattr(local, "estimators"):
            local.estimators = thread_estimators(estimators, workers)
        result = context.register(frame, *local.estimators)
        if result[0] is None:  # its depth map, written in the thread
            save_map(depth_folder, name_of(frame.index, frame.name), result[3], result[4])
        return frame, result

    def keep(frame, result) -> None:
        reason, piece, pose, _, _, counts = result
        if counts is not None:
            inlier_counts.append(counts[0])
            shares.append(counts[1])
        if reason is not None:
            left_out.append({"frame": frame.index, "reason": reason})
            return
        world_from_cam = np.linalg.inv(pose)
        world_from_cam[:3, 3] /= context.scale
        out.indices.append(frame.index)
        out.names.append(frame.name)
        out.timestamps.append(frame.timestamp_s)
        out.piece.append(piece)
        cameras.append(world_from_cam)

    wanted = (frame for position, frame in enumerate(source.frames(frame_range))
              if not position % options.every and frame.index not in skip)
    requested = 0
    opencv_threads = cv2.getNumThreads()
    if workers > 1:
        cv2.setNumThreads(1)
    single_blas = threadpool_limits(1, user_api="blas") if workers > 1 else nullcontext()  # small products, many threads
    try:  # a few frames in flight, each thread on to the next as soon as it is done (no batch to wait for)
        with single_blas, reporter.stage("register frames", total=max(expected - len(keyframes), 0)) as advance:
            for frame, result in in_order(solve, wanted, max(workers, 1), thread_name="frames"):
                requested += 1
                keep(frame, result)
                advance(1)
    finally:
        cv2.setNumThreads(opencv_threads)
    out.world_from_cam = np.stack(cameras) if cameras else np.zeros((0, 4, 4))
    out.folder = Path(depth_folder)
    out.stats = {
        "requested": requested, "registered": len(out), "left_out": left_out,
        "every": options.every,
        "median_inliers": float(np.median(inlier_counts)) if inlier_counts else None,
        "median_inlier_share": float(np.median(shares)) if shares else None,
        "rule": f"absolute pose from the two neighbouring keyframes' depth carried by the flow"
                f"{f' (refined by Lucas-Kanade, {options.refine_window} px)' if options.refine_window else ''}, within "
                f"{MAX_ERROR_PX:g} px; left out under {MIN_INLIERS} inliers or {100 * MIN_INLIER_SHARE:.0f} % of "
                f"the correspondences, or off the neighbours' path",
        "seconds_per_frame": round((time.perf_counter() - tick) / max(requested, 1), 3)}
    return out


class _Context:
    """What registering one frame reads: the keyframe model's cameras (scene units), the camera,
    the keyframes' images, depth and confidence (a few kept, shared by the threads)."""

    def __init__(self, keyframes, reconstruction, maps, depth_folder: Path, refine_window: int = REFINE_WINDOW):
        from . import colmap

        self.keyframes, self.reconstruction, self.maps, self.depth_folder = keyframes, reconstruction, maps, depth_folder
        self.refine_window = refine_window
        self.camera = colmap.read_camera(reconstruction.model())
        self.k_inv = np.linalg.inv(np.array(self.camera.calibration_matrix(), np.float64))
        self.working = tuple(keyframes.working_size)
        self.scale = maps.scene_scale
        self.world = reconstruction.world_from_cam.copy()
        self.world[:, :3, 3] *= self.scale  # scene units, as the depth maps
        self.piece_of = {kf: p for p, piece in enumerate(reconstruction.pieces) for kf in piece}
        width, height = self.working
        step = max(2, int(round(np.sqrt(width * height / SAMPLES))))
        gy, gx = np.mgrid[step // 2:height:step, step // 2:width:step]
        self.grid = np.c_[gx.ravel(), gy.ravel()]  # integer pixel indices (column, row)
        self.grid_pinhole = colmap.pinhole_pixels(self.camera, self.grid + 0.5)  # their centres, undistorted
        self._cache: dict[int, tuple] = {}
        self._centres: dict[tuple[int, int], np.ndarray] = {}
        self._offsets: np.ndarray | None = None
        self._lock = threading.Lock()

    def map_centres(self, shape: tuple[int, int]) -> np.ndarray:
        """The centres (h * w, 2) of a (h, w) map's pixels in working pixels (read-only, shared)."""
        with self._lock:
            if shape not in self._centres:
                h, w = shape
                rows, cols = np.mgrid[0:h, 0:w]
                centres = np.c_[(cols.ravel() + 0.5) * self.working[0] / w, (rows.ravel() + 0.5) * self.working[1] / h]
                centres.flags.writeable = False
                self._centres[shape] = centres
            return self._centres[shape]

    def pinhole_at(self, xy: np.ndarray) -> np.ndarray:
        """The pinhole pixels of working pixels `xy` (n, 2): `colmap.pinhole_pixels_by_map`, the
        camera's (at the working size, as the model is) undistortion map made once and shared."""
        from . import colmap

        if colmap.is_pinhole(self.camera):
            return xy
        with self._lock:
            if self._offsets is None:
                self._offsets = colmap.undistortion_map(self.camera)
        return colmap.pinhole_pixels_by_map(self._offsets, xy)

    def unrolled_at_keyframe(self, xy: np.ndarray, kf: int) -> np.ndarray:
        """Keyframe `kf`'s pixels `xy` where the model's camera sees them (`Reconstruction.unrolled`)."""
        return self.reconstruction.unrolled(xy, np.full(len(xy), kf))

    def _grid_pinhole(self, kf: int) -> np.ndarray:
        from . import colmap

        if self.reconstruction.unroll is None:
            return self.grid_pinhole
        return colmap.pinhole_pixels(self.camera, self.unrolled_at_keyframe(self.grid + 0.5, kf))

    def keyframe(self, kf: int) -> tuple:
        """Keyframe `kf`'s image, depth and confidence."""
        return self._cached(kf)[:3]

    def keyframe_gray(self, kf: int) -> np.ndarray | None:
        """Keyframe `kf`'s image in grey, made once with its depth (for `refine_matches`; None when off)."""
        return self._cached(kf)[3]

    def keyframe_grid_pinhole(self, kf: int) -> np.ndarray:
        """The pinhole pixels keyframe `kf`'s grid centres are seen at by the model: with a rolling
        shutter undone (`Reconstruction.unrolled`), where its camera sees them; else `grid_pinhole`."""
        return self._cached(kf)[4]

    def _cached(self, kf: int) -> tuple:
        from .depth import depth_names, read_confidence

        with self._lock:
            if kf not in self._cache:
                if len(self._cache) > 6:
                    self._cache.pop(next(iter(self._cache)))
                name = self.maps.names[kf]
                folder = self.maps.folder or self.depth_folder  # the depth stage's own, or already in the export
                depth = np.load(folder / depth_names(name)[0])
                confidence = read_confidence(folder, name, depth.shape)
                image = self.keyframes.images[kf]
                self._cache[kf] = (image, depth, np.ones(depth.shape, np.float32) if confidence is None else confidence,
                                   video.to_gray(image) if self.refine_window else None, self._grid_pinhole(kf))
            return self._cache[kf]

    def register(self, frame, estimator, back_estimator) -> tuple:
        """(reason left out or None, piece, cam_from_world, depth, confidence, (inliers, share) or None):
        `estimator` the flow from each neighbour to the frame, `back_estimator` the flow back to the nearer."""
        from .flow import consistent_at

        indices = self.keyframes.indices
        image = self.keyframes.to_working(frame.image)
        image_gray = video.to_gray(image) if self.refine_window else None
        nearest = min(range(len(indices)), key=lambda kf: abs(indices[kf] - frame.index))
        piece = self.piece_of.get(nearest, 0)
        near = neighbours(frame.index, indices, self.reconstruction.pieces[piece])
        grid, centres = self.grid, self.grid + 0.5
        pairs, points2d, points3d = [], [], []
        width, height = self.working
        for n, kf in enumerate(sorted(near, key=lambda j: abs(indices[j] - frame.index))):
            kf_image, depth, confidence = self.keyframe(kf)
            to_frame = estimator(kf_image, image)
            if n == 0:  # the nearer neighbour: both ways, its depth is carried into the frame
                to_keyframe = back_estimator(image, kf_image)
                pairs.append((kf, to_frame, to_keyframe))
                ok = consistent_at(to_frame, to_keyframe, grid)
            else:  # the other: one way only, RANSAC keeps what agrees
                moved = centres + to_frame[grid[:, 1], grid[:, 0]]
                ok = (moved[:, 0] >= 0) & (moved[:, 0] <= width) & (moved[:, 1] >= 0) & (moved[:, 1] <= height)
            xyz, has = lift(depth, centres, self.keyframe_grid_pinhole(kf), self.world[kf], self.k_inv, self.working)
            measured = has & (_sample(confidence, centres, self.working) > MEASURED)
            use = ok & (measured if measured.sum() >= 4 * MIN_INLIERS else has)
            seen = centres[use] + to_frame[grid[use, 1], grid[use, 0]]
            xyz = xyz[use]
            if self.refine_window:
                seen, kept = refine_matches(self.keyframe_gray(kf), image_gray, centres[use], seen,
                                            self.refine_window)
                seen, xyz = seen[kept], xyz[kept]
            points2d.append(self.reconstruction.unrolled_between(seen, frame.index, near, indices))  # as the model would
            points3d.append(xyz)
        reason, pose, counts = _solve(np.concatenate(points2d), np.concatenate(points3d), self.camera,
                                      self.world, near)
        if reason is not None:
            return reason, piece, None, None, None, counts
        depth_map, confidence_map = _carried_depth(pairs[0], pose, self)
        return None, piece, pose, depth_map, confidence_map, counts


def _solve(points2d, points3d, camera, world, near):
    """(None, cam_from_world, (inliers, share)) or (the reason it is left out, None, counts or None)."""
    from . import colmap

    if len(points2d) < MIN_INLIERS:
        return f"{len(points2d)} correspondences (the neighbouring keyframes' depth and flow)", None, None
    found = colmap.register_image(points2d, points3d, camera, MAX_ERROR_PX)
    if found is None:
        return "no pose found", None, None
    pose, inliers = found
    counts = (int(inliers.sum()), float(inliers.mean()))
    if counts[0] < MIN_INLIERS or counts[1] < MIN_INLIER_SHARE:
        return f"{counts[0]} of {len(points2d)} correspondences agree", None, counts
    pose = refine_pose(pose, colmap.pinhole_pixels(camera, points2d[inliers]), points3d[inliers],
                       np.array(camera.calibration_matrix(), np.float64))
    centre = -pose[:3, :3].T @ pose[:3, 3]
    a, b = world[near[0], :3, 3], world[near[-1], :3, 3]
    span = float(np.linalg.norm(a - b))
    depth_scale = float(np.median(np.linalg.norm(points3d - centre, axis=1)))
    if distance_to_segment(centre, a, b) > MAX_OFF_PATH * max(span, 0.01 * depth_scale):
        return "its camera lies off its neighbours' path", None, counts
    return None, pose, counts


def _carried_depth(pair, cam_from_world, context: _Context) -> tuple[np.ndarray, np.ndarray]:
    """The frame's depth (at the keyframes' map size) and confidence: the neighbour's depth at the
    pixel the frame's consistent flow leads to, moved into the frame's camera (0: none)."""
    from .flow import consistency_mask, consistent_at

    kf, to_frame, to_keyframe = pair
    _, kf_depth, kf_confidence = context.keyframe(kf)
    working = context.working
    h, w = kf_depth.shape
    centres = context.map_centres((h, w))
    if (w, h) == working:  # every working pixel: the whole-image check, the same booleans
        ok = consistency_mask(to_keyframe, to_frame).ravel()
        target = centres + to_keyframe.reshape(-1, 2)
    else:
        pixels = np.c_[np.clip(centres[:, 0].astype(np.int64), 0, working[0] - 1),
                       np.clip(centres[:, 1].astype(np.int64), 0, working[1] - 1)]
        ok = consistent_at(to_keyframe, to_frame, pixels)
        target = centres + to_keyframe[pixels[:, 1], pixels[:, 0]]
    pinhole = context.pinhole_at(context.unrolled_at_keyframe(target, kf))
    z_kf = _sample(kf_depth, target, working)  # the map is indexed by the camera's own pixels
    # the frame's z of the keyframe's point z_kf * K^-1 (x, y, 1): linear in x and y for each depth
    to_frame_z = cam_from_world[2, :3] @ context.world[kf, :3, :3] @ context.k_inv
    offset = float(cam_from_world[2, :3] @ context.world[kf, :3, 3] + cam_from_world[2, 3])
    z = z_kf * (pinhole[:, 0] * to_frame_z[0] + pinhole[:, 1] * to_frame_z[1] + to_frame_z[2]) + offset
    good = ok & (z_kf > 0) & (z > 0)
    depth = np.where(good, z, 0.0).reshape(h, w).astype(np.float32)
    confidence = np.where(good, _sample(kf_confidence, target, working), 0.0).reshape(h, w).astype(np.float32)
    return depth, confidence
