"""The stages of each command as plain functions over typed records.

Nothing here prints or exits: progress and warnings go through a `Reporter` (the CLI gives one
that draws tqdm bars on stderr), failures raise `FlowcamError`s.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import geometry, video
from .errors import ConfigError, GeometryError, InputError
from .flow import PairFlow, make_flow_estimator, pair_flows
from .keyframes import DEFAULT_TARGET_FRACTION, THUMBNAIL_LONG_SIDE, KeyframeChoice, select_keyframes
from .model import ClipInputs, FlowCamModel, induced_flow_residual

DEFAULT_PIXELS = 640 * 480  # default working size: about this many pixels, whatever the aspect ratio
MAX_UPSCALE = 2.0  # the default working size enlarges small inputs at most this much
BROKEN_FLOW_FRACTION = 0.2  # a keyframe pair with fewer consistent flow pixels has no usable flow
MIN_FRAME_OBSERVATIONS = 10  # a keyframe seen by fewer point tracks counts as not registered


def working_size_for(width: int, height: int, resolution: int | None) -> tuple[int, int]:
    """The working (width, height) of an input: long side `resolution` (never upscaled), or by
    default about DEFAULT_PIXELS pixels whatever the aspect ratio: 640x480 for 4:3, 739x416 for
    16:9, 1007x305 for KITTI (where a 640 px long side would leave 40 % of the pixels and double
    the drift). By default smaller inputs are upscaled, at most MAX_UPSCALE times: DIS flow on
    them tracks better (the 320x240 synthetic mp4s at 640x480: ATE 0.052 -> 0.027 % orbit,
    0.10 -> 0.076 % forward, 0.26 -> 0.25 % shake, 4.7 -> 4.0 % pan)."""
    if resolution is not None:
        return video.working_size(width, height, resolution)
    scale = min(MAX_UPSCALE, math.sqrt(DEFAULT_PIXELS / (width * height)))
    if scale <= 1:
        return video.working_size(width, height, round(max(width, height) * scale))
    return round(width * scale), round(height * scale)


# peak memory of `poses` ≈ base + bytes per keyframe pixel × keyframes × working pixels (measured
# on 7scenes, 150 keyframes at 640×480: 1.89 GB; flows both ways dominate)
MEMORY_BASE_MB = 350
MEMORY_BYTES_PER_KEYFRAME_PIXEL = 34


def memory_estimate_mb(keyframes: int, size: tuple[int, int]) -> float:
    """About how much memory (MB) `poses` needs for `keyframes` at the working size (width, height)."""
    return MEMORY_BASE_MB + keyframes * size[0] * size[1] * MEMORY_BYTES_PER_KEYFRAME_PIXEL / 2**20


def available_memory_mb() -> float | None:
    """Memory available to a new allocation (MB) where the system says (Linux, most Unixes), else None."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (AttributeError, ValueError, OSError):
        return None


class Reporter:
    """Receives progress and warnings. This base class ignores them (library use, tests)."""

    @contextlib.contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Callable[[int], None]]:
        yield lambda n=1: None

    def warn(self, message: str) -> None:
        pass


@dataclass
class InputOptions:
    """Which frames to read and at what size."""

    start: str | None = None  # first frame: a frame number, or seconds with an 's' (videos)
    end: str | None = None  # end (exclusive), same forms
    max_frames: int | None = None  # at most this many keyframes
    resolution: int | None = None  # working long side in pixels (never upscaled); None = about DEFAULT_PIXELS
    stride: int | None = None  # fixed keyframe stride instead of the dynamic choice
    flow_target: float = DEFAULT_TARGET_FRACTION  # mean flow between keyframes, fraction of diagonal
    flow: str = "dis"  # "dis" (OpenCV, CPU) or "raft" (torchvision + local weights)
    flow_weights: Path | None = None
    flow_preset: str = "fine"  # DIS preset: "fine" (default), "medium", "fast", "ultrafast"


@dataclass
class Keyframes:
    """The decoded keyframes at working resolution, with where they came from."""

    source: video.SourceInfo
    indices: list[int]  # source frame numbers
    timestamps: list[float | None]
    names: list[str]
    images: np.ndarray  # (frame, height, width, 3) uint8 RGB at working resolution
    choice: KeyframeChoice
    decode: video.DecodeStats
    frames_in_range: int
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def working_size(self) -> tuple[int, int]:
        """(width, height) of `images`."""
        return self.images.shape[2], self.images.shape[1]


def decode_keyframes(path: Path | video.FrameSource, options: InputOptions, reporter: Reporter = Reporter()) -> Keyframes:
    """Stream the input (a path, or a source already opened) once for thumbnails, choose
    keyframes, decode those at working size."""
    source = path if isinstance(path, video.FrameSource) else video.FrameSource(path)
    path = source.path
    info = source.info
    frame_range = video.FrameRange.parse(options.start, options.end)
    stats = video.DecodeStats()
    timings: dict[str, float] = {}

    tick = time.perf_counter()
    thumb_size = video.working_size(info.width, info.height, THUMBNAIL_LONG_SIDE)
    thumbnails, indices = [], []
    with reporter.stage("decode", total=info.frame_count) as advance:
        for frame in source.frames(frame_range, stats=stats):
            thumbnails.append(video.to_gray(video.resize(frame.image, thumb_size)))
            indices.append(frame.index)
            advance(1)
    timings["decode"] = time.perf_counter() - tick
    for message in stats.warnings:
        reporter.warn(message)
    if not thumbnails:
        raise InputError(
            f"no decodable frames in {path}" + (" in the requested range" if frame_range != video.FrameRange() else ""),
            "check --start/--end against the video's length" if frame_range != video.FrameRange() else None,
        )
    if len(thumbnails) == 1:
        raise InputError(
            f"{path} gives a single frame; camera poses need a video or at least 3 images with camera motion"
        )

    tick = time.perf_counter()
    with reporter.stage("keyframes", total=None):
        choice = select_keyframes(
            thumbnails, target_fraction=options.flow_target, stride=options.stride, max_frames=options.max_frames
        )
    timings["keyframes"] = time.perf_counter() - tick
    chosen = [indices[p] for p in choice.positions]
    size = working_size_for(info.width, info.height, options.resolution)
    needed, available = memory_estimate_mb(len(chosen), size), available_memory_mb()
    if available is not None and needed > available:
        choice.warnings.append(
            f"{len(chosen)} keyframes at {size[0]}x{size[1]} need about {needed / 1024:.1f} GB of memory and "
            f"{available / 1024:.1f} GB is available: lower --resolution, cap --max-frames, or split the video "
            "with --start/--end"
        )
    for message in choice.warnings:
        reporter.warn(message)

    images, timestamps, names = [], [], []
    tick = time.perf_counter()
    with reporter.stage("load keyframes", total=len(chosen)) as advance:
        for frame in source.frames(frame_range, only=set(chosen)):
            images.append(video.resize(frame.image, size))
            timestamps.append(frame.timestamp_s)
            names.append(frame.name)
            advance(1)
    timings["load keyframes"] = time.perf_counter() - tick
    if len(images) != len(chosen):
        raise InputError(f"{path} changed while reading: {len(chosen)} keyframes chosen, {len(images)} decoded")
    return Keyframes(
        source=info,
        indices=chosen,
        timestamps=timestamps,
        names=names,
        images=np.stack(images),
        choice=choice,
        decode=stats,
        frames_in_range=len(thumbnails),
        timings=timings,
    )


def compute_flow(images: np.ndarray, estimator, reporter: Reporter = Reporter()) -> PairFlow:
    """Flow between consecutive keyframes, with progress."""
    with reporter.stage(f"flow ({estimator.name})", total=len(images) - 1) as advance:
        return pair_flows(images, estimator, on_pair=lambda: advance(1))


# -- poses ------------------------------------------------------------------------------------


@dataclass
class PosesOptions(InputOptions):
    """Options of `flowcam poses` beyond reading the input."""

    focal: float | None = None  # focal length in pixels of the input video
    fov: float | None = None  # horizontal field of view in degrees
    intrinsics: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy in input pixels
    model: Path | None = None  # checkpoint; None = the shipped default
    device: str = "auto"
    window: int = 15  # keyframes per feed-forward window
    overlap: int = 3  # keyframes shared by consecutive windows (>= 2)
    refine: str = "ba"  # "ba": bundle adjustment over flow tracks; "none": feed-forward only
    depth_size: int = 64  # long side of the rendered depth maps (upsampled to working size)
    image_size: str = "original"  # written images: "original" input size or "working" size
    text: bool = False  # also write the COLMAP model as text
    dense_depth: bool = False  # also write COLMAP dense depth maps (stereo/depth_maps/*.bin)
    overwrite: bool = False  # replace an existing output folder written by flowcam
    finetune_steps: int = 0  # test-time adaptation steps before the final estimate


def _input_intrinsics(options: PosesOptions, info: video.SourceInfo) -> np.ndarray | None:
    """User-given intrinsics in pixels of the input, or None when they must be estimated."""
    given = [name for name in ("focal", "fov", "intrinsics") if getattr(options, name) is not None]
    if len(given) > 1:
        raise ConfigError(f"give only one of --focal, --fov, --intrinsics (got {', '.join('--' + g for g in given)})")
    cx, cy = info.width / 2, info.height / 2
    if options.intrinsics is not None:
        fx, fy, cx, cy = options.intrinsics
    elif options.focal is not None:
        fx = fy = options.focal
    elif options.fov is not None:
        if not 1 < options.fov < 179:
            raise ConfigError(f"--fov {options.fov} is not a horizontal field of view in degrees (1-179)")
        fx = fy = info.width / 2 / math.tan(math.radians(options.fov) / 2)
    else:
        return None
    if fx <= 0 or fy <= 0:
        raise ConfigError("focal lengths must be positive pixels")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)


def _scale_to(intrinsics: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics (numpy) for an image resized from (width, height) to (width, height)."""
    k = torch.from_numpy(np.asarray(intrinsics, np.float64))
    return geometry.scale_intrinsics(k, tuple(from_size)[::-1], tuple(to_size)[::-1]).numpy()


def working_intrinsics(summary: dict) -> np.ndarray:
    """K (3, 3) at the working size, as a result's summary.json records it."""
    k = summary["intrinsics_working"]
    return np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1]], np.float64)


def model_resolution(checkpoint) -> int:
    """The long side the network was trained at (it runs at that size)."""
    train = checkpoint.metadata.get("train_config", {})
    return int(max(train.get("width", 128), train.get("height", 96)))


def clip_tensors(images: np.ndarray, flows: PairFlow, intrinsics: np.ndarray, device) -> ClipInputs:
    """Numpy keyframes and flows → the network's clip inputs on `device`."""
    return ClipInputs.from_pair_flow(
        images=torch.from_numpy(images).permute(0, 3, 1, 2).float().div(255.0).to(device),
        forward_px=torch.from_numpy(flows.forward_px).to(device),
        backward_px=torch.from_numpy(flows.backward_px).to(device),
        forward_valid=torch.from_numpy(flows.forward_valid).to(device),
        backward_valid=torch.from_numpy(flows.backward_valid).to(device),
        intrinsics=torch.from_numpy(np.asarray(intrinsics, np.float32)).to(device),
    )


def network_clip(images: np.ndarray, flows: PairFlow, intrinsics: np.ndarray | None, checkpoint,
                 device) -> tuple[ClipInputs, tuple[int, int]]:
    """Keyframes (frame, height, width, 3) and flows at the working size, resized to the
    checkpoint's training resolution, as the network's clip, and that (width, height). The
    working-size `intrinsics` are scaled along (None: an identity placeholder, set later)."""
    size = (images.shape[2], images.shape[1])
    model_size = video.working_size(size[0], size[1], model_resolution(checkpoint))
    k = np.eye(3) if intrinsics is None else _scale_to(intrinsics, size, model_size)
    clip = clip_tensors(np.stack([video.resize(im, model_size) for im in images]), flows.resized(model_size), k, device)
    return clip, model_size


def window_starts(frames: int, window: int, overlap: int) -> list[int]:
    """Start keyframe of each window: consecutive windows share `overlap` keyframes, every
    keyframe is covered, the last window ends at the last keyframe (deterministic)."""
    if window < 3 or not 2 <= overlap < window:
        raise ConfigError(f"--window {window} / --overlap {overlap}: need window >= 3 and 2 <= overlap < window")
    if frames <= window:
        return [0]
    starts = list(range(0, frames - window + 1, window - overlap))
    if starts[-1] + window < frames:
        starts.append(frames - window)
    return starts


def _focal_score(model: FlowCamModel, clip: ClipInputs, features, focal: float, size) -> float:
    """Mean robust pose-induced-flow residual (px) with the focal length `focal`."""
    height, width = size
    k = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]], dtype=clip.images.dtype,
                     device=clip.images.device)
    estimate = model.estimate_poses(clip, features, intrinsics=k, grid=16)
    residual, mask = induced_flow_residual(estimate, k)
    error = residual.norm(dim=-1).clamp(max=10.0)  # robust: a wrong match counts at most 10 px
    per_pair = (error * mask).sum(-1) / mask.sum(-1).clamp_min(1)
    moving = (estimate.matched - estimate.pixels).norm(dim=-1).mean(-1) > 0.5  # pairs with motion
    chosen = per_pair[moving] if moving.any() else per_pair
    return float(chosen.mean())


@torch.no_grad()
def estimate_intrinsics(model: FlowCamModel, clip: ClipInputs, max_pairs: int = 6) -> tuple[np.ndarray, dict]:
    """Focal length by a sweep over field-of-view candidates scored by the pose-induced flow
    error (principal point at the centre), seeded by the network's FOV regressor, refined by a
    golden-section search around the best candidate. Scored on the `max_pairs` consecutive
    keyframe pairs of `clip` with the most motion (parallax)."""
    height, width = clip.size
    motion = clip.flow_to_prev[1:].norm(dim=-1).mean((-2, -1))
    if len(motion) > max_pairs:  # a sub-clip of consecutive pairs around the most motion
        centre = int(torch.argmax(torch.nn.functional.avg_pool1d(motion[None, None], max_pairs, 1)[0, 0]))
        clip = clip.subset(slice(centre, centre + max_pairs + 1))
    features, coarse = model.encode(clip)
    regressed_fov = float(model.predict_fov_deg(coarse[:1])[0])

    def focal_of(fov_deg):
        return width / 2 / math.tan(math.radians(fov_deg) / 2)

    candidates = sorted({focal_of(f) for f in np.geomspace(25, 120, 9)} | {focal_of(regressed_fov)})
    scores = {f: _focal_score(model, clip, features, f, (height, width)) for f in candidates}
    best = min(scores, key=scores.get)
    i = candidates.index(best)
    lo, hi = math.log(candidates[max(i - 1, 0)]), math.log(candidates[min(i + 1, len(candidates) - 1)])
    golden = (math.sqrt(5) - 1) / 2
    a, b = hi - golden * (hi - lo), lo + golden * (hi - lo)
    fa = _focal_score(model, clip, features, math.exp(a), (height, width))
    fb = _focal_score(model, clip, features, math.exp(b), (height, width))
    for _ in range(6):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - golden * (hi - lo)
            fa = _focal_score(model, clip, features, math.exp(a), (height, width))
        else:
            lo, a, fa = a, b, fb
            b = lo + golden * (hi - lo)
            fb = _focal_score(model, clip, features, math.exp(b), (height, width))
    scores[math.exp(a)], scores[math.exp(b)] = fa, fb
    focal = min(scores, key=scores.get)  # the best focal length actually scored
    fov = math.degrees(2 * math.atan(width / 2 / focal))
    info = {
        "method": "estimated: FOV regressor + focal sweep scored by pose-induced flow error",
        "regressor_fov_deg": regressed_fov,
        "sweep_fov_deg": fov,
        "sweep": [{"fov_deg": math.degrees(2 * math.atan(width / 2 / f)), "residual_px": s}
                  for f, s in sorted(scores.items())],
    }
    return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]]), info


@torch.no_grad()
def infer_windows(model: FlowCamModel, clip: ClipInputs, *, window: int, overlap: int, depth_size: int,
                  reporter: Reporter = Reporter(), use_confidence: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
    """Feed-forward poses and depth for all keyframes, window by window, windows chained by a
    Sim(3) fit on their shared keyframes. Returns world_from_cam (frame, 4, 4) float64,
    depth (frame, hd, wd) float32 and diagnostics. `use_confidence=False` weighs every
    consistent flow match equally (the paper's ablation)."""
    frames = clip.images.shape[0]
    height, width = clip.size
    starts = window_starts(frames, window, overlap)
    scale = depth_size / max(height, width)
    hd, wd = max(2, round(height * scale)), max(2, round(width * scale))
    ys = (torch.arange(hd, dtype=clip.images.dtype, device=clip.images.device) + 0.5) * height / hd
    xs = (torch.arange(wd, dtype=clip.images.dtype, device=clip.images.device) + 0.5) * width / wd
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    depth_pixels = torch.stack([gx.flatten(), gy.flatten()], -1)

    world = np.zeros((frames, 4, 4))
    depth = np.zeros((frames, hd, wd), np.float32)
    done = np.zeros(frames, bool)
    invalid_pairs: list[int] = []
    alignments = []
    with reporter.stage("model", total=frames) as advance:
        for start in starts:
            end = min(start + window, frames)
            sub = clip.subset(slice(start, end))
            features, _ = model.encode(sub)
            estimate = model.estimate_poses(sub, features, use_confidence=use_confidence)
            rel = estimate.cam_prev_from_cam.double().cpu().numpy()
            ok = estimate.valid.cpu().numpy()
            for k in np.flatnonzero(~ok):  # an ill-posed pair: assume the motion of its neighbour
                if start + int(k) + 1 not in invalid_pairs:  # windows overlap: count each pair once
                    invalid_pairs.append(start + int(k) + 1)
                neighbours = [j for j in (k - 1, k + 1) if 0 <= j < len(ok) and ok[j]]
                rel[k] = rel[neighbours[0]] if neighbours else np.eye(4)
            local = geometry.chain_relative(torch.from_numpy(rel)).numpy()
            shared = np.flatnonzero(done[start:end])
            if len(shared) == 0:
                a_from_b = np.eye(4)
            else:
                world_a = torch.from_numpy(world[start + shared])
                world_b = torch.from_numpy(local[shared])
                try:
                    a_from_b = geometry.sim3_from_shared_frames(world_a, world_b).numpy()
                except GeometryError:  # shared cameras at one place (rotation only): rigid, scale 1
                    a_from_b = world[start + shared[0]] @ np.linalg.inv(local[shared[0]])
            s = float(np.cbrt(np.linalg.det(a_from_b[:3, :3])))
            alignments.append({"start": start, "end": end, "scale": s})
            placed = geometry.apply_sim3(torch.from_numpy(a_from_b), torch.from_numpy(local)).numpy()
            new = np.flatnonzero(~done[start:end])
            if len(new):
                pixels = depth_pixels.expand(len(new), -1, -1)
                rendered = model.render_single(features[new], sub.images[new], pixels, sub.intrinsics)
                z = rendered.depth.reshape(len(new), hd, wd).float().cpu().numpy() * s
                opacity = rendered.opacity.reshape(len(new), hd, wd).float().cpu().numpy()
                z[opacity < 0.5] = 0.0  # rays mostly passing the far plane hit nothing: invalid
                for j, k in enumerate(new):
                    world[start + k] = placed[k]
                    depth[start + k] = z[j]
                done[start + new] = True
                advance(len(new))
    return world, depth, {"windows": alignments, "invalid_pairs": invalid_pairs}


def upsample_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(frame, hd, wd) → (frame, height, width) by normalised bilinear interpolation: valid
    (> 0) pixels are averaged among themselves, so invalid ones never pull depths towards 0
    at object borders; pixels with less than half valid support stay 0 (invalid)."""
    out = np.zeros((len(depth), size[1], size[0]), np.float32)
    for i, d in enumerate(depth):
        valid = (d > 0).astype(np.float32)
        weight = video.resize(valid, size)
        total = video.resize(d * valid, size)
        out[i] = np.where(weight > 0.5, total / np.maximum(weight, 1e-6), 0.0)
    return out


def rescale_depth_to_points(depth: np.ndarray, observations: list[tuple[np.ndarray, np.ndarray]],
                            size: tuple[int, int]) -> list[float]:
    """Scale each frame's depth map so it agrees with the refined sparse points (median ratio of
    the points' z in that camera to the depth map at their observations). Returns the factors."""
    factors = []
    for frame, (xy, z_points) in enumerate(observations):
        col = np.clip(xy[:, 0].astype(int), 0, size[0] - 1)
        row = np.clip(xy[:, 1].astype(int), 0, size[1] - 1)
        z_map = depth[frame, row, col]
        ok = (z_map > 0) & (z_points > 0)
        factor = float(np.median(z_points[ok] / z_map[ok])) if ok.sum() >= 5 else 1.0
        depth[frame] *= factor
        factors.append(factor)
    return factors


@dataclass
class Scene:
    """The estimate at the working resolution: what every exporting command writes."""

    world_from_cam: np.ndarray  # (frame, 4, 4) float64
    intrinsics: np.ndarray  # (3, 3)
    depth: np.ndarray  # (frame, height, width) float32 z-depth, 0 = invalid
    refinement: object  # refine.Refinement (holds the pycolmap model)
    diagnostics: dict
    warnings: list[str]
    timings: dict


def estimate_scene(model: FlowCamModel, clip: ClipInputs, images: np.ndarray, flows: PairFlow, intrinsics: np.ndarray,
                   indices: list[int], *, intrinsics_given: bool, static: bool, options: PosesOptions,
                   reporter: Reporter = Reporter()) -> Scene:
    """Feed-forward poses and depth in windows (the network's `clip` at its own resolution),
    then the sparse model and (optionally) bundle adjustment at the working resolution of
    `images` (frame, height, width, 3), `flows` and `intrinsics`."""
    from . import colmap, export, refine

    timings: dict[str, float] = {}
    warnings: list[str] = []
    frames = len(indices)
    size = (images.shape[2], images.shape[1])

    tick = time.perf_counter()
    world_from_cam, depth_low, diagnostics = infer_windows(
        model, clip, window=options.window, overlap=options.overlap, depth_size=options.depth_size, reporter=reporter
    )
    if diagnostics["invalid_pairs"]:
        warnings.append(
            f"the pose solve was ill-posed for {len(diagnostics['invalid_pairs'])} keyframe pair(s) "
            f"(too few consistent flow matches); their motion was taken from a neighbour"
        )
    consistent = flows.forward_valid.reshape(len(flows.forward_valid), -1).mean(1)
    diagnostics["flow_consistent_fraction"] = [round(float(c), 3) for c in consistent]
    broken = [int(i) for i in np.flatnonzero(consistent < BROKEN_FLOW_FRACTION)] if not static else []
    links = []
    if broken:  # a jump or cut: reconnect with wide-baseline feature matches where possible
        world_from_cam, links, diagnostics["bridges"] = refine.bridge_broken_pairs(
            world_from_cam, intrinsics, images, depth_low, broken)
        failed = [b["pair"] for b in diagnostics["bridges"] if not b["bridged"]]
        named = ", ".join(f"{indices[a]}→{indices[b]}" for a, b in failed[:5]) + ("…" if len(failed) > 5 else "")
        if len(links):
            warnings.append(f"optical flow failed between {len(broken)} keyframe pair(s); {len(links)} reconnected "
                            f"with SIFT matches")
        if failed:
            warnings.append(
                f"optical flow failed between keyframes {named} (under {100 * BROKEN_FLOW_FRACTION:.0f} % of pixels "
                f"consistent) and feature matching could not bridge them: the path may be wrong there — a cut in "
                f"the video? split it there, or lower --flow-target"
            )
    if static:
        world_from_cam = np.repeat(np.eye(4)[None], frames, 0)
        warnings.append("static camera: all keyframes get the same pose; depth comes from single views")
    depth = upsample_depth(depth_low, size)
    timings["model"] = time.perf_counter() - tick

    tick = time.perf_counter()
    names = [export.image_name(i) for i in indices]
    adjust = options.refine == "ba" and not static
    with reporter.stage("bundle adjustment" if adjust else "sparse points"):
        refinement = refine.sparse_model(world_from_cam, intrinsics, size, names, images, depth_low, flows,
                                         adjust=adjust, refine_focal=not intrinsics_given, links=links)
        runs = refinement.stats.get("bundle_adjustment")
        if adjust and (not runs or not all(r["usable"] for r in runs)):
            warnings.append("bundle adjustment did not give a usable solution (or had too few tracks to run); "
                            "kept the feed-forward poses")
            adjust = False
            refinement = refine.sparse_model(world_from_cam, intrinsics, size, names, images, depth_low, flows,
                                             adjust=False, refine_focal=False, links=links)
    if refinement.stats["points3D"] == 0:
        raise GeometryError(
            "no 3D points could be triangulated from the flow tracks",
            "the video may be too short, too blurry or without texture",
        )
    observations = colmap.point_observations(refinement.reconstruction, frames)
    refinement.stats["depth_rescale_per_frame"] = rescale_depth_to_points(depth, observations, size) if adjust else None
    counts = np.array([len(z) for _, z in observations])
    refinement.stats["observations_per_frame"] = counts.tolist()
    weak = [indices[i] for i in np.flatnonzero(counts < MIN_FRAME_OBSERVATIONS)] if not static else []
    if len(weak) > frames / 2:
        raise GeometryError(
            f"the estimate is unusable: {len(weak)} of {frames} keyframes are seen by fewer than "
            f"{MIN_FRAME_OBSERVATIONS} consistent point tracks",
            "the video may lack texture or parallax, or have cuts; try another clip, a lower --flow-target, "
            "or --stride 1",
        )
    if weak:
        warnings.append(f"{len(weak)} keyframe(s) are weakly constrained (fewer than {MIN_FRAME_OBSERVATIONS} "
                        f"point tracks): {weak[:8]}{'…' if len(weak) > 8 else ''}")
    diagnostics["weak_keyframes"] = weak
    refinement.stats["mode"] = options.refine if adjust or options.refine == "none" else "none (fallback)"
    timings["refine"] = time.perf_counter() - tick
    for message in warnings:
        reporter.warn(message)
    return Scene(refinement.world_from_cam, refinement.intrinsics, depth, refinement, diagnostics, warnings, timings)


def scene_summary(scene: Scene, written_intrinsics: np.ndarray) -> dict:
    """The parts of summary.json that describe an estimate."""
    k, w = scene.intrinsics, written_intrinsics
    width = scene.depth.shape[2]
    return {
        "frames_registered": len(scene.world_from_cam) - len(scene.diagnostics.get("weak_keyframes", [])),
        "intrinsics_working": {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]},
        "intrinsics_written": {"fx": w[0, 0], "fy": w[1, 1], "cx": w[0, 2], "cy": w[1, 2]},
        "fov_deg": math.degrees(2 * math.atan(width / 2 / k[0, 0])),
        "depth_size": [scene.depth.shape[2], scene.depth.shape[1]],
        "scale": "arbitrary (monocular): the network's depth units; poses, points3D and depth maps share them",
        "windows": scene.diagnostics["windows"],
        "refinement": scene.refinement.stats,
    }


def write_result(out: Path, *, overwrite: bool, scene: Scene, indices: list[int], images_out, size_out, flows: PairFlow,
                 keyframe_images: np.ndarray, summary: dict, text: bool, dense_depth: bool,
                 reporter: Reporter = Reporter(), extra_files: dict[str, Path] | None = None) -> dict:
    """Write the whole output folder atomically; `summary` is completed with the estimate's
    parts and returned. `extra_files`: name in the folder → file to copy in (checkpoints)."""
    from . import export

    tick = time.perf_counter()
    working_size = (keyframe_images.shape[2], keyframe_images.shape[1])
    with export.AtomicFolder(out, overwrite) as folder:
        with reporter.stage("export", total=len(indices)) as advance:
            files = export.write_scene(
                folder.path, indices=indices, images_out=images_out, size_out=size_out, working_size=working_size,
                world_from_cam=scene.world_from_cam, reconstruction=scene.refinement.reconstruction,
                depth=scene.depth, text=text, dense_depth=dense_depth, on_image=lambda: advance(1),
            )
        cache = folder.path / "cache"
        cache.mkdir()
        flows.save(cache / "flow.npz")
        video.write_npz(cache / "keyframes.npz", {"images": (lambda: keyframe_images, True),
                                                  "indices": (lambda: np.array(indices), True)})
        for name, source in (extra_files or {}).items():
            (folder.path / name).parent.mkdir(parents=True, exist_ok=True)
            if Path(source).is_dir():
                shutil.copytree(source, folder.path / name)
            else:
                shutil.copy2(source, folder.path / name)
        summary.update(scene_summary(scene, files["intrinsics_written"]))
        summary["warnings"] = summary.get("input_warnings", []) + scene.warnings
        summary.setdefault("timings_s", {}).update({k: round(v, 3) for k, v in scene.timings.items()})
        summary["timings_s"]["export"] = round(time.perf_counter() - tick, 3)
        summary["cache"] = {"flow": "cache/flow.npz", "keyframes": "cache/keyframes.npz"}
        export.write_summary(folder.path, summary)
        folder.commit()
    return summary


def run_poses(video_path: Path, out: Path, options: PosesOptions, reporter: Reporter = Reporter()) -> dict:
    """`flowcam poses`: every stage from decoding to the written folder. Returns the summary."""
    from . import export
    from .model import load_checkpoint, resolve_device

    started = time.perf_counter()
    out = Path(out)
    export.check_output(out, options.overwrite)  # fail before any heavy work
    if options.refine not in ("ba", "none"):
        raise ConfigError(f"--refine {options.refine!r}: choose 'ba' or 'none'")
    if options.image_size not in ("original", "working"):
        raise ConfigError(f"--image-size {options.image_size!r}: choose 'original' or 'working'")
    window_starts(options.window * 2, options.window, options.overlap)  # validate early
    if not 0 < options.flow_target < 0.5:
        raise ConfigError(f"--flow-target {options.flow_target} must be a fraction of the diagonal in (0, 0.5)")
    source = video.FrameSource(video_path)
    given = _input_intrinsics(options, source.info)
    device = resolve_device(options.device)
    estimator = make_flow_estimator(options.flow, preset=options.flow_preset, weights=options.flow_weights,
                                    device=str(device))
    checkpoint = load_checkpoint(options.model, device=device)
    model = checkpoint.model

    keyframes = decode_keyframes(source, options, reporter)
    info, size, frames = keyframes.source, keyframes.working_size, len(keyframes.indices)
    static = keyframes.choice.static
    if frames < 3 and not static:
        raise InputError(
            f"only {frames} keyframes could be chosen from {keyframes.frames_in_range} frames; poses need at least 3",
            "use a longer clip, or lower --flow-target (or --stride 1) to take more frames",
        )
    tick = time.perf_counter()
    flows = compute_flow(keyframes.images, estimator, reporter)
    timings = keyframes.timings
    timings["flow"] = time.perf_counter() - tick

    tick = time.perf_counter()
    input_warnings: list[str] = []
    clip, model_size = network_clip(keyframes.images, flows, None, checkpoint, device)
    if given is not None:
        intrinsics = _scale_to(given, (info.width, info.height), size)
        intrinsics_info = {"method": "given", "input_pixels": given[[0, 1, 0, 1], [0, 1, 2, 2]].tolist()}
    elif static:
        focal = size[0] / 2 / math.tan(math.radians(30))
        intrinsics = np.array([[focal, 0, size[0] / 2], [0, focal, size[1] / 2], [0, 0, 1]])
        intrinsics_info = {"method": "assumed: 60° horizontal field of view (a static camera cannot tell)"}
        input_warnings.append("static camera: the focal length cannot be estimated; assumed a 60° field of view")
        reporter.warn(input_warnings[-1])
    else:
        with reporter.stage("intrinsics"):
            model_k, intrinsics_info = estimate_intrinsics(model, clip)  # on the pairs with the most motion
        intrinsics = _scale_to(model_k, model_size, size)
        if options.refine == "ba":
            intrinsics_info["method"] += ", refined by bundle adjustment"
    clip.intrinsics = torch.from_numpy(_scale_to(intrinsics, size, model_size).astype(np.float32)).to(device)
    timings["intrinsics"] = time.perf_counter() - tick

    finetune_info, extra_files = None, {}
    if options.finetune_steps > 0:
        from .finetune import FinetuneOptions, adapt
        from .model import save_checkpoint

        tick = time.perf_counter()
        model, finetune_info = adapt(model, clip, options=FinetuneOptions(steps=options.finetune_steps),
                                     reporter=reporter)
        if finetune_info["interrupted"]:
            raise KeyboardInterrupt
        timings["finetune"] = time.perf_counter() - tick
        finetune_info["base_model"] = _model_path(options.model)
        finetune_info["checkpoint"] = FINETUNE_CHECKPOINT
        # the adapted weights go into the result (render uses them); written to a temporary file first
        adapted = Path(tempfile.mkdtemp(prefix=".flowcam-ft-", dir=out.parent if out.parent.exists() else None))
        save_checkpoint(adapted / "checkpoint.pt", model, step=finetune_info["steps"],
                        metadata={"train_config": checkpoint.metadata.get("train_config"),
                                  "base_model": finetune_info["base_model"]})
        extra_files[FINETUNE_CHECKPOINT] = adapted / "checkpoint.pt"

    scene = estimate_scene(model, clip, keyframes.images, flows, intrinsics, keyframes.indices,
                           intrinsics_given=given is not None, static=static, options=options, reporter=reporter)

    out_size = (info.width, info.height) if options.image_size == "original" else size
    if options.image_size == "original":
        source = video.FrameSource(video_path)
        frame_range = video.FrameRange.parse(options.start, options.end)
        images_out = (f.image for f in source.frames(frame_range, only=set(keyframes.indices)))
    else:
        images_out = iter(keyframes.images)
    summary = {
        "flowcam_version": _version(),
        "command": "poses",
        "input": {
            "path": str(Path(video_path).resolve()),
            "kind": info.kind,
            "size": [info.width, info.height],
            "fps": info.fps,
            "frames_in_range": keyframes.frames_in_range,
            "frames_unreadable": keyframes.decode.skipped_unreadable,
        },
        "settings": _settings(options),
        "model": {"checkpoint": str(options.model) if options.model else "default (shipped)", "step": checkpoint.step},
        "keyframes": {
            "indices": keyframes.indices,
            "timestamps_s": keyframes.timestamps,
            "names": keyframes.names,
            "method": keyframes.choice.method,
            "target_fraction": keyframes.choice.target_fraction,
            "motion_fraction": keyframes.choice.motion_fraction,
            "static": static,
        },
        "frames_total": frames,
        "working_size": list(size),
        "written_image_size": list(out_size),
        "intrinsics": intrinsics_info,
        "intrinsics_given": given is not None,
        "finetune": finetune_info,
        "input_warnings": keyframes.decode.warnings + keyframes.choice.warnings + input_warnings,
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
    try:
        write_result(out, overwrite=options.overwrite, scene=scene, indices=keyframes.indices, images_out=images_out,
                     size_out=out_size, flows=flows, keyframe_images=keyframes.images, summary=summary,
                     text=options.text, dense_depth=options.dense_depth, reporter=reporter, extra_files=extra_files)
    finally:
        for path in extra_files.values():
            shutil.rmtree(path.parent, ignore_errors=True)
    summary["timings_s"]["total"] = round(time.perf_counter() - started, 3)
    export.write_summary(out, summary)
    return summary


def _settings(options) -> dict:
    from dataclasses import asdict

    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(options).items()}


def _version() -> str:
    from . import __version__

    return __version__


# -- finetune ---------------------------------------------------------------------------------


def parse_duration(text: str | None) -> float | None:
    """'90s', '10m', '1h30m', '45' (seconds) → seconds."""
    if text is None:
        return None
    import re

    match = re.fullmatch(r"\s*(?:(\d+(?:\.\d+)?)h)?\s*(?:(\d+(?:\.\d+)?)m)?\s*(?:(\d+(?:\.\d+)?)s?)?\s*", text.lower())
    if not match or not any(match.groups()):
        raise ConfigError(f"--time {text!r} is not a duration", "write e.g. 90s, 10m or 1h30m")
    hours, minutes, seconds = (float(g) if g else 0.0 for g in match.groups())
    return hours * 3600 + minutes * 60 + seconds


def read_result(folder: Path) -> dict:
    """summary.json of a folder written by `flowcam poses` (or `finetune`), checked."""
    import json

    folder = Path(folder)
    path = folder / "summary.json"
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder", "give the --out folder of 'flowcam poses'")
    if not path.is_file():
        raise InputError(f"{folder} was not written by 'flowcam poses' (no summary.json)",
                         "run 'flowcam poses VIDEO --out DIR' first")
    try:
        summary = json.loads(path.read_text())
    except ValueError as exc:
        raise InputError(f"{path} is not valid JSON ({exc})") from None
    if summary.get("command") not in ("poses", "finetune") or "keyframes" not in summary:
        raise InputError(f"{path} does not describe a 'flowcam poses' result")
    return summary


def load_cached_inputs(folder: Path, summary: dict, video_path: Path | None,
                       reporter: Reporter = Reporter()) -> tuple[np.ndarray, PairFlow]:
    """The keyframes (working size) and flows of a result: from its cache, or decoded again from
    the source video (at `video_path`, or where the summary says it was)."""
    cache = folder / "cache"
    indices = summary["keyframes"]["indices"]
    if (cache / "keyframes.npz").is_file() and (cache / "flow.npz").is_file():
        try:
            with np.load(cache / "keyframes.npz") as data:
                images, cached = data["images"], data["indices"].tolist()
            if cached == indices:
                return images, PairFlow.load(cache / "flow.npz")
        except (OSError, ValueError, KeyError, InputError) as exc:  # a damaged cache: decode again
            reporter.warn(f"ignoring the damaged cache in {cache} ({exc})")
    source_path = Path(video_path or summary["input"]["path"])
    if not source_path.exists():
        raise InputError(
            f"the cache in {cache} is missing and the source video is not at {source_path}",
            "pass --video PATH to where the video is now",
        )
    settings = summary["settings"]
    source = video.FrameSource(source_path)
    size = tuple(summary["working_size"])
    frame_range = video.FrameRange.parse(settings.get("start"), settings.get("end"))
    with reporter.stage("load keyframes", total=len(indices)) as advance:
        images = []
        for frame in source.frames(frame_range, only=set(indices)):
            images.append(video.resize(frame.image, size))
            advance(1)
    if len(images) != len(indices):
        raise InputError(f"{source_path} does not hold the keyframes {folder} was made from",
                         "was the video replaced? pass --video PATH to the original")
    images = np.stack(images)
    estimator = make_flow_estimator(settings.get("flow", "dis"), preset=settings.get("flow_preset", "fine"),
                                    weights=settings.get("flow_weights"))
    return images, compute_flow(images, estimator, reporter)


@dataclass
class FinetuneCommand:
    """Options of `flowcam finetune`."""

    steps: int | None = 200
    time: str | None = None  # wall-clock budget, e.g. "10m"
    lr: float = 5e-5
    clip_frames: int = 6
    checkpoint_every: int = 50
    resume: bool = False
    video: Path | None = None  # where the source video is now (only needed without the cache)
    device: str = "auto"


FINETUNE_CHECKPOINT = "finetune/checkpoint.pt"


def _read_or_fail(path: Path) -> np.ndarray:
    image = video.read_image(path)
    if image is None:
        raise InputError(f"cannot decode {path}", "run 'flowcam poses' again to rewrite the folder")
    return image


def _model_path(value) -> str | None:
    """A checkpoint path as recorded in a summary; None (or the string 'None') = the shipped model."""
    return None if value in (None, "None", "") else str(value)


def run_finetune(folder: Path, command: FinetuneCommand, reporter: Reporter = Reporter()) -> dict:
    """`flowcam finetune DIR`: adapt the network to the scene, then rewrite every export.

    The adapted checkpoint is saved to DIR/finetune/checkpoint.pt every `checkpoint_every`
    steps (and on Ctrl-C, after which DIR's results stay as they were: resume with
    `resume=True`). The new result replaces DIR atomically once complete; its summary keeps
    the previous one's key numbers under "previous"."""
    from . import export
    from .finetune import AdaptState, FinetuneOptions, adapt
    from .model import load_checkpoint, resolve_device, save_checkpoint

    started = time.perf_counter()
    folder = Path(folder)
    previous = read_result(folder)
    settings = previous["settings"]
    device = resolve_device(command.device)
    checkpoint_path = folder / FINETUNE_CHECKPOINT
    if command.resume:
        if not checkpoint_path.is_file():
            raise ConfigError(f"--resume: no fine-tuning checkpoint at {checkpoint_path}")
        checkpoint = load_checkpoint(checkpoint_path, device=device)
        state = AdaptState(checkpoint.step, checkpoint.optimizer_state, checkpoint.metadata.get("losses"),
                           checkpoint.metadata.get("seconds", 0.0))
        base_model = _model_path(checkpoint.metadata.get("base_model") or settings.get("model"))
    else:  # always from the model `poses` used, so runs with different budgets compare
        base_model = _model_path((previous.get("finetune") or {}).get("base_model") or settings.get("model"))
        checkpoint = load_checkpoint(base_model, device=device)
        state = AdaptState()
    model = checkpoint.model
    train_size = checkpoint.metadata.get("train_config")

    images, flows = load_cached_inputs(folder, previous, command.video, reporter)
    intrinsics = working_intrinsics(previous)
    clip, _ = network_clip(images, flows, intrinsics, checkpoint, device)

    options = FinetuneOptions(
        steps=command.steps, time_s=parse_duration(command.time), lr=command.lr, clip_frames=command.clip_frames,
        checkpoint_every=command.checkpoint_every,
    )
    if options.steps is not None and options.steps <= state.step and command.resume:
        raise ConfigError(f"the checkpoint is already at step {state.step}; ask for more --steps to continue")
    metadata_base = {"train_config": train_size, "base_model": base_model}

    def save(model, state):
        save_checkpoint(checkpoint_path, model, step=state.step, optimizer_state=state.optimizer,
                        metadata={**metadata_base, "losses": state.losses, "seconds": state.seconds})

    checkpoint_path.parent.mkdir(exist_ok=True)
    model, info = adapt(model, clip, options=options, state=state, reporter=reporter, save=save)
    info["base_model"] = base_model
    info["checkpoint"] = FINETUNE_CHECKPOINT
    if info["interrupted"]:
        return {"command": "finetune", "interrupted": True, "finetune": info, "folder": str(folder)}

    poses_options = PosesOptions(**{k: v for k, v in settings.items() if k in PosesOptions.__dataclass_fields__})
    poses_options.intrinsics = None
    scene = estimate_scene(model, clip, images, flows, intrinsics, previous["keyframes"]["indices"],
                           intrinsics_given=previous.get("intrinsics_given", False),
                           static=previous["keyframes"]["static"], options=poses_options, reporter=reporter)
    indices = previous["keyframes"]["indices"]
    names = [export.image_name(i) for i in indices]
    missing = [name for name in names if not (folder / "images" / name).is_file()]
    if missing:
        raise InputError(f"{folder}/images lacks {len(missing)} keyframe image(s), e.g. {missing[0]}",
                         "run 'flowcam poses' again to rewrite the folder")
    images_out = (_read_or_fail(folder / "images" / name) for name in names)
    summary = {key: value for key, value in previous.items() if key not in ("previous",)}
    summary.update(
        command="finetune",
        previous={key: previous.get(key) for key in ("command", "frames_registered", "intrinsics_written",
                                                     "refinement", "finetune", "timings_s")},
        finetune={**info, "losses": state.losses[-200:]},
        timings_s={"finetune": round(info["seconds"], 3)},
    )
    write_result(folder, overwrite=True, scene=scene, indices=indices, images_out=images_out,
                 size_out=tuple(previous["written_image_size"]), flows=flows, keyframe_images=images, summary=summary,
                 text=poses_options.text, dense_depth=poses_options.dense_depth, reporter=reporter,
                 extra_files={FINETUNE_CHECKPOINT: checkpoint_path,
                              **({"render": folder / "render"} if (folder / "render").is_dir() else {})})
    summary["timings_s"]["total"] = round(time.perf_counter() - started, 3)
    export.write_summary(folder, summary)
    return summary


# -- render -----------------------------------------------------------------------------------


@dataclass
class RenderCommand:
    """Options of `flowcam render`."""

    trajectory: str = "orbit"  # orbit, spiral, interp, input, or a TUM file of world_from_cam
    frames: int = 120
    degrees: float = 360.0  # orbit: the arc
    radius_scale: float = 1.0
    elevation: float | None = None  # orbit: degrees above the cameras' horizontal plane
    resolution: int = 128  # long side of the rendered frames
    fps: float = 24.0
    context: str | None = None  # comma-separated source frame numbers of the context keyframes
    renderer: str = "nerf"  # "nerf" (radiance field) or "points" (depth-map splatting)
    out: Path | None = None  # default DIR/render/TRAJECTORY (TRAJECTORY_points for the point renderer)
    device: str = "auto"
    overwrite: bool = False


RENDER_MARKER = "render.json"


def scene_cameras(folder: Path, summary: dict) -> np.ndarray:
    """The keyframe cameras of a result, in keyframe order, from its COLMAP model."""
    from .evaluation import read_trajectory

    poses = read_trajectory(folder / "sparse" / "0")
    indices = summary["keyframes"]["indices"]
    missing = [i for i in indices if i not in poses]
    if missing:
        raise InputError(f"{folder}/sparse/0 lacks keyframes {missing[:5]}", "rerun 'flowcam poses'")
    return np.stack([poses[i] for i in indices])


def run_render(folder: Path, command: RenderCommand, reporter: Reporter = Reporter()) -> dict:
    """`flowcam render DIR`: frames, an MP4 and a depth MP4 along a camera path."""
    from . import export, render
    from .evaluation import read_tum
    from .model import load_checkpoint, resolve_device

    started = time.perf_counter()
    folder = Path(folder)
    summary = read_result(folder)
    if command.renderer not in ("nerf", "points"):
        raise ConfigError(f"--renderer {command.renderer!r}: choose 'nerf' or 'points'")
    name = Path(command.trajectory).stem if command.trajectory not in render.TRAJECTORIES else command.trajectory
    out = Path(command.out) if command.out else folder / "render" / (name if command.renderer == "nerf" else f"{name}_{command.renderer}")
    export.check_output(out, command.overwrite, RENDER_MARKER)

    world = scene_cameras(folder, summary)
    if command.trajectory in render.TRAJECTORIES:
        path = render.camera_path(command.trajectory, world, frames=command.frames, degrees=command.degrees,
                                  radius_scale=command.radius_scale, elevation_deg=command.elevation)
    elif Path(command.trajectory).is_file():
        poses = read_tum(command.trajectory)
        path = np.stack([poses[k] for k in sorted(poses)]) if poses else np.zeros((0, 4, 4))
    else:
        raise ConfigError(f"unknown trajectory {command.trajectory!r}",
                          f"choose one of {', '.join(render.TRAJECTORIES)} or give a TUM file")
    if len(path) == 0:
        raise ConfigError("the camera path is empty", "check --frames or the TUM file")

    images, flows = load_cached_inputs(folder, summary, None, reporter)
    size = (images.shape[2], images.shape[1])
    intrinsics = working_intrinsics(summary)
    render_size = video.working_size(size[0], size[1], command.resolution)
    render_k = _scale_to(intrinsics, size, render_size)
    indices = summary["keyframes"]["indices"]

    frames_rgb, frames_depth = [], []
    tick = time.perf_counter()
    if command.renderer == "points":
        paths = [folder / "depth" / export.image_name(i).replace(".png", ".npy") for i in indices]
        missing = [p.name for p in paths if not p.is_file()]
        if missing:
            raise InputError(f"{folder}/depth lacks {missing[0]} (and {len(missing) - 1} more)",
                             "the point renderer needs the depth maps 'flowcam poses' writes")
        depth = np.stack([np.load(p) for p in paths])
        # about 400k points in all: plenty for a preview at the render size, quick to sort
        stride = max(1, math.ceil(math.sqrt(depth.size / 400_000)))
        points, colors = render.depth_point_cloud(images, depth, world, intrinsics, stride=stride)
        with reporter.stage("render (points)", total=len(path)) as advance:
            for camera in path:
                rgb, z = render.splat_points(points, colors, camera, render_k, render_size,
                                             radius=max(1, round(render_size[0] / 256)))
                frames_rgb.append(rgb)
                frames_depth.append(z)
                advance(1)
        contexts = []
    else:
        device = resolve_device(command.device)
        finetuned = folder / FINETUNE_CHECKPOINT
        model_path = finetuned if summary.get("finetune") and finetuned.is_file() else _model_path(summary["settings"].get("model"))
        checkpoint = load_checkpoint(model_path, device=device)
        model = checkpoint.model
        clip, _ = network_clip(images, flows, intrinsics, checkpoint, device)
        contexts = _context_positions(command.context, indices)
        # the radiance field works in the network's depth units; bundle adjustment may have
        # rescaled the world slightly (recorded per frame): undo the median factor
        rescale = summary.get("refinement", {}).get("depth_rescale_per_frame") or [1.0]
        unit = float(np.median(rescale)) or 1.0
        world_net = world.copy()
        world_net[:, :3, 3] /= unit
        path_net = path.copy()
        path_net[:, :3, 3] /= unit
        with torch.no_grad():
            features, _ = model.encode(clip)
        context_features = features[contexts]
        context_images = clip.images[contexts]
        world_from_context = torch.from_numpy(world_net[contexts]).to(features)
        k_render = torch.from_numpy(render_k).to(features)
        with reporter.stage("render (nerf)", total=len(path)) as advance:
            for camera in path_net:
                rgb, z = render.render_nerf(model, context_features, context_images, world_from_context,
                                            clip.intrinsics, camera, k_render, render_size)
                frames_rgb.append(rgb)
                frames_depth.append(z * unit)
                advance(1)
    seconds = time.perf_counter() - tick

    with export.AtomicFolder(out, command.overwrite, RENDER_MARKER) as target:
        (target.path / "frames").mkdir()
        (target.path / "depth").mkdir()
        valid = np.concatenate([d[d > 0] for d in frames_depth]) if any((d > 0).any() for d in frames_depth) else None
        near, far = (np.percentile(valid, 2), np.percentile(valid, 98)) if valid is not None else (None, None)
        previews = [video.colorize_depth(d, near, far) for d in frames_depth]
        for i, (rgb, preview, z) in enumerate(zip(frames_rgb, previews, frames_depth)):
            video.write_image(target.path / "frames" / f"{i:06d}.png", rgb)
            np.save(target.path / "depth" / f"{i:06d}.npy", z.astype(np.float32))
        written = video.write_video(target.path / "render.mp4", frames_rgb, command.fps)
        video.write_video(target.path / "depth.mp4", previews, command.fps)
        (target.path / "cameras.tum").write_text(export.tum_lines(list(range(len(path))), path))
        record = {
            "command": "render",
            "scene": str(folder.resolve()),
            "settings": _settings(command),
            "renderer": command.renderer,
            "context_keyframes": [indices[c] for c in contexts],
            "frames": written,
            "size": list(render_size),
            "seconds_per_frame": round(seconds / max(written, 1), 4),
            "seconds_total": round(time.perf_counter() - started, 3),
            "files": {"video": "render.mp4", "depth_video": "depth.mp4", "frames": "frames/", "depth": "depth/",
                      "cameras": "cameras.tum"},
        }
        export.write_summary_as(target.path, RENDER_MARKER, record)
        target.commit()
    record["out"] = str(out)
    return record


def _context_positions(text: str | None, indices: list[int]) -> list[int]:
    """Positions of the context keyframes: given source frame numbers, or first, middle, last."""
    if text is None:
        return sorted({0, len(indices) // 2, len(indices) - 1})
    try:
        wanted = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--context {text!r}: give source frame numbers separated by commas") from None
    missing = [w for w in wanted if w not in indices]
    if missing or not wanted:
        raise ConfigError(f"--context: {missing or text} not among the keyframes",
                          f"keyframes are {indices[:8]}{'…' if len(indices) > 8 else ''}")
    return [indices.index(w) for w in wanted]
