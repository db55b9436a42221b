"""Stage 2, optical flow between consecutive keyframes (the home of OpenCV DIS and of the
optional RAFT).

Conventions: flow is in pixels, ``flow_px[..., 0]`` along x (columns), ``[..., 1]`` along y
(rows). A flow ``a_to_b`` maps the pixel centre ``p`` of image a to ``p + flow(p)`` in image b.
For a clip of keyframes, pair ``i`` joins keyframe ``i`` and ``i + 1``:

- ``forward_px[i]``  (pair, height, width, 2): keyframe i → i + 1,
- ``backward_px[i]`` (pair, height, width, 2): keyframe i + 1 → i (FlowCam's backward flow V_t),
- ``forward_valid`` / ``backward_valid`` (pair, height, width) bool: forward-backward consistent
  and landing inside the other image (Sundaram et al. 2010 test).

The stage's result (`FlowSet`, in work/flow/) keeps the fields on disk as float16 (the poses
agree with float32 flow's to well within their run-to-run spread: benchmarks/README.md) and the
masks as bool, written pair by pair from the solver threads and read back a pair or a window at
a time.
"""

from __future__ import annotations

import threading
import zipfile
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .arrays import DiskArray, array_path
from .errors import CheckpointError, ConfigError, InputError
from .runtime import available_cores
from .video import sample_bilinear, write_npz
from .workspace import read_record

VERSION = 1  # of the stage's result

# name → (OpenCV preset, finest pyramid scale or None for the preset's own). "fine" is MEDIUM
# solved down to full resolution (MEDIUM stops at half resolution and upsamples): about 3x the
# time, and sub-pixel precision that bundle adjustment turns into much less drift.
DIS_PRESETS = {
    "ultrafast": (cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, None),
    "fast": (cv2.DISOPTICAL_FLOW_PRESET_FAST, None),
    "medium": (cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, None),
    "fine": (cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, 0),
}
FLOW_METHODS = ("dis", "raft")

# forward-backward test |f + b(p + f)|^2 < ALPHA (|f|^2 + |b(p + f)|^2) + BETA  (Sundaram et al.)
FB_ALPHA = 0.01
FB_BETA = 0.5


def _gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


class DISFlow:
    """OpenCV's Dense Inverse Search flow on grayscale images (CPU, fast)."""

    name = "dis"

    def __init__(self, preset: str = "medium"):
        if preset not in DIS_PRESETS:
            raise ConfigError(f"unknown DIS preset {preset!r}", f"choose one of {', '.join(DIS_PRESETS)}")
        self.preset = preset
        opencv_preset, finest_scale = DIS_PRESETS[preset]
        self._dis = cv2.DISOpticalFlow_create(opencv_preset)
        if finest_scale is not None:
            self._dis.setFinestScale(finest_scale)

    def __call__(self, image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        """(height, width[, 3]) uint8 images → (height, width, 2) float32 flow a → b."""
        return self._dis.calc(_gray(image_a), _gray(image_b), None)

    def copy(self) -> DISFlow:
        """An independent estimator with the same settings (one per thread: DIS keeps state)."""
        return DISFlow(self.preset)


class RAFTFlow:
    """RAFT from torchvision with weights from a local file (never downloaded)."""

    name = "raft"

    def __init__(self, weights: str | Path | None, device: str = "cpu", iterations: int = 12):
        if weights is None:
            raise ConfigError(
                "--flow raft needs a local weights file",
                "pass --flow-weights PATH to a torchvision RAFT state dict (raft_large or raft_small)",
            )
        weights = Path(weights).expanduser()
        if not weights.is_file():
            raise CheckpointError(f"RAFT weights not found: {weights}")
        try:
            import torch
            from torchvision.models.optical_flow import raft_large, raft_small
        except Exception as exc:  # ImportError, or torchvision built for another torch
            raise ConfigError(
                f"--flow raft needs torchvision, which cannot be imported here ({exc.__class__.__name__}: {exc})",
                "install a torchvision matching your torch, or use the default --flow dis",
            ) from None
        try:
            state = torch.load(weights, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise CheckpointError(f"cannot read RAFT weights {weights}: {exc}") from None
        state = state.get("state_dict", state) if isinstance(state, dict) else state
        errors = []
        for build in (raft_large, raft_small):
            model = build(weights=None)
            try:
                model.load_state_dict(state)  # strict: a partial match is an error
                break
            except RuntimeError as exc:
                errors.append(str(exc).splitlines()[0])
        else:
            raise CheckpointError(
                f"{weights} is not a torchvision RAFT (large or small) state dict", "; ".join(errors)
            )
        self._torch = torch
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.iterations = iterations

    def __call__(self, image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        torch = self._torch
        height, width = image_a.shape[:2]
        pad_h, pad_w = (-height) % 8, (-width) % 8

        def prep(image):
            rgb = image if image.ndim == 3 else np.repeat(image[..., None], 3, 2)
            t = torch.from_numpy(rgb).permute(2, 0, 1)[None].float().to(self.device) / 127.5 - 1.0
            return torch.nn.functional.pad(t, (0, pad_w, 0, pad_h), mode="replicate")

        with torch.inference_mode():
            flow = self.model(prep(image_a), prep(image_b), num_flow_updates=self.iterations)[-1]
        return flow[0, :, :height, :width].permute(1, 2, 0).cpu().numpy().astype(np.float32)


def make_flow_estimator(method: str = "dis", *, preset: str = "medium", weights=None, device: str = "cpu"):
    if method == "dis":
        return DISFlow(preset)
    if method == "raft":
        return RAFTFlow(weights, device=device)
    raise ConfigError(f"unknown flow method {method!r}", f"choose one of {', '.join(FLOW_METHODS)}")


_PIXEL_GRIDS: dict = {}


def _pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """float32 column and row indices (height, width) each, kept for the last size asked for
    (read-only: callers only add to them)."""
    grid = _PIXEL_GRIDS.get((height, width))
    if grid is None:
        grid = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
        for values in grid:
            values.flags.writeable = False
        _PIXEL_GRIDS.clear()
        _PIXEL_GRIDS[(height, width)] = grid
    return grid


def warp(image: np.ndarray, flow_px: np.ndarray) -> np.ndarray:
    """Sample `image` (height, width[, c]) at p + flow(p), bilinear, border replicated."""
    grid_x, grid_y = _pixel_grid(*flow_px.shape[:2])
    return cv2.remap(
        image, grid_x + flow_px[..., 0], grid_y + flow_px[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


def consistency_mask(flow_ab: np.ndarray, flow_ba: np.ndarray) -> np.ndarray:
    """(height, width) bool: pixels of a whose flow lands inside b and comes back to itself."""
    height, width = flow_ab.shape[:2]
    grid_x, grid_y = _pixel_grid(height, width)
    return _comes_back(flow_ab, warp(flow_ba, flow_ab), grid_x, grid_y, (width, height))


def consistent_at(flow_ab: np.ndarray, flow_ba: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """`consistency_mask` at some pixels only (m, 2: integer column, row): (m,) bool."""
    height, width = flow_ab.shape[:2]
    forward = flow_ab[pixels[:, 1], pixels[:, 0]]
    back = sample_bilinear(np.ascontiguousarray(flow_ba, np.float32), pixels + 0.5 + forward)  # centres at +0.5
    return _comes_back(forward, back, pixels[:, 0], pixels[:, 1], (width, height))


def _comes_back(forward: np.ndarray, back: np.ndarray, x, y, size: tuple[int, int]) -> np.ndarray:
    """Whether flow steps `forward` (..., 2) from pixels (x, y) (indices) land inside the other
    image and the flow `back` from where they land cancels them within the bound. Inside is
    tested as step >= -0.5 - x (not x + step >= -0.5): exact in float32, no sum to round."""
    width, height = size
    step_x, step_y, back_x, back_y = forward[..., 0], forward[..., 1], back[..., 0], back[..., 1]
    # per component, not (forward**2).sum(-1): the same float32 sums, without a reduction over an axis of 2
    bound = FB_ALPHA * ((step_x * step_x + step_y * step_y) + (back_x * back_x + back_y * back_y)) + FB_BETA
    left_x, left_y = step_x + back_x, step_y + back_y
    inside = (step_x >= -0.5 - x) & (step_x <= width - 0.5 - x) & (step_y >= -0.5 - y) & (step_y <= height - 0.5 - y)
    return (left_x * left_x + left_y * left_y < bound) & inside


@dataclass
class PairFlow:
    """Forward and backward flow between consecutive keyframes (see the module docstring)."""

    forward_px: np.ndarray
    backward_px: np.ndarray
    forward_valid: np.ndarray
    backward_valid: np.ndarray
    method: str = "dis"

    @property
    def num_pairs(self) -> int:
        return len(self.forward_px)

    def resized(self, size: tuple[int, int]) -> PairFlow:
        """The same flows for images resized to (width, height): fields area-averaged and
        their vectors scaled; masks by nearest neighbour."""
        height, width = self.forward_px.shape[1:3]
        if (width, height) == tuple(size):
            return self
        scale = np.array([size[0] / width, size[1] / height], np.float32)

        def fields(flows):
            return np.stack([cv2.resize(f, tuple(size), interpolation=cv2.INTER_AREA) * scale for f in flows])

        def masks(valid):
            return np.stack([cv2.resize(v.astype(np.uint8), tuple(size), interpolation=cv2.INTER_NEAREST) > 0 for v in valid])

        return PairFlow(fields(self.forward_px), fields(self.backward_px), masks(self.forward_valid),
                        masks(self.backward_valid), self.method)

    def save(self, path: Path) -> None:
        """Cache to an .npz (flow as float16, plenty for sub-pixel accuracy below ~500 px).
        Written one array at a time, so at most one float16 copy is in memory. The flow fields
        are stored uncompressed (deflate saves a third of their size but takes 4x the time of
        writing them: 2.2 s against 0.5 s for 25 pairs at 1000x302); the masks are deflated."""
        write_npz(path, {
            "forward_px": (lambda: self.forward_px.astype(np.float16), False),
            "backward_px": (lambda: self.backward_px.astype(np.float16), False),
            "forward_valid": (lambda: self.forward_valid, True),
            "backward_valid": (lambda: self.backward_valid, True),
            "method": (lambda: np.array(self.method), False),
        })

    @staticmethod
    def load(path: Path) -> PairFlow:
        try:
            with np.load(path) as data:
                return PairFlow(
                    data["forward_px"].astype(np.float32),
                    data["backward_px"].astype(np.float32),
                    data["forward_valid"],
                    data["backward_valid"],
                    str(data["method"]),
                )
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            raise InputError(f"flow cache {path} is unreadable ({exc})", "delete it to recompute") from None


def _solve_pairs(pairs: int, estimator, solve: Callable, workers: int | None,
                 on_pair: Callable[[], None] | None) -> None:
    """`solve(k, solver)` for every pair k: in `workers` threads (default: the cores this process
    may use), each with its own copy of the estimator and OpenCV single-threaded meanwhile, where
    the estimator has a `copy()` (DIS); in order otherwise."""
    workers = min(workers or available_cores(), pairs)
    if workers < 2 or not hasattr(estimator, "copy"):
        for k in range(pairs):
            solve(k, estimator)
            if on_pair is not None:
                on_pair()
        return
    local = threading.local()

    def task(k: int) -> None:
        if not hasattr(local, "solver"):
            local.solver = estimator.copy()
        solve(k, local.solver)

    opencv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    pool = ThreadPoolExecutor(workers, thread_name_prefix="flow")
    try:
        for _ in pool.map(task, range(pairs)):
            if on_pair is not None:
                on_pair()
    finally:  # on Ctrl-C or an error, drop the queued pairs instead of solving them all first
        pool.shutdown(wait=True, cancel_futures=True)
        cv2.setNumThreads(opencv_threads)


def pair_flows(
    images: Sequence[np.ndarray], estimator, *, on_pair: Callable[[], None] | None = None,
    workers: int | None = None,
) -> PairFlow:
    """Flow both ways between consecutive images (frame, height, width, 3) uint8. The output
    arrays are allocated once (stacking lists would briefly need twice the memory).

    Estimators with a `copy()` (DIS) solve pairs in `workers` threads (default: one per CPU
    core), each with its own estimator and OpenCV single-threaded meanwhile: on 2 cores a
    quarter less time than OpenCV's own threading of one solve, and the same flow."""
    if len(images) < 2:
        raise InputError("flow needs at least two frames")
    pairs = len(images) - 1
    height, width = images[0].shape[:2]
    forward = np.empty((pairs, height, width, 2), np.float32)
    backward = np.empty_like(forward)
    fwd_valid = np.empty((pairs, height, width), bool)
    bwd_valid = np.empty_like(fwd_valid)

    def solve(k: int, solver) -> None:
        forward[k] = solver(images[k], images[k + 1])
        backward[k] = solver(images[k + 1], images[k])
        fwd_valid[k] = consistency_mask(forward[k], backward[k])
        bwd_valid[k] = consistency_mask(backward[k], forward[k])

    _solve_pairs(pairs, estimator, solve, workers, on_pair)
    return PairFlow(forward, backward, fwd_valid, bwd_valid, estimator.name)


def pose_from_matches(points_a: np.ndarray, xy_b: np.ndarray, intrinsics: np.ndarray,
                      min_inliers: int = 12) -> tuple[np.ndarray | None, np.ndarray]:
    """cam_b_from_cam_a (4, 4) from 3D points in camera a (match, 3) seen at pixels xy_b of
    camera b (PnP, RANSAC at 2 px, then Levenberg-Marquardt on the inliers), and the indices of
    the inliers; None when fewer than `min_inliers` agree."""
    none = np.zeros(0, dtype=int)
    if len(points_a) < min_inliers:
        return None, none
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points_a.astype(np.float64), xy_b.astype(np.float64), intrinsics, None, reprojectionError=2.0,
            iterationsCount=500, confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
        )
    except cv2.error:
        return None, none
    if not ok or inliers is None or len(inliers) < min_inliers:
        return None, none if inliers is None else inliers.ravel()
    idx = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(points_a[idx], xy_b[idx], intrinsics, None, rvec, tvec)
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(rvec)[0]
    out[:3, 3] = tvec.ravel()
    return out, idx


# -- the stage --------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlowOptions:
    """Which optical flow (`flowcam poses --flow, --flow-preset, --flow-weights`)."""

    flow: str = "dis"  # "dis" (OpenCV, CPU) or "raft" (torchvision + local weights)
    flow_preset: str = "fine"  # DIS preset: "fine" (default), "medium", "fast", "ultrafast"
    flow_weights: Path | None = None  # RAFT's local state dict

    def check(self) -> None:
        if self.flow not in FLOW_METHODS:
            raise ConfigError(f"--flow {self.flow!r}: choose one of {', '.join(FLOW_METHODS)}")
        if self.flow_preset not in DIS_PRESETS:
            raise ConfigError(f"--flow-preset {self.flow_preset!r}: choose one of {', '.join(DIS_PRESETS)}")

    def estimator(self, device: str):
        """The flow estimator (RAFT's weights are loaded here: a bad file is reported at once)."""
        return make_flow_estimator(self.flow, preset=self.flow_preset, weights=self.flow_weights,
                                   device="cpu" if device == "cpu" else device)


@dataclass
class FlowSet:
    """Flow both ways between consecutive keyframes, on disk (see the module docstring)."""

    folder: Path
    method: str
    size: tuple[int, int]  # (width, height)
    pairs: int
    consistent_fraction: list[float]  # per pair: share of forward pixels that are consistent
    mean_motion_px: list[float]  # per pair: mean forward flow length over consistent pixels

    def _array(self, name: str) -> DiskArray:
        return DiskArray(array_path(self.folder, name))

    def window(self, start: int, end: int) -> PairFlow:
        """The flows of keyframes start … end - 1 (pairs start … end - 2), float32 in memory."""
        pairs = slice(start, end - 1)
        return PairFlow(self._array("forward_px")[pairs].astype(np.float32),
                        self._array("backward_px")[pairs].astype(np.float32),
                        self._array("forward_valid")[pairs], self._array("backward_valid")[pairs], self.method)

    def pair(self, i: int) -> PairFlow:
        return self.window(i, i + 2)

    def one_way(self, i: int, backward: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Pair i's flow one way — keyframe i to i + 1, or `backward` — float32 (h, w, 2), and
        where it is consistent (h, w) bool."""
        side = "backward" if backward else "forward"
        return self._array(f"{side}_px")[i].astype(np.float32), self._array(f"{side}_valid")[i]

    def save(self) -> None:
        import json

        (self.folder / "flow.json").write_text(json.dumps({
            "version": VERSION, "method": self.method, "size": list(self.size), "pairs": self.pairs,
            "consistent_fraction": self.consistent_fraction, "mean_motion_px": self.mean_motion_px}, indent=1))

    @staticmethod
    def load(folder: Path) -> FlowSet:
        record = read_record(Path(folder) / "flow.json", "the flow", VERSION)
        return FlowSet(Path(folder), record["method"], tuple(record["size"]), record["pairs"],
                       record["consistent_fraction"], record["mean_motion_px"])


def compute_flow_set(images: DiskArray, estimator, folder: Path, *, workers: int | None = None,
                     on_pair: Callable[[], None] | None = None,
                     picture: tuple[int, int, int, int] | None = None) -> FlowSet:
    """Flow both ways between consecutive keyframes of `images` (frame, height, width, 3) uint8
    on disk, written into `folder` pair by pair. Estimators with a `copy()` (DIS) solve pairs in
    `workers` threads (default: the cores this process may use), each with its own estimator
    and OpenCV single-threaded meanwhile (the same flow, a quarter less time on 2 cores).
    `picture` (x0, y0, x1, y1; None: all of it): the flow of the picture alone, as if the images
    were cropped to it (zero and invalid outside), and the consistent share of its pixels — bars
    around a picture have flow that is consistent (zero both ways) and means nothing (tracks would
    start there and stand still, a cut would not look broken), and they pull the flow near the
    picture's edges towards their zero."""
    frames = len(images)
    if frames < 2:
        raise InputError("flow needs at least two frames")
    pairs = frames - 1
    height, width = images.frame_shape[:2]
    arrays = {
        "forward_px": DiskArray.create(array_path(folder, "forward_px"), (pairs, height, width, 2), np.float16),
        "backward_px": DiskArray.create(array_path(folder, "backward_px"), (pairs, height, width, 2), np.float16),
        "forward_valid": DiskArray.create(array_path(folder, "forward_valid"), (pairs, height, width), bool),
        "backward_valid": DiskArray.create(array_path(folder, "backward_valid"), (pairs, height, width), bool),
    }
    consistent = [0.0] * pairs
    motion = [0.0] * pairs
    x0, y0, x1, y1 = picture or (0, 0, width, height)
    cropped = (x0, y0, x1, y1) != (0, 0, width, height)

    def full(field: np.ndarray) -> np.ndarray:  # the picture's field in an image-sized one
        if not cropped:
            return field
        out = np.zeros((height, width, *field.shape[2:]), field.dtype)
        out[y0:y1, x0:x1] = field
        return out

    def solve(k: int, solver) -> None:
        a, b = (np.ascontiguousarray(image[y0:y1, x0:x1]) if cropped else image for image in images[k : k + 2])
        forward, backward = solver(a, b), solver(b, a)
        forward_valid = consistency_mask(forward, backward)
        arrays["forward_px"].write(k, full(forward.astype(np.float16)))
        arrays["backward_px"].write(k, full(backward.astype(np.float16)))
        arrays["forward_valid"].write(k, full(forward_valid))
        arrays["backward_valid"].write(k, full(consistency_mask(backward, forward)))
        consistent[k] = float(forward_valid.mean())
        lengths = np.sqrt((forward**2).sum(-1))
        motion[k] = float(lengths[forward_valid].mean()) if forward_valid.any() else float(lengths.mean())

    _solve_pairs(pairs, estimator, solve, workers, on_pair)
    result = FlowSet(Path(folder), estimator.name, (width, height), pairs, consistent, motion)
    result.save()
    return result


def run_flow(images: DiskArray, estimator, folder: Path, reporter, workers: int | None = None,
             picture: tuple[int, int, int, int] | None = None) -> FlowSet:
    """The stage: `compute_flow_set` into `folder`, with progress."""
    with reporter.stage(f"flow ({estimator.name})", total=len(images) - 1) as advance:
        return compute_flow_set(images, estimator, folder, workers=workers, on_pair=lambda: advance(1),
                                picture=picture)
