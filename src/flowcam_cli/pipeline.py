"""The commands as sequences of stages (orchestration only; each algorithm lives in the module
named for its stage):

    poses      keyframes → flow → inference → tracks → reconstruction → depth → export
    finetune   the result's keyframes, flow and tracks → adapt the network → inference →
               reconstruction → depth → export
    render     the result's keyframes, cameras and depth (or network) → views along a path

Each stage writes a typed result into the run's work area (`workspace.OutputFolder.work`,
DIR/work/ once complete) and is marked complete with a key: a hash of its settings and of the
keys of the stages it reads. A killed run restarts with `resume` from the last complete stage
and gives the same result. Nothing here prints or exits: progress and warnings go through a
`Reporter`, failures raise `FlowcamError`s. torch is imported only once a stage needs it, so
bad input is reported at once.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from . import depth as depth_stage
from . import video
from .errors import ConfigError, GeometryError, InputError
from .flow import DIS_PRESETS, FLOW_METHODS, FlowSet, compute_flow_set, default_workers, make_flow_estimator
from .keyframes import KeyframeOptions, KeyframeSet, decode_keyframes, window_starts
from .workspace import (OutputFolder, file_identity, parse_size, read_marker, release_memory, settings_hash, single_heap,
                        write_json_atomic)

FINETUNE_CHECKPOINT = "finetune/checkpoint.pt"
MEMORY_BASE = 750 * 2**20  # measured: the resident memory before the adjustment (about 660 MB, 390 of it libraries), with margin
SCENE = "scene"  # the kind of result `poses` and `finetune` write


class Reporter:
    """Receives progress and warnings. This base class ignores them (library use, tests)."""

    @contextlib.contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Callable[[int], None]]:
        yield lambda n=1: None

    def warn(self, message: str) -> None:
        pass


# -- options ----------------------------------------------------------------------------------


@dataclass
class PosesOptions(KeyframeOptions):
    """Options of `flowcam poses` (the keyframe options are inherited)."""

    flow: str = "dis"  # "dis" (OpenCV, CPU) or "raft" (torchvision + local weights)
    flow_weights: Path | None = None
    flow_preset: str = "fine"  # DIS preset: "fine" (default), "medium", "fast", "ultrafast"
    focal: float | None = None  # focal length in pixels of the input video
    fov: float | None = None  # horizontal field of view in degrees
    intrinsics: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy in input pixels
    model: Path | None = None  # checkpoint; None = the shipped default
    device: str = "auto"
    window: int = 15  # keyframes per feed-forward window
    overlap: int = 3  # keyframes shared by consecutive windows (>= 2)
    refine: str = "ba"  # "ba": bundle adjustment over flow tracks; "none": feed-forward only
    init: str = "auto"  # where the adjustment starts: "network", "global" (mapper), "auto" (both, the better)
    feature_matches: bool = True  # SIFT matches between non-adjacent keyframes (jumps, loops); off: flow only
    flow_confidence: float = 0.0  # the share of each pair's flow-track steps the network trusts least, cut (0: off)
    track_span: int = 0  # flow tracks cut into pieces of at most this many keyframes (0: whole tracks)
    focal_from: str = "features"  # unknown intrinsics: the "features" set and hold the focal length, or "all" tracks refine it
    camera_model: str = "auto"  # auto (radial distortion estimated when the intrinsics are unknown), pinhole, simple_radial, opencv
    distortion: tuple[float, ...] | None = None  # k1, k2[, p1, p2] with the given intrinsics
    undistort: bool = False  # also write undistorted images with a PINHOLE model (DIR/undistorted)
    depth_method: str = "dense"  # "dense": multi-view depth from the refined cameras; "network": its depth, scaled
    depth_size: int = 0  # long side of the written depth maps (0: the working size; never larger)
    network_depth_size: int = 64  # long side of the network's rendered depth maps (upsampled)
    image_size: str = "original"  # written images: "original" input size or "working" size
    image_names: str = "auto"  # "source" file names (image folders), "frame" numbers, or auto
    text: bool = False  # also write the COLMAP model as text
    dense_depth: bool = False  # also write COLMAP dense depth maps (stereo/depth_maps/*.bin)
    overwrite: bool = False  # replace an existing output folder written by flowcam
    resume: bool = False  # continue an interrupted run in the output folder
    finetune_steps: int = 0  # test-time adaptation steps before the final estimate
    threads: int | None = None  # CPU threads (flow, torch, Ceres); None = the cores this process may use
    max_memory: str | None = None  # e.g. "4G": bounds the bundle adjustment (None: the default bound)


RESULT_SETTINGS = ("start", "end", "max_frames", "resolution", "stride", "flow_target", "flow", "flow_weights",
                   "flow_preset", "focal", "fov", "intrinsics", "model", "window", "overlap", "refine", "init",
                   "feature_matches", "flow_confidence", "track_span", "focal_from", "camera_model", "distortion", "undistort", "depth_method",
                   "depth_size", "network_depth_size",
                   "image_size", "image_names", "text", "dense_depth", "finetune_steps", "max_memory")


def _finite(name: str, value) -> None:
    if value is not None and not math.isfinite(value):
        raise ConfigError(f"--{name} {value}: not a finite number")


def check_poses_options(options: PosesOptions) -> None:
    """Every option checked before anything is decoded or loaded (torch is not imported)."""
    choices = {"refine": ("ba", "none"), "init": ("auto", "network", "global", "constant-velocity", "essential"),
               "camera_model": ("auto", "pinhole", "simple_radial", "opencv"), "depth_method": ("dense", "network"),
               "image_size": ("original", "working"), "focal_from": ("all", "features"),
               "image_names": ("auto", "source", "frame"), "flow": FLOW_METHODS, "flow_preset": tuple(DIS_PRESETS)}
    for name, allowed in choices.items():
        if getattr(options, name) not in allowed:
            raise ConfigError(f"--{name.replace('_', '-')} {getattr(options, name)!r}: choose one of {', '.join(allowed)}")
    window_starts(options.window * 2, options.window, options.overlap)
    for name in ("focal", "fov", "flow_target"):
        _finite(name.replace("_", "-"), getattr(options, name))
    if options.intrinsics is not None:
        if len(options.intrinsics) != 4 or not all(math.isfinite(v) for v in options.intrinsics):
            raise ConfigError(f"--intrinsics {options.intrinsics}: four finite numbers fx,fy,cx,cy")
    if options.distortion is not None:
        if len(options.distortion) not in (1, 2, 4) or not all(math.isfinite(v) for v in options.distortion):
            raise ConfigError(f"--distortion {options.distortion}: one, two or four finite numbers k1[,k2[,p1,p2]]")
        if options.focal is None and options.fov is None and options.intrinsics is None:
            raise ConfigError("--distortion needs the intrinsics too", "give --intrinsics fx,fy,cx,cy (or --focal)")
    if not 0 < options.flow_target < 0.5:
        raise ConfigError(f"--flow-target {options.flow_target} must be a fraction of the diagonal in (0, 0.5)")
    if not 0 <= options.flow_confidence <= 0.9:  # (NaN fails too)
        raise ConfigError(f"--flow-confidence {options.flow_confidence}: a share in [0, 0.9] (0 = off)")
    if options.track_span < 0 or options.track_span == 1:
        raise ConfigError(f"--track-span {options.track_span}: at least 2 keyframes (0 = whole tracks)")
    if options.threads is not None and options.threads < 1:
        raise ConfigError(f"--threads {options.threads}: at least 1")
    if options.finetune_steps < 0:
        raise ConfigError("--finetune-steps cannot be negative")
    if options.network_depth_size < 16:
        raise ConfigError(f"--network-depth-size {options.network_depth_size}: at least 16")
    if options.depth_size != 0 and options.depth_size < 16:
        raise ConfigError(f"--depth-size {options.depth_size}: at least 16 (0: the working size)")
    max_observations(options.max_memory)


def max_observations(max_memory: str | None) -> int:
    """How many observations the bundle adjustment may hold under `--max-memory`."""
    from .reconstruction import BYTES_PER_OBSERVATION, DEFAULT_MAX_OBSERVATIONS

    limit = parse_size(max_memory)
    if limit is None:
        return DEFAULT_MAX_OBSERVATIONS
    least = MEMORY_BASE + 100_000 * BYTES_PER_OBSERVATION
    if limit < least:
        raise ConfigError(f"--max-memory {max_memory}: flowcam needs at least about {least / 2**30:.1f} GB",
                          "give more, e.g. --max-memory 2G")
    return int((limit - MEMORY_BASE) / BYTES_PER_OBSERVATION)


def input_intrinsics(options: PosesOptions, info: video.SourceInfo) -> np.ndarray | None:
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
    if not (0 <= cx <= info.width and 0 <= cy <= info.height):
        raise ConfigError(f"--intrinsics: the principal point ({cx:g}, {cy:g}) lies outside the "
                          f"{info.width}x{info.height} image", "give fx,fy,cx,cy in pixels of the input")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)


def configure_threads(threads: int | None) -> int:
    """CPU threads for OpenCV, numpy's BLAS and the OpenMP pools loaded so far, torch (when it
    loads) and Ceres; returns the count. Also keeps the threads' allocations in one heap (see
    `workspace.single_heap`)."""
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    from . import colmap

    single_heap()
    count = threads or default_workers()
    cv2.setNumThreads(count)
    # BLAS sized its pool when numpy loaded: --threads sets it, the default only caps it (a
    # smaller OPENBLAS_NUM_THREADS or OMP_NUM_THREADS of the user's stands); process-wide
    limits = {pool["prefix"]: count for pool in threadpool_info() if threads or pool["num_threads"] > count}
    if limits:
        threadpool_limits(limits=limits)
    colmap.set_threads(count)
    THREADS["count"] = count
    return count


THREADS = {"count": None}


_MODELS: dict = {}  # checkpoints loaded by this process (a batch worker loads each once)


def _load_model(path, device_name: str):
    """The checkpoint at `path` (None: the shipped one) on the device, loaded once per process
    (a fresh copy of the weights each time: fine-tuning changes them)."""
    import copy

    import torch

    from .model import load_checkpoint, resolve_device

    if THREADS["count"]:
        torch.set_num_threads(THREADS["count"])
    device = resolve_device(device_name)
    key = (settings_hash(_model_identity(path)), str(device))
    if key not in _MODELS:
        _MODELS.clear()  # one at a time: a batch uses one model
        _MODELS[key] = load_checkpoint(path, device=device)
    return copy.deepcopy(_MODELS[key]), device


def _model_identity(path) -> dict | None:
    from . import DEFAULT_CHECKPOINT

    return file_identity(path or DEFAULT_CHECKPOINT)


def _settings(options) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(options).items()}


def run_settings(video_path: Path, options: PosesOptions) -> str:
    """The hash that says whether a finished result was made from this input with these settings."""
    chosen = {name: getattr(options, name) for name in RESULT_SETTINGS}
    return settings_hash("poses", _version(), file_identity(video_path), chosen, _model_identity(options.model),
                         file_identity(options.flow_weights))


def _version() -> str:
    from . import __version__

    return __version__


def _stage(folder: OutputFolder, name: str, key: str, compute, load, timings: dict, resumed: list):
    """Run a stage into folder.work/name, or load its result when a resumed run completed it."""
    tick = time.perf_counter()
    if folder.stage_done(name, key):
        result = load(folder.work / name)
        resumed.append(name)
    else:
        result = compute(folder.reset_stage(name))
        folder.finish_stage(name, key)
        release_memory()
    timings[name] = round(time.perf_counter() - tick, 3)
    return result


def disk_estimate(frames: int, working: tuple[int, int], written: tuple[int, int]) -> float:
    """Bytes a result of `frames` keyframes needs: images, flow, depth (work and export)."""
    return frames * (working[0] * working[1] * 21 + written[0] * written[1] * 2) + 20 * 2**20


# -- poses ------------------------------------------------------------------------------------


def run_poses(video_path: Path, out: Path, options: PosesOptions, reporter: Reporter = Reporter()) -> dict:
    """`flowcam poses`: every stage from decoding to the written folder. Returns the summary."""
    started = time.perf_counter()
    check_poses_options(options)
    source = video.FrameSource(video_path)
    given = input_intrinsics(options, source.info)
    configure_threads(options.threads)
    cap = max_observations(options.max_memory)
    folder = OutputFolder(Path(out), SCENE, settings=run_settings(video_path, options), overwrite=options.overwrite,
                          resume=options.resume, inputs=(video_path, options.model, options.flow_weights)).open()
    for notice in folder.notices:
        reporter.warn(notice)
    with folder:
        from . import export  # (imports torch: only once the input and options were checked)

        estimator = make_flow_estimator(options.flow, preset=options.flow_preset, weights=options.flow_weights,
                                        device="cpu" if options.device == "cpu" else options.device)
        timings: dict = {}
        resumed: list = []
        input_id = file_identity(video_path)
        kf_key = settings_hash("keyframes", input_id, asdict(KeyframeOptions(**{
            f.name: getattr(options, f.name) for f in fields(KeyframeOptions)})))
        keyframes = _stage(folder, "keyframes", kf_key,
                           lambda path: _keyframes(source, options, path, reporter), KeyframeSet.load, timings, resumed)
        frames, static = len(keyframes), keyframes.static
        if frames < 3 and not static:
            raise InputError(
                f"only {frames} keyframes could be chosen from {keyframes.frames_in_range} frames; poses need at least 3",
                "use a longer clip, or lower --flow-target (or --stride 1) to take more frames")
        size_out = keyframes.working_size if options.image_size == "working" else (source.info.width, source.info.height)
        folder.check_free_space(disk_estimate(frames, keyframes.working_size, size_out), f"{frames} keyframes")

        flow_key = settings_hash("flow", kf_key, options.flow, options.flow_preset, file_identity(options.flow_weights))
        flows = _stage(folder, "flow", flow_key, lambda path: _flow(keyframes, estimator, path, reporter),
                       FlowSet.load, timings, resumed)

        working_given = None if given is None else _scale_k(given, (source.info.width, source.info.height),
                                                            keyframes.working_size)
        from .inference import VERSION as INFERENCE_VERSION

        inference_key = settings_hash("inference", INFERENCE_VERSION, flow_key, _model_identity(options.model),
                                      options.window, options.overlap, options.network_depth_size, working_given,
                                      options.finetune_steps)
        inference, finetune_info = _inference_stage(folder, inference_key, keyframes, flows, options, working_given,
                                                    reporter, timings, resumed)
        names = export.image_names(keyframes.indices, keyframes.names, keyframes.source["kind"], options.image_names)
        scene = _estimate(folder, inference_key, flow_key, keyframes, flows, inference, names, options,
                          intrinsics_given=given is not None, max_observations=cap, reporter=reporter,
                          timings=timings, resumed=resumed)
        summary = _summary(keyframes, options, inference, scene, names, size_out, given is not None)
        summary.update({
            "command": "poses",
            "input": {"path": str(Path(video_path).resolve()), "kind": source.info.kind,
                      "size": [source.info.width, source.info.height], "fps": source.info.fps,
                      "frames_in_range": keyframes.frames_in_range, "frames_unreadable": keyframes.frames_unreadable,
                      "frames_blank": len(keyframes.blank_frames)},
            "model": {"checkpoint": str(options.model) if options.model else "default (shipped)"},
            "finetune": finetune_info,
            "resumed_stages": resumed,
        })
        _export(folder, keyframes, names, scene, size_out, source, options, summary, reporter, timings)
        summary["timings_s"] = {**timings, "total": round(time.perf_counter() - started, 3)}
        export.write_summary(folder.partial, summary)
        folder.commit(extra={"summary": export.SUMMARY})
    summary["out"] = str(out)
    return summary


def _scale_k(intrinsics: np.ndarray, from_size, to_size) -> np.ndarray:
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    k = np.array(intrinsics, np.float64)
    k[0] *= sx
    k[1] *= sy
    return k


def _keyframes(source, options, path, reporter) -> KeyframeSet:
    result = decode_keyframes(source, options, path, reporter)
    (path / "thumbnails.npy").unlink(missing_ok=True)  # only the choice needed them
    return result


def _flow(keyframes: KeyframeSet, estimator, path: Path, reporter) -> FlowSet:
    with reporter.stage(f"flow ({estimator.name})", total=len(keyframes) - 1) as advance:
        return compute_flow_set(keyframes.images, estimator, path, workers=THREADS["count"],
                                on_pair=lambda: advance(1))


def _inference_stage(folder, key, keyframes, flows, options, working_given, reporter, timings, resumed,
                     model=None, checkpoint=None, finetune_state=None):
    """Stage 3 (with the optional inline fine-tuning between the intrinsics and the windows)."""
    from . import inference as inference_stage

    if folder.stage_done("inference", key):
        resumed.append("inference")
        done = inference_stage.Inference.load(folder.work / "inference")
        return done, done.diagnostics.get("finetune")
    tick = time.perf_counter()
    if checkpoint is None:
        checkpoint, device = _load_model(options.model, options.device)
        model = checkpoint.model
    else:
        device = next(model.parameters()).device
    clips = inference_stage.NetworkClips(keyframes.images, flows, checkpoint, device)
    static = keyframes.static
    # the intrinsics first (the fine-tuning needs them), then the windows
    result_k = working_given
    k_info = None
    if working_given is None and not static:
        start, end = inference_stage.most_motion_window(flows.mean_motion_px, 6)
        model_k, k_info = inference_stage.estimate_intrinsics(model, clips.clip(start, end, None), reporter)
        k_info["sweep_keyframes"] = [start, end]
        result_k = inference_stage.scale_intrinsics(model_k, clips.size, clips.working_size)
        k_info["warnings"] = focal_warnings(k_info, flows, start, end)
        if k_info["sweep_at_range_end"]:  # the network found no minimum: start the geometry from a common lens
            result_k = _assumed_k(keyframes.working_size)
            k_info["start_fov_deg"] = 60.0
            k_info["warnings"].append(
                f"the network's field-of-view sweep ended at the edge of its range ({k_info['sweep_fov_deg']:.0f}°): "
                "the focal length is estimated from the geometry alone, starting from 60°")
    finetune_info = None
    if options.finetune_steps > 0:
        from .finetune import FinetuneOptions, adapt
        from .model import save_checkpoint

        clips.intrinsics = result_k if result_k is not None else _assumed_k(keyframes.working_size)
        model, finetune_info = adapt(model, clips, options=FinetuneOptions(steps=options.finetune_steps),
                                     reporter=reporter)
        if finetune_info["interrupted"]:
            from .errors import Interrupted

            raise Interrupted(finetune_info["interrupted_by"] or 2)
        finetune_info["base_model"] = None if options.model is None else str(options.model)
        finetune_info["checkpoint"] = FINETUNE_CHECKPOINT
        # the adapted weights go into the result (render uses them)
        save_checkpoint(folder.partial / FINETUNE_CHECKPOINT, model, step=finetune_info["steps"],
                        metadata={"train_config": checkpoint.metadata.get("train_config"),
                                  "base_model": finetune_info["base_model"]})
    result = inference_stage.run_inference(
        model, clips, flows, given=result_k, static=static, window=options.window, overlap=options.overlap,
        depth_size=options.network_depth_size, reporter=reporter)
    if k_info is not None:
        result.intrinsics_info = k_info
    elif working_given is not None:
        result.intrinsics_info = {"method": "given"}
    result.diagnostics["finetune"] = finetune_info
    if k_info is not None:  # reported after the reconstruction, which may settle them (`focal_doubts`)
        result.diagnostics["focal_warnings"] = list(k_info["warnings"])
    path = folder.reset_stage("inference")
    result.save(path)
    folder.finish_stage("inference", key)
    del clips
    release_memory()
    timings["inference"] = round(time.perf_counter() - tick, 3)
    for message in result.diagnostics.get("warnings", []):
        reporter.warn(message)
    return result, finetune_info


USABLE_SWEEP_PAIRS = 3  # fewer keyframe pairs with usable flow make the focal sweep unreliable
FLAT_SWEEP = 0.05  # a sweep whose best score is within 5 % of the median barely chose


def focal_doubts(warnings: list[str], reconstruction_stats: dict) -> list[str]:
    """The focal-length estimate's warnings (`focal_warnings`, the network's sweep) that still
    hold after the reconstruction: none where the bundle adjustment refined the focal length and
    measured it to within reconstruction.MAX_FOCAL_STD_PCT (1 sigma); all of them otherwise
    (--refine none, too many keyframes for the covariance, or a focal length the video hardly
    determines, which the verdict flags too)."""
    from .reconstruction import MAX_FOCAL_STD_PCT

    spread = (reconstruction_stats.get("focal_uncertainty") or {}).get("focal_std_pct")
    return [] if spread is not None and spread <= MAX_FOCAL_STD_PCT else list(warnings)


def focal_warnings(info: dict, flows: FlowSet, start: int, end: int) -> list[str]:
    """What makes an estimated focal length doubtful: few pairs with usable flow, a flat sweep."""
    from .tracks import BROKEN_FLOW_FRACTION

    usable = sum(1 for k in range(start, end - 1)
                 if flows.consistent_fraction[k] >= BROKEN_FLOW_FRACTION and flows.mean_motion_px[k] > 0.5)
    out = []
    if usable < USABLE_SWEEP_PAIRS:
        out.append(f"the focal length was estimated from only {usable} keyframe pair(s) with usable flow: it may be "
                   "far off (more keyframes help: raise --max-frames or lower --flow-target; or give --fov or --focal)")
    elif info.get("sweep_contrast", 1.0) < FLAT_SWEEP:
        out.append("the focal-length sweep barely preferred any value (little parallax?): the focal length may be "
                   "off; give --fov or --focal if you know it")
    return out


def _assumed_k(size: tuple[int, int]) -> np.ndarray:
    focal = size[0] / 2 / math.tan(math.radians(30))
    return np.array([[focal, 0, size[0] / 2], [0, focal, size[1] / 2], [0, 0, 1]])


@dataclass
class Scene:
    """The estimate the export writes: the reconstruction and the depth maps, in scene units."""

    reconstruction: object  # reconstruction.Reconstruction (reconstruction units)
    depth: object  # depth.DepthMaps (scene_scale: scene units per reconstruction unit)
    warnings: list
    matches: dict | None = None  # the feature-matching stage's statistics


def _estimate(folder, inference_key, flow_key, keyframes, flows, inference, names, options, *, intrinsics_given, max_observations,
              reporter, timings, resumed, refine_focal=None) -> Scene:
    """Stages 4-6: tracks and feature matches, reconstruction, depth maps."""
    from . import matching
    from . import reconstruction as recon
    from . import tracks as tracks_stage

    tracks_key = settings_hash("tracks", flow_key, tracks_stage.VERSION)
    tracks = _stage(folder, "tracks", tracks_key, lambda path: tracks_stage.run_tracks(flows, path, reporter),
                    tracks_stage.load_tracks, timings, resumed)
    refine_focal = (not intrinsics_given) if refine_focal is None else refine_focal
    known_k = None if refine_focal else inference.intrinsics
    features = None
    matches_key = ""
    if not keyframes.static and options.feature_matches:
        matches_key = settings_hash("matches", flow_key, matching.VERSION, None if known_k is None else known_k.tolist())
        features = _stage(folder, "matches", matches_key,
                          lambda path: matching.run_matching(keyframes.images, known_k, path, reporter,
                                                             workers=THREADS["count"]),
                          matching.FeatureMatches.load, timings, resumed)
    broken = [] if keyframes.static else tracks_stage.broken_pairs(flows)
    recon_key = settings_hash("reconstruction", recon.VERSION, inference_key, tracks_key, matches_key, options.refine,
                              refine_focal, max_observations, names, options.init, options.camera_model,
                              options.distortion, options.flow_confidence, options.track_span, options.focal_from)
    reconstruction = _stage(
        folder, "reconstruction", recon_key,
        lambda path: recon.reconstruct(inference.world_from_cam, inference.intrinsics, inference.depth,
                                       keyframes.images, tracks, broken, features, names,
                                       keyframes.indices, inference.pose_source, adjust=options.refine == "ba",
                                       refine_focal=refine_focal, static=keyframes.static, folder=path,
                                       reporter=reporter, max_observations=max_observations, start=options.init,
                                       camera_model=options.camera_model,
                                       distortion=tuple(options.distortion) if options.distortion else None,
                                       flow_confidence=inference.flow_confidence,
                                       flow_confidence_share=options.flow_confidence,
                                       track_span=options.track_span, focal_from=options.focal_from),
        recon.Reconstruction.load, timings, resumed)
    doubts = focal_doubts(inference.diagnostics.get("focal_warnings", []), reconstruction.stats)
    for message in doubts + reconstruction.warnings:
        reporter.warn(message)
    verdict = reconstruction.stats.get("verdict", {"overall": "good", "checks": []})
    if verdict["overall"] == "failed":
        reasons = "; ".join(c["reason"] for c in verdict["checks"] if c["level"] == "failed")
        raise GeometryError(f"the reconstruction failed: {reasons}",
                            "try --stride 1 or a lower --flow-target (more keyframes), give the intrinsics if you "
                            "know them (--fov, --focal), or check the video for cuts and motion blur")
    for check in verdict["checks"]:
        reporter.warn(f"weak: {check['reason']}")

    depth_key = settings_hash("depth", recon_key, depth_stage.VERSION, options.depth_method, options.depth_size)

    def compute_depth(path):
        from . import colmap

        model = reconstruction.model()
        observations = colmap.point_observations(model, len(names))
        adjusted = reconstruction.stats["mode"] == "ba"
        maps = depth_stage.write_depth(inference.depth, observations, keyframes.working_size, names,
                                       folder.partial / "depth", rescale_to_points=adjusted, reporter=reporter,
                                       flows=flows, world_from_cam=reconstruction.world_from_cam,
                                       camera=colmap.read_camera(model),
                                       dense=adjusted and options.depth_method == "dense",
                                       pieces=reconstruction.pieces, workers=THREADS["count"] or default_workers(),
                                       long_side=options.depth_size)
        write_json_atomic(path / "depth.json", asdict(maps))
        return maps

    def load_depth(path):
        import json

        record = json.loads((path / "depth.json").read_text())
        if not (folder.partial / "depth").is_dir():
            raise InputError("the depth maps of the interrupted run are missing")
        return depth_stage.DepthMaps(**record)

    maps = _stage(folder, "depth", depth_key, compute_depth, load_depth, timings, resumed)
    return Scene(reconstruction, maps, doubts + list(inference.diagnostics.get("warnings", [])) + reconstruction.warnings,
                 features.stats if features is not None else None)


def _summary(keyframes: KeyframeSet, options, inference, scene: Scene, names, size_out, intrinsics_given) -> dict:
    recon, maps = scene.reconstruction, scene.depth
    k = recon.intrinsics
    width = keyframes.working_size[0]
    return {
        "flowcam_version": _version(),
        "settings": _settings(options),
        "keyframes": {
            "indices": keyframes.indices,
            "timestamps_s": keyframes.timestamps,
            "names": keyframes.names,
            "method": keyframes.choice["method"],
            "target_fraction": keyframes.choice["target_fraction"],
            "motion_fraction": keyframes.choice["motion_fraction"],
            "static": keyframes.static,
            "blank_frames": keyframes.blank_frames,
        },
        "images": names,
        "frames_total": len(keyframes),
        "frames_registered": len(set(recon.main_piece()) - set(recon.weak_keyframes)),
        "models": [{"folder": f"sparse/{n}", "keyframes": len(piece), "frames": [keyframes.indices[i] for i in piece]}
                   for n, piece in enumerate(recon.pieces)],
        "working_size": list(keyframes.working_size),
        "written_image_size": list(size_out),
        "intrinsics": {**inference.intrinsics_info, **(
            {"warnings_settled": "the bundle adjustment determined the focal length "
                                 "(refinement.focal_uncertainty)"}
            if inference.intrinsics_info.get("warnings") and not focal_doubts(
                inference.intrinsics_info["warnings"], recon.stats) else {})},
        "intrinsics_given": intrinsics_given,
        "intrinsics_working": {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]},
        "fov_deg": math.degrees(2 * math.atan(width / 2 / k[0, 0])),
        "depth_size": list(maps.size or keyframes.working_size),
        "scale": {"unit": "arbitrary (monocular): poses, points3D and depth maps share it",
                  "scene_scale": maps.scene_scale,
                  "network_to_scene": maps.scene_scale * float(np.median(maps.point_scale_per_frame or [1.0])),
                  "depth_png_unit": depth_stage.PNG_UNIT},
        "windows": inference.diagnostics.get("windows"),
        "refinement": recon.stats,
        "verdict": recon.stats.get("verdict"),
        "matches": scene.matches,
        "pose_source": dict(zip(names, recon.pose_source)),
        "depth": maps.stats,
        "warnings": keyframes.warnings + scene.warnings,
    }


def _export(folder: OutputFolder, keyframes: KeyframeSet, names, scene: Scene, size_out, source, options, summary,
            reporter, timings, images_written: bool = False) -> None:
    """Stage 7: images, model, transforms.json, trajectories, into the partial result."""
    from . import colmap, export

    tick = time.perf_counter()
    recon, maps = scene.reconstruction, scene.depth
    world = recon.world_from_cam.copy()
    world[:, :3, 3] *= maps.scene_scale
    model, left_out = colmap.without_low_angle_points(colmap.scaled(recon.model(), maps.scene_scale),
                                                      export.MIN_POINT_ANGLE_DEG, export.MIN_POINT_SHARE)
    summary["points_written"] = {
        "points3D": model.num_points3D(), "left_out": left_out, "min_angle_deg": export.MIN_POINT_ANGLE_DEG,
        "rule": f"points whose observing rays meet at under {export.MIN_POINT_ANGLE_DEG:g}° are left out (their "
                f"depth is hardly determined), unless under {100 * export.MIN_POINT_SHARE:.0f} % would be left"}
    with reporter.stage("export", total=len(names)) as advance:
        if images_written:
            images = None
        elif options.image_size == "original" and source is not None:
            frame_range = video.FrameRange.parse(options.start, options.end)
            images = (f.image for f in source.frames(frame_range, only=set(keyframes.indices)))
        else:
            images = (keyframes.images[k] for k in range(len(keyframes)))
        files = None
        if keyframes.source["kind"] == "images":
            files = [Path(keyframes.source["path"]) / n for n in keyframes.names]
        how = None if images is None else export.write_images(folder.partial, names, images, files, size_out,
                                                              on_image=lambda: advance(1))
        depth_files = [depth_stage.depth_names(n)[1] for n in names]
        pieces = recon.pieces
        written = export.write_scene(
            folder.partial, names=names, indices=keyframes.indices,
            times=export.trajectory_times(keyframes.indices, keyframes.timestamps, keyframes.source.get("fps")),
            model_working=model, size_out=size_out, world_from_cam=world, depth_files=depth_files,
            text=options.text, undistort=options.undistort, pieces=pieces)
        if options.dense_depth:  # of sparse/0
            main = pieces[0]
            summary["dense_workspace"] = {"folder": "dense", "fused_points": export.write_dense_workspace(
                folder.partial, colmap.piece_model(model, main) if len(main) < len(names) else model,
                (keyframes.images[k] for k in main), [names[k] for k in main], folder.partial / "depth")}
    work = folder.partial / "work"
    work.mkdir(exist_ok=True)
    summary["intrinsics_written"] = written
    if how is not None:
        summary["images_written"] = how
    timings["export"] = round(time.perf_counter() - tick, 3)


# -- reading a result -------------------------------------------------------------------------


def read_result(folder: Path) -> dict:
    """summary.json of a complete folder written by `flowcam poses` (or `finetune`), checked."""
    import json

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder", "give the --out folder of 'flowcam poses'")
    marker = read_marker(folder)
    if marker is None or marker.get("kind") != SCENE:
        old = (folder / "summary.json").is_file()
        raise InputError(f"{folder} was not written by 'flowcam poses'"
                         + (" (or by an older flowcam that left no .flowcam.json)" if old else " (no .flowcam.json)"),
                         "run 'flowcam poses VIDEO --out DIR' first")
    if marker.get("status") != "complete":
        raise InputError(f"{folder} holds an incomplete result (it was interrupted while being written)",
                         "rerun 'flowcam poses ... --overwrite'")
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{folder / 'summary.json'} is unreadable ({exc})", "rerun 'flowcam poses'") from None
    if not (folder / "work").is_dir():
        raise InputError(f"{folder}/work is missing: finetune and render need the stage results",
                         "rerun 'flowcam poses'")
    return summary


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


def _link_tree(source: Path, target: Path) -> None:
    """Hard-link (or copy, where links are not possible) every file of `source` into `target`:
    results reused by a new run cost no space and leave the old result whole until it is replaced."""
    for path in source.rglob("*"):
        dest = target / path.relative_to(source)
        if path.is_dir():
            dest.mkdir(parents=True, exist_ok=True)
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            dest.hardlink_to(path)
        except OSError:
            shutil.copy2(path, dest)


# -- finetune ---------------------------------------------------------------------------------


@dataclass
class FinetuneCommand:
    """Options of `flowcam finetune`."""

    steps: int | None = 200
    time: str | None = None  # wall-clock budget, e.g. "10m"
    lr: float = 5e-5
    clip_frames: int = 6
    checkpoint_every: int = 50
    resume: bool = False
    device: str = "auto"
    threads: int | None = None
    hold_out: int = 0  # the last N keyframes are left out of the fine-tuning (to measure novel views on them)


class _FirstFrames:
    """The sub-clips of a clip source that stay within its first `frames` keyframes."""

    def __init__(self, source, frames: int):
        self.source, self.frames = source, frames

    def sub_clip(self, start: int, end: int):
        return self.source.sub_clip(start, end)


def _model_path(value) -> str | None:
    """A checkpoint path as recorded in a summary; None (or the string 'None') = the shipped model."""
    return None if value in (None, "None", "") else str(value)


def run_finetune(folder: Path, command: FinetuneCommand, reporter: Reporter = Reporter()) -> dict:
    """`flowcam finetune DIR`: adapt the network to the scene, then rewrite every export.

    The adapted checkpoint is saved to DIR/finetune/checkpoint.pt every `checkpoint_every`
    steps (and on Ctrl-C or SIGTERM, after which DIR's results stay as they were: resume with
    `resume=True`). The new result replaces DIR's once complete; its summary keeps the previous
    one's key numbers under "previous"."""
    from . import export
    from . import inference as inference_stage
    from .finetune import AdaptState, FinetuneOptions, adapt
    from .model import load_checkpoint, resolve_device, save_checkpoint
    from .reconstruction import Reconstruction
    from .workspace import adopt

    started = time.perf_counter()
    folder = Path(folder)
    previous = read_result(folder)
    settings = dict(previous["settings"])
    if "network_depth_size" not in settings:  # a result from before --depth-size sized the written maps
        settings["network_depth_size"], settings["depth_size"] = settings.get("depth_size", 64), 0
    options = PosesOptions(**{k: v for k, v in settings.items() if k in {f.name for f in fields(PosesOptions)}})
    if command.steps is None and command.time is None:
        raise ConfigError("give a fine-tuning budget: --steps and/or --time")
    budget = FinetuneOptions(steps=command.steps, time_s=parse_duration(command.time), lr=command.lr,
                             clip_frames=command.clip_frames, checkpoint_every=command.checkpoint_every)
    configure_threads(command.threads)
    checkpoint_path = folder / FINETUNE_CHECKPOINT
    if command.resume and not checkpoint_path.is_file():
        raise ConfigError(f"--resume: no fine-tuning checkpoint at {checkpoint_path}")
    marker = read_marker(folder)
    out = OutputFolder(folder, SCENE, settings=settings_hash("finetune", marker.get("settings_hash"), command.steps,
                                                               command.time, command.lr), overwrite=True).open()
    for notice in out.notices:
        reporter.warn(notice)
    with out:
        timings: dict = {}
        for stage in ("keyframes", "flow", "tracks", "matches"):  # what fine-tuning does not change
            if (folder / "work" / stage).is_dir():
                _link_tree(folder / "work" / stage, out.work / stage)
        keyframes = KeyframeSet.load(out.work / "keyframes")
        flows = FlowSet.load(out.work / "flow")
        recon_before = Reconstruction.load(folder / "work" / "reconstruction")
        intrinsics = recon_before.intrinsics
        device = resolve_device(command.device)
        if command.resume:
            checkpoint = load_checkpoint(checkpoint_path, device=device)
            state = AdaptState(checkpoint.step, checkpoint.optimizer_state, checkpoint.metadata.get("losses"),
                               checkpoint.metadata.get("seconds", 0.0))
            base_model = _model_path(checkpoint.metadata.get("base_model") or options.model)
            if budget.steps is not None and budget.steps <= state.step:
                raise ConfigError(f"the checkpoint is already at step {state.step}; ask for more --steps to continue")
        else:  # always from the model `poses` used, so runs with different budgets compare
            base_model = _model_path((previous.get("finetune") or {}).get("base_model") or options.model)
            checkpoint = load_checkpoint(base_model, device=device)
            state = AdaptState()
        if THREADS["count"]:
            import torch

            torch.set_num_threads(THREADS["count"])
        model = checkpoint.model
        clips = inference_stage.NetworkClips(keyframes.images, flows, checkpoint, device)
        clips.intrinsics = intrinsics
        metadata = {"train_config": checkpoint.metadata.get("train_config"), "base_model": base_model}

        def save(model, state):
            save_checkpoint(checkpoint_path, model, step=state.step, optimizer_state=state.optimizer,
                            metadata={**metadata, "losses": state.losses, "seconds": state.seconds})

        adopt(folder, "finetune")  # the checkpoint is flowcam's, even if this run stops early
        checkpoint_path.parent.mkdir(exist_ok=True)
        source = clips
        if command.hold_out:
            if not 0 < command.hold_out <= len(keyframes) - 3:
                raise ConfigError(f"--hold-out {command.hold_out}: keep at least 3 of the {len(keyframes)} keyframes")
            source = _FirstFrames(clips, len(keyframes) - command.hold_out)
        tick = time.perf_counter()
        model, info = adapt(model, source, options=budget, state=state, reporter=reporter, save=save)
        info["held_out_keyframes"] = keyframes.indices[len(keyframes) - command.hold_out:] if command.hold_out else []
        timings["finetune"] = round(time.perf_counter() - tick, 3)
        info.update(base_model=base_model, checkpoint=FINETUNE_CHECKPOINT)
        if info["interrupted"]:
            out.discard()
            return {"command": "finetune", "interrupted": True, "finetune": info, "folder": str(folder)}

        resumed: list = []
        inference_key = settings_hash("finetuned inference", state.step, time.time())
        inference = inference_stage.run_inference(
            model, clips, flows, given=intrinsics, static=keyframes.static, window=options.window,
            overlap=options.overlap, depth_size=options.network_depth_size, reporter=reporter)
        inference.intrinsics_info = {**previous["intrinsics"], "finetune": "kept from the result being fine-tuned"}
        inference.save(out.reset_stage("inference"))
        out.finish_stage("inference", inference_key)
        names = previous["images"]
        flow_key = _stage_key(out, "flow")
        scene = _estimate(out, inference_key, flow_key, keyframes, flows, inference, names, options,
                          intrinsics_given=previous["intrinsics_given"], max_observations=max_observations(options.max_memory),
                          reporter=reporter, timings=timings, resumed=resumed,
                          refine_focal=not previous["intrinsics_given"])
        summary = {k: v for k, v in previous.items() if k != "previous"}
        summary.update(_summary(keyframes, options, inference, scene, names, tuple(previous["written_image_size"]),
                                previous["intrinsics_given"]))
        summary["intrinsics"] = previous["intrinsics"]
        summary.update(
            command="finetune",
            previous={key: previous.get(key) for key in ("command", "frames_registered", "intrinsics_written",
                                                         "refinement", "finetune", "timings_s")},
            finetune={**info, "losses": state.losses[-200:]},
        )
        _link_tree(folder / "images", out.partial / "images")
        _export(out, keyframes, names, scene, tuple(previous["written_image_size"]), None, options, summary, reporter,
                timings, images_written=True)
        summary["timings_s"] = {**timings, "total": round(time.perf_counter() - started, 3)}
        export.write_summary(out.partial, summary)
        out.commit(keep=("finetune", "render"), extra={"summary": export.SUMMARY})
    return summary


def _stage_key(folder: OutputFolder, name: str) -> str:
    import json

    try:
        return json.loads((folder.work / name / "stage.json").read_text())["key"]
    except (OSError, ValueError, KeyError):
        return ""


# -- render -----------------------------------------------------------------------------------


@dataclass
class RenderCommand:
    """Options of `flowcam render`."""

    trajectory: str = "orbit"  # orbit, spiral, interp, input, or a TUM file of world_from_cam
    frames: int = 120
    degrees: float | None = None  # orbit: the arc (None: the arc the cameras cover, or 360)
    radius_scale: float = 1.0
    elevation: float | None = None  # orbit: degrees above the cameras' horizontal plane
    resolution: int = 128  # long side of the rendered frames
    fps: float = 24.0
    context: str | None = None  # comma-separated source frame numbers of the context keyframes
    renderer: str = "nerf"  # "nerf" (radiance field) or "points" (depth-map splatting)
    out: Path | None = None  # default DIR/render/TRAJECTORY (TRAJECTORY_points for the point renderer)
    device: str = "auto"
    overwrite: bool = False


RENDER = "render"  # the kind of result `render` writes


def scene_cameras(folder: Path, summary: dict) -> tuple[np.ndarray, list[int]]:
    """The keyframe cameras of a result in scene units, in keyframe order, and the keyframes
    (positions) of its main model, sparse/0."""
    from .reconstruction import Reconstruction

    recon = Reconstruction.load(folder / "work" / "reconstruction")
    world = recon.world_from_cam.copy()
    world[:, :3, 3] *= summary["scale"]["scene_scale"]
    return world, recon.main_piece()


def run_render(folder: Path, command: RenderCommand, reporter: Reporter = Reporter()) -> dict:
    """`flowcam render DIR`: frames, an MP4 and a depth MP4 along a camera path."""
    from . import export, render
    from .evaluation import read_tum
    from .workspace import adopt

    started = time.perf_counter()
    folder = Path(folder)
    summary = read_result(folder)
    if command.renderer not in ("nerf", "points"):
        raise ConfigError(f"--renderer {command.renderer!r}: choose 'nerf' or 'points'")
    if command.degrees is not None and not math.isfinite(command.degrees):
        raise ConfigError(f"--degrees {command.degrees}: not a finite number")
    named = command.trajectory in render.TRAJECTORIES
    if not named and not Path(command.trajectory).is_file():
        raise ConfigError(f"unknown trajectory {command.trajectory!r}",
                          f"choose one of {', '.join(render.TRAJECTORIES)} or give a TUM file")
    name = command.trajectory if named else Path(command.trajectory).stem
    out = Path(command.out) if command.out else folder / "render" / (name if command.renderer == "nerf" else f"{name}_{command.renderer}")
    world_all, piece = scene_cameras(folder, summary)
    world = world_all[piece]  # the path follows sparse/0's cameras (the only ones in one frame)
    warnings: list[str] = []
    degrees = command.degrees
    if command.trajectory == "orbit":
        arc = render.camera_arc_deg(world)
        if degrees is None:
            degrees = 360.0 if arc >= 300 else max(arc, 30.0)
            if arc < 300:
                warnings.append(f"the cameras cover {arc:.0f}° around the scene: orbiting that arc (the rest was never "
                                "seen; --degrees 360 renders it anyway)")
        elif abs(degrees) > arc + 30:
            warnings.append(f"--degrees {degrees:g} goes beyond the {arc:.0f}° the cameras cover: views there show "
                            "space nobody filmed (grey fog)")
    if named:
        path = render.camera_path(command.trajectory, world, frames=command.frames, degrees=degrees or 360.0,
                                  radius_scale=command.radius_scale, elevation_deg=command.elevation)
    else:
        poses = read_tum(command.trajectory)
        path = np.stack([poses[k] for k in sorted(poses)]) if poses else np.zeros((0, 4, 4))
    if len(path) == 0:
        raise ConfigError("the camera path is empty", "check --frames or the TUM file")
    if out.resolve().is_relative_to(folder.resolve()):
        adopt(folder, out.resolve().relative_to(folder.resolve()).parts[0])
    target = OutputFolder(out, RENDER, overwrite=command.overwrite).open()
    for message in target.notices + warnings:
        reporter.warn(message)
    with target:
        keyframes = KeyframeSet.load(folder / "work" / "keyframes")
        flows = FlowSet.load(folder / "work" / "flow")
        from .reconstruction import Reconstruction

        recon = Reconstruction.load(folder / "work" / "reconstruction")
        size = keyframes.working_size
        intrinsics = recon.intrinsics
        render_size = video.working_size(size[0], size[1], command.resolution)
        render_k = _scale_k(intrinsics, size, render_size)
        indices = keyframes.indices
        names = summary["images"]
        frames_rgb, frames_depth, contexts = [], [], []
        tick = time.perf_counter()
        if command.renderer == "points":
            files = [folder / "depth" / depth_stage.depth_names(names[k])[0] for k in piece]
            missing = [p.name for p in files if not p.is_file()]
            if missing:
                raise InputError(f"{folder}/depth lacks {missing[0]} (and {len(missing) - 1} more)",
                                 "the point renderer needs the depth maps 'flowcam poses' writes")
            stride = max(1, math.ceil(math.sqrt(len(files) * size[0] * size[1] / 400_000)))  # ~400k points
            points, colors = render.depth_point_cloud(
                (keyframes.images[k] for k in piece), (np.load(p) for p in files), world,
                intrinsics, stride=stride)
            with reporter.stage("render (points)", total=len(path)) as advance:
                for camera in path:
                    rgb, z = render.splat_points(points, colors, camera, render_k, render_size,
                                                 radius=max(1, round(render_size[0] / 256)))
                    frames_rgb.append(rgb)
                    frames_depth.append(z)
                    advance(1)
        else:
            import torch

            from . import inference as inference_stage
            from .model import load_checkpoint, resolve_device

            device = resolve_device(command.device)
            finetuned = folder / FINETUNE_CHECKPOINT
            model_path = finetuned if summary.get("finetune") and finetuned.is_file() else _model_path(summary["settings"].get("model"))
            checkpoint = load_checkpoint(model_path, device=device)
            model = checkpoint.model
            clips = inference_stage.NetworkClips(keyframes.images, flows, checkpoint, device)
            contexts = _context_positions(command.context, indices, piece)
            # the radiance field works in the network's depth units: undo the scene's scale
            unit = float(summary["scale"]["network_to_scene"]) or 1.0
            world_net = world_all.copy()
            world_net[:, :3, 3] /= unit
            path_net = path.copy()
            path_net[:, :3, 3] /= unit
            features, images_ctx, ks = [], [], None
            with torch.no_grad():
                for c in contexts:  # each context encoded with its neighbours' flow
                    lo, hi = max(0, c - 1), min(len(keyframes), c + 2)
                    clip = clips.clip(lo, hi, intrinsics)
                    encoded, _ = model.encode(clip)
                    features.append(encoded[c - lo])
                    images_ctx.append(clip.images[c - lo])
                    ks = clip.intrinsics
            context_features = torch.stack(features)
            context_images = torch.stack(images_ctx)
            world_from_context = torch.from_numpy(world_net[contexts]).to(context_features)
            k_render = torch.from_numpy(render_k).to(context_features)
            with reporter.stage("render (nerf)", total=len(path)) as advance:
                for camera in path_net:
                    rgb, z = render.render_nerf(model, context_features, context_images, world_from_context, ks,
                                                camera, k_render, render_size)
                    frames_rgb.append(rgb)
                    frames_depth.append(z * unit)
                    advance(1)
        seconds = time.perf_counter() - tick

        root = target.partial
        (root / "frames").mkdir()
        (root / "depth").mkdir()
        valid = np.concatenate([d[d > 0] for d in frames_depth]) if any((d > 0).any() for d in frames_depth) else None
        near, far = (np.percentile(valid, 2), np.percentile(valid, 98)) if valid is not None else (None, None)
        previews = [video.colorize_depth(d, near, far) for d in frames_depth]
        for i, (rgb, z) in enumerate(zip(frames_rgb, frames_depth)):
            video.write_image(root / "frames" / f"{i:06d}.png", rgb)
            np.save(root / "depth" / f"{i:06d}.npy", z.astype(np.float32))
        written = video.write_video(root / "render.mp4", frames_rgb, command.fps)
        video.write_video(root / "depth.mp4", previews, command.fps)
        (root / "cameras.tum").write_text(export.tum_lines(list(range(len(path))), path,
                                                           "time = rendered frame number"))
        record = {
            "command": "render",
            "scene": str(folder.resolve()),
            "settings": _settings(command),
            "renderer": command.renderer,
            "degrees": degrees if command.trajectory == "orbit" else None,
            "context_keyframes": [indices[c] for c in contexts],
            "frames": written,
            "size": list(render_size),
            "seconds_per_frame": round(seconds / max(written, 1), 4),
            "seconds_total": round(time.perf_counter() - started, 3),
            "warnings": warnings,
            "files": {"video": "render.mp4", "depth_video": "depth.mp4", "frames": "frames/", "depth": "depth/",
                      "cameras": "cameras.tum"},
        }
        write_json_atomic(root / "render.json", record)
        target.commit()
    record["out"] = str(out)
    return record


def _context_positions(text: str | None, indices: list[int], piece: list[int]) -> list[int]:
    """Positions of the context keyframes: given source frame numbers, or the first, middle and
    last of `piece` (sparse/0's keyframes: the others are in frames of their own)."""
    if text is None:
        return sorted({piece[0], piece[len(piece) // 2], piece[-1]})
    try:
        wanted = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--context {text!r}: give source frame numbers separated by commas") from None
    allowed = [indices[k] for k in piece]
    missing = [w for w in wanted if w not in allowed]
    if missing or not wanted:
        raise ConfigError(f"--context: {missing or text} not among the keyframes of sparse/0",
                          f"they are {allowed[:8]}{'…' if len(allowed) > 8 else ''}")
    return [indices.index(w) for w in wanted]
