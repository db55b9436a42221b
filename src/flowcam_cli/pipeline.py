"""The stages of each command as plain functions over typed records.

Nothing here prints or exits: progress and warnings go through a `Reporter` (the CLI gives one
that draws tqdm bars on stderr), failures raise `FlowcamError`s.
"""

from __future__ import annotations

import contextlib
import math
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

DEFAULT_RESOLUTION = 384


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
    resolution: int = DEFAULT_RESOLUTION  # working resolution: long side in pixels (never upscaled)
    stride: int | None = None  # fixed keyframe stride instead of the dynamic choice
    flow_target: float = DEFAULT_TARGET_FRACTION  # mean flow between keyframes, fraction of diagonal
    flow: str = "dis"  # "dis" (OpenCV, CPU) or "raft" (torchvision + local weights)
    flow_weights: Path | None = None
    flow_preset: str = "medium"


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


def decode_keyframes(path: Path, options: InputOptions, reporter: Reporter = Reporter()) -> Keyframes:
    """Stream the input once for thumbnails, choose keyframes, decode those at working size."""
    source = video.FrameSource(path)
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
    for message in choice.warnings:
        reporter.warn(message)

    chosen = [indices[p] for p in choice.positions]
    size = video.working_size(info.width, info.height, options.resolution)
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


def compute_flow(keyframes: Keyframes, options: InputOptions, reporter: Reporter = Reporter(), device="cpu") -> PairFlow:
    estimator = make_flow_estimator(
        options.flow, preset=options.flow_preset, weights=options.flow_weights, device=device
    )
    tick = time.perf_counter()
    with reporter.stage(f"flow ({options.flow})", total=len(keyframes.images) - 1) as advance:
        flows = pair_flows(keyframes.images, estimator, on_pair=lambda: advance(1))
    keyframes.timings["flow"] = time.perf_counter() - tick
    return flows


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


@dataclass
class Estimate:
    """Everything `flowcam poses` has estimated, at the working resolution."""

    keyframes: Keyframes
    flows: PairFlow
    world_from_cam: np.ndarray  # (frame, 4, 4) float64
    intrinsics: np.ndarray  # (3, 3) pixels at the working size
    depth: np.ndarray  # (frame, height, width) float32 z-depth at the working size, 0 = invalid
    refinement: object | None  # refine.Refinement
    summary: dict = field(default_factory=dict)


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
    """Intrinsics for an image resized from (width, height) to (width, height)."""
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    out = intrinsics.copy()
    out[0] *= sx
    out[1] *= sy
    return out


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
    focal = math.exp((lo + hi) / 2)
    if min(fa, fb) > scores[best]:
        focal = best
    fov = math.degrees(2 * math.atan(width / 2 / focal))
    info = {
        "method": "estimated: FOV regressor + focal sweep scored by pose-induced flow error",
        "regressor_fov_deg": regressed_fov,
        "sweep_fov_deg": fov,
        "sweep": [{"fov_deg": math.degrees(2 * math.atan(width / 2 / f)), "residual_px": s} for f, s in scores.items()],
    }
    return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]]), info


@torch.no_grad()
def infer_windows(model: FlowCamModel, clip: ClipInputs, *, window: int, overlap: int, depth_size: int,
                  reporter: Reporter = Reporter()) -> tuple[np.ndarray, np.ndarray, dict]:
    """Feed-forward poses and depth for all keyframes, window by window, windows chained by a
    Sim(3) fit on their shared keyframes. Returns world_from_cam (frame, 4, 4) float64,
    depth (frame, hd, wd) float32 and diagnostics."""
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
            estimate = model.estimate_poses(sub, features)
            rel = estimate.cam_prev_from_cam.double().cpu().numpy()
            ok = estimate.valid.cpu().numpy()
            for k in np.flatnonzero(~ok):  # an ill-posed pair: assume the motion of its neighbour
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
                background = rendered.depth.reshape(len(new), hd, wd).cpu().numpy() >= 0.98 * model.config.far
                z[background] = 0.0  # rays that hit nothing before the far plane: invalid
                for j, k in enumerate(new):
                    world[start + k] = placed[k]
                    depth[start + k] = z[j]
                done[start + new] = True
                advance(len(new))
    return world, depth, {"windows": alignments, "invalid_pairs": invalid_pairs}


def upsample_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(frame, hd, wd) → (frame, height, width): bilinear where valid, 0 where the nearest
    low-resolution pixel is invalid."""
    out = np.zeros((len(depth), size[1], size[0]), np.float32)
    for i, d in enumerate(depth):
        smooth = video.resize(d, size) if d.shape[::-1] != tuple(size) else d
        out[i] = np.where(video.resize_nearest(d, size) > 0, smooth, 0.0)
    return out


def rescale_depth_to_points(depth: np.ndarray, reconstruction, size: tuple[int, int]) -> list[float]:
    """Scale each frame's depth map so it agrees with the refined sparse points (median ratio of
    the points' z in that camera to the depth map at their observations). Returns the factors."""
    factors = []
    for frame in range(len(depth)):
        image = reconstruction.images[frame + 1]
        cam_from_world = image.cam_from_world()
        ratios = []
        for point2d in image.points2D:
            if not point2d.has_point3D():
                continue
            z_point = (cam_from_world * reconstruction.points3D[point2d.point3D_id].xyz)[2]
            col = min(int(point2d.xy[0]), size[0] - 1)
            row = min(int(point2d.xy[1]), size[1] - 1)
            z_map = depth[frame, row, col]
            if z_map > 0 and z_point > 0:
                ratios.append(z_point / z_map)
        factor = float(np.median(ratios)) if len(ratios) >= 5 else 1.0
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
    from . import export, refine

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
                                         adjust=adjust, refine_focal=not intrinsics_given)
        if adjust and not all(r["usable"] for r in refinement.stats.get("bundle_adjustment", [])):
            warnings.append("bundle adjustment did not give a usable solution; kept the feed-forward poses")
            adjust = False
            refinement = refine.sparse_model(world_from_cam, intrinsics, size, names, images, depth_low, flows,
                                             adjust=False, refine_focal=False)
    if refinement.stats["points3D"] == 0:
        raise GeometryError(
            "no 3D points could be triangulated from the flow tracks",
            "the video may be too short, too blurry or without texture",
        )
    refinement.stats["depth_rescale_per_frame"] = (
        rescale_depth_to_points(depth, refinement.reconstruction, size) if adjust else None
    )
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
        "frames_registered": len(scene.world_from_cam),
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
    import shutil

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
        np.savez_compressed(cache / "keyframes.npz", images=keyframe_images, indices=np.array(indices))
        for name, source in (extra_files or {}).items():
            shutil.copy2(source, folder.path / name)
        summary.update(scene_summary(scene, files["intrinsics_written"]))
        summary["warnings"] = summary.get("warnings", []) + scene.warnings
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
    device = resolve_device(options.device)
    checkpoint = load_checkpoint(options.model, device=device)
    model = checkpoint.model

    keyframes = decode_keyframes(video_path, options, reporter)
    info, size, frames = keyframes.source, keyframes.working_size, len(keyframes.indices)
    static = keyframes.choice.static
    if frames < 3 and not static:
        raise InputError(
            f"only {frames} keyframes could be chosen from {keyframes.frames_in_range} frames; poses need at least 3",
            "use a longer clip, or lower --flow-target (or --stride 1) to take more frames",
        )
    flows = compute_flow(keyframes, options, reporter, device=str(device))
    timings = keyframes.timings

    tick = time.perf_counter()
    given = _input_intrinsics(options, info)
    model_size = video.working_size(size[0], size[1], model_resolution(checkpoint))
    clip = clip_tensors(np.stack([video.resize(im, model_size) for im in keyframes.images]), flows.resized(model_size),
                        np.eye(3), device)
    if given is not None:
        intrinsics = _scale_to(given, (info.width, info.height), size)
        intrinsics_info = {"method": "given", "input_pixels": given[[0, 1, 0, 1], [0, 1, 2, 2]].tolist()}
    elif static:
        focal = size[0] / 2 / math.tan(math.radians(30))
        intrinsics = np.array([[focal, 0, size[0] / 2], [0, focal, size[1] / 2], [0, 0, 1]])
        intrinsics_info = {"method": "assumed: 60° horizontal field of view (a static camera cannot tell)"}
        reporter.warn("static camera: the focal length cannot be estimated; assumed a 60° field of view")
    else:
        with reporter.stage("intrinsics"):
            model_k, intrinsics_info = estimate_intrinsics(model, clip.subset(slice(0, min(frames, options.window))))
        intrinsics = _scale_to(model_k, model_size, size)
        if options.refine == "ba":
            intrinsics_info["method"] += ", refined by bundle adjustment"
    clip.intrinsics = torch.from_numpy(_scale_to(intrinsics, size, model_size).astype(np.float32)).to(device)
    timings["intrinsics"] = time.perf_counter() - tick

    finetune_info = None
    if options.finetune_steps > 0:
        from .finetune import FinetuneOptions, adapt

        tick = time.perf_counter()
        model, finetune_info = adapt(model, clip, options=FinetuneOptions(steps=options.finetune_steps),
                                     reporter=reporter)
        timings["finetune"] = time.perf_counter() - tick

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
        "warnings": keyframes.decode.warnings + keyframes.choice.warnings,
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
    write_result(out, overwrite=options.overwrite, scene=scene, indices=keyframes.indices, images_out=images_out,
                 size_out=out_size, flows=flows, keyframe_images=keyframes.images, summary=summary,
                 text=options.text, dense_depth=options.dense_depth, reporter=reporter)
    summary["timings_s"]["total"] = round(time.perf_counter() - started, 3)
    export.write_summary(out, summary)
    return summary


def _settings(options) -> dict:
    from dataclasses import asdict

    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(options).items()}


def _version() -> str:
    from . import __version__

    return __version__
