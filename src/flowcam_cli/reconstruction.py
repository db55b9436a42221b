"""Stage 5, the reconstruction: the sparse model, bundle-adjusted with pycolmap.

FlowCam composes frame-to-frame poses, so it drifts. This stage runs in three phases:

1. `prepare_tracks`: the camera to start from and what the adjustment refines
   (`adjustment.choose_camera`); flow tracks cut where flow broke between keyframes (and, with
   `flow_confidence`, where the network trusts it least; with `track_span`, into pieces of at
   most that many keyframes); flow and feature tracks thinned and merged, and bounded to the
   memory budget (whole tracks, chosen evenly by a fixed hash of their id, so every keyframe
   keeps its share).
2. `run_starts`: the starts `init` asks for, each scored on the held-out feature tracks
   (`heldout`: `held_out_share` of them kept out of every adjustment and mapper). `auto` starts
   from COLMAP's own answer on our keyframes — its global mapper over the verified feature
   matches alone (`starts.features_start`) — kept as it is and adjusted with all tracks
   (`adjustment.sparse_model`); only where it fails (a keyframe unplaced, pieces, weak
   keyframes) or the intrinsics are unknown and the feature tracks do not settle the camera
   (`verdict.camera_settled`), the global mapper over flow and features (windows past
   `max_global_keyframes`) and, where that one has doubts too, the network's chained poses
   (across broken pairs re-localised by PnP on verified feature matches lifted with the
   network's depth: `bridged`; not for pieces that no track joins, `track_pieces`). The first start
   (PREFERENCE: all tracks adjusted first) not worse on the held-out tracks than the best beyond
   the score's noise is chosen (`heldout.choose`), so never worse by it than COLMAP's own answer.
   With unknown intrinsics (and `focal_from="features"`) the camera comes from an adjustment of
   the feature tracks alone where they determine it (`adjustment.feature_calibration`) and is
   held while all tracks adjust: chained flow pulls the focal length short. With known
   intrinsics (camera model auto, no distortion given, square pixels) the same kind of
   adjustment estimates k1 and k2 beside them, held, and keeps them only where their covariance
   puts them clearly off 0 (`adjustment.distortion_beside`): nominal intrinsics of a lens that
   distorts get its distortion, rectified or distortion-free video keeps the given pinhole.
   `undo_rolling_shutter` (phase 2b): where the cameras turn fast enough for a readout to
   matter, short adjustments of the feature tracks moved by candidate readouts (`rolling`: rows
   or columns, either way) find the one the held-out tracks favour (`look_for_shutter`: with the
   intrinsics known, once, from COLMAP's answer as it is, before phase 2 adjusts it with all
   tracks — where a shutter is seen that brings ROLLING_LEAVE_OUT_GAIN more of the held-out
   observations within the inlier bound, that adjustment is left out: on rolled observations it
   loses to the answer, and once they are undone it adds nothing; else from the chosen start);
   beyond their noise, phase 1 and the chosen start alone (`run_starts(only=)`: the rest of
   phase 2 chose it on this video) run again on the observations with it undone, kept only where
   the held-out tracks (undone alike) say so beyond SIGNIFICANT_Z standard errors; each next pass
   tries the readout again from the kept one's cameras (`refine_readout`).
3. `describe`: the pieces the model holds together, the weakly seen keyframes, the warnings, the
   verdict (`verdict.assess`) and where each keyframe's pose came from.

The result (`Reconstruction`, in work/reconstruction/) holds the cameras, the intrinsics, the
COLMAP model at the working size and the statistics (`ReconstructionStats`). The module is
longer than most: its phases share the starts' options and figures, read together (phase 2b
runs phases 1 and 2 again).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from . import colmap, heldout, rolling
from .adjustment import (
    BA_ITERATIONS,
    CALIBRATION_OBSERVATIONS,
    LOSS_SCALE_PX,
    MAX_TRACK_OBSERVATIONS,
    MIN_CALIBRATION_POINTS,
    OUTLIER_PX,
    Views,
    as_it_is,
    bounded,
    choose_camera,
    distortion_beside,
    feature_calibration,
    merge_tracks,
    quick_fit,
    sparse_model,
    square_pixels,
    thin_tracks,
)
from .arrays import DiskArray
from .errors import ConfigError, GeometryError, InputError
from .starts import (
    GLOBAL_WINDOW,
    GLOBAL_WINDOW_OVERLAP,
    MAX_GLOBAL_KEYFRAMES,
    NETWORK_FREE_STARTS,
    bridge,
    features_start,
    global_start,
    windowed_global_start,
)
from .tracks import Tracks, connected_pieces, split_at_pairs, split_by_span, split_unconfident
from .verdict import MIN_COVISIBLE, MIN_FRAME_OBSERVATIONS, Verdict, assess, camera_settled, mapper_doubts
from .workspace import parse_size, read_record, tuning

VERSION = 17  # 2: focal uncertainty; 3: pieces; 4: windows; 5: focal from the feature tracks; 6: k1 where supported;
# 7: the Cauchy loss's scale 2 -> 0.5 px; 8: COLMAP's own answer first, by the held-out score; 9: beyond its noise
# 10: no PnP links in the adjustments (re-localised across broken flow only for the network's start)
# 11: unknown intrinsics the feature tracks settle: COLMAP's own answer alone, no other start
# 12: known intrinsics: k1, k2 beside them where the feature tracks support them; 13: a rolling shutter undone;
# 14: its passes rerun the chosen start alone; the readout at the peak of the trials' parabola
# 15: the readout tried again from each kept pass's cameras for the next
# 16: the readout trials from COLMAP's answer as it is; a shutter seen there leaves its all-tracks adjustment out
# 17: the readout's direction tried at a quarter of the frame interval, not a half
DEFAULT_MAX_OBSERVATIONS = 2_000_000  # about 3.5 GB of bundle adjustment; --max-memory scales it
BYTES_PER_OBSERVATION = 2000  # peak memory per adjusted observation (global mapper, Ceres, covariance), with margin
MEMORY_BASE = 750 * 2**20  # the resident memory before the adjustment (libraries and the other stages), with margin
REFINE = ("ba", "none")
INIT = ("auto", "network", "global", "features", "all") + tuple(NETWORK_FREE_STARTS)
CHOOSE = ("held_out", "observations")
ROLLING_SHUTTER = ("auto", "off")
PREFERENCE = ("features+tracks", "global", "network")  # among starts the held-out score cannot tell apart: all tracks
CAMERA_MODELS = ("auto",) + colmap.CAMERA_MODELS
FOCAL_FROM = ("all", "features")


@dataclass(frozen=True)
class ReconstructionOptions:
    """How the sparse model is made (`flowcam poses --refine, --init, --camera-model,
    --distortion, --flow-confidence, --track-span, --focal-from, --max-memory`), and the
    constants of its rules (not flags: benchmarks and tests vary them with `dataclasses.replace`)."""

    refine: str = "ba"  # "ba": bundle adjustment over flow tracks; "none": feed-forward only
    init: str = "auto"  # where the adjustment starts: "auto" (COLMAP's own answer first, see run_starts), "network",
    # "global" (mapper over flow and features), "features" (over the feature matches alone), "all" (for measuring)
    camera_model: str = "auto"  # auto (distortion where the feature tracks support it; unknown intrinsics
    # estimated), pinhole, simple_radial, opencv
    distortion: tuple[float, ...] | None = None  # k1, k2[, p1, p2] with the given intrinsics
    flow_confidence: float = 0.0  # the share of each pair's flow-track steps the network trusts least, cut (0: off)
    track_span: int = 0  # flow tracks cut into pieces of at most this many keyframes (0: whole tracks)
    focal_from: str = "features"  # unknown intrinsics: the "features" set and hold the focal length, or "all" tracks
    max_memory: str | None = None  # e.g. "4G": bounds the bundle adjustment (None: DEFAULT_MAX_OBSERVATIONS)
    loss_scale_px: float = tuning(LOSS_SCALE_PX)
    outlier_px: float = tuning(OUTLIER_PX)
    min_calibration_points: int = tuning(MIN_CALIBRATION_POINTS)
    max_global_keyframes: int = tuning(MAX_GLOBAL_KEYFRAMES)
    global_window: int = tuning(GLOBAL_WINDOW)
    global_window_overlap: int = tuning(GLOBAL_WINDOW_OVERLAP)
    held_out_share: float = tuning(heldout.HELD_OUT_SHARE)  # of the feature tracks, kept out of every adjustment
    # and mapper to score the starts by (0: none, then the first start in the order of preference)
    choose: str = tuning("held_out")  # the rule among the starts: "held_out" (score), or "observations" (kept)
    anchor: bool = tuning(True)  # init "auto" starts from COLMAP's own answer, the flow-based starts only where
    # it fails (False: the global mapper over flow and features first, as before issue 29)
    rolling_shutter: str = "auto"  # "auto": a rolling shutter undone where the held-out tracks say so; "off"
    rolling_passes: int = tuning(2)  # the chosen start again from the undone observations, each from the last's cameras

    def check(self) -> None:
        for name, allowed in (("refine", REFINE), ("init", INIT), ("camera_model", CAMERA_MODELS),
                              ("focal_from", FOCAL_FROM), ("choose", CHOOSE), ("rolling_shutter", ROLLING_SHUTTER)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"--{name.replace('_', '-')} {getattr(self, name)!r}: choose one of {', '.join(allowed)}")
        if self.distortion is not None and (len(self.distortion) not in (1, 2, 4)
                                            or not all(np.isfinite(v) for v in self.distortion)):
            raise ConfigError(f"--distortion {self.distortion}: one, two or four finite numbers k1[,k2[,p1,p2]]")
        if not 0 <= self.flow_confidence <= 0.9:  # (NaN fails too)
            raise ConfigError(f"--flow-confidence {self.flow_confidence}: a share in [0, 0.9] (0 = off)")
        if self.track_span < 0 or self.track_span == 1:
            raise ConfigError(f"--track-span {self.track_span}: at least 2 keyframes (0 = whole tracks)")
        self.max_observations()

    @property
    def adjust(self) -> bool:
        return self.refine == "ba"

    def max_observations(self) -> int:
        """How many observations the bundle adjustment may hold under `max_memory`."""
        limit = parse_size(self.max_memory)
        if limit is None:
            return DEFAULT_MAX_OBSERVATIONS
        least = MEMORY_BASE + 100_000 * BYTES_PER_OBSERVATION
        if limit < least:
            raise ConfigError(f"--max-memory {self.max_memory}: flowcam needs at least about {least / 2**30:.1f} GB",
                              "give more, e.g. --max-memory 2G")
        return int((limit - MEMORY_BASE) / BYTES_PER_OBSERVATION)


@dataclass
class ReconstructionInputs:
    """What the stage reads: the network's estimate (`inference.Inference`), the keyframes, the
    flow tracks with the keyframe pairs where flow broke, and the verified feature matches."""

    world_from_cam: np.ndarray  # (frame, 4, 4) the network's feed-forward cameras
    intrinsics: np.ndarray  # (3, 3) at the working size: given, or the network's estimate
    depth: np.ndarray  # (frame, hd, wd) the network's z-depth
    pose_source: list[str]  # per keyframe, where the network's pose came from
    images: DiskArray  # (frame, height, width, 3) the keyframes at the working size
    names: list[str]  # the written image names
    indices: list[int]  # source frame numbers
    tracks: Tracks  # flow tracks
    broken: list[int]  # keyframe pairs (i, i + 1) where flow failed
    features: object | None = None  # matching.FeatureMatches, or None
    intrinsics_known: bool = False  # given by the user: held; else refined
    static: bool = False  # a static camera: one pose, nothing to adjust
    flow_confidence: np.ndarray | None = None  # (pair, rows, cols) the network's trust in the flow

    @property
    def size(self) -> tuple[int, int]:
        return (self.images.frame_shape[1], self.images.frame_shape[0])

    @staticmethod
    def from_stages(inference, keyframes, tracks: Tracks, broken: list[int], features, names: list[str], *,
                    intrinsics_known: bool) -> ReconstructionInputs:
        return ReconstructionInputs(inference.world_from_cam, inference.intrinsics, inference.depth,
                                    inference.pose_source, keyframes.images, list(names), keyframes.indices, tracks,
                                    broken, features, intrinsics_known, keyframes.static, inference.flow_confidence)

    @staticmethod
    def load(work: Path, names: list[str] | None = None, *, intrinsics_known: bool) -> ReconstructionInputs:
        """The inputs as a finished run left them in its work area (`DIR/work`); `names`: the
        written image names (default: the source frame numbers)."""
        from .flow import FlowSet
        from .inference import Inference
        from .keyframes import KeyframeSet
        from .matching import FeatureMatches
        from .tracks import broken_pairs, load_tracks

        work = Path(work)
        keyframes = KeyframeSet.load(work / "keyframes")
        features = FeatureMatches.load(work / "matches") if (work / "matches" / "matches.json").is_file() else None
        return ReconstructionInputs.from_stages(
            Inference.load(work / "inference"), keyframes, load_tracks(work / "tracks"),
            [] if keyframes.static else broken_pairs(FlowSet.load(work / "flow")), features,
            names or [f"{i}.png" for i in keyframes.indices], intrinsics_known=intrinsics_known)


@dataclass
class ReconstructionStats:
    """The figures of a reconstruction. The values other modules read are fields; `details`
    holds the rest (per-start reports, the adjustment's passes, the tracks' cuts) as they were
    measured. `to_dict` is the summary's "refinement"."""

    mode: str  # "ba": bundle-adjusted; "none": feed-forward (--refine none); "none (fallback)": adjustment failed
    start: str  # the chosen start: "global", "network", ...
    verdict: Verdict
    points3D: int
    tracks: int  # tracks given to the chosen adjustment
    observations_per_frame: list[int]
    rms_px: float  # reprojection RMS after outlier removal
    reprojection_error_px_before: float
    reprojection_error_px_after: float
    camera: dict  # the adjusted camera at the working size (colmap.camera_record)
    focal_refined: bool = False  # the focal length was unknown and adjusted (then the next two are set)
    focal_uncertainty: dict | None = None  # colmap.focal_uncertainty (None: not determined)
    focal_source: str | None = None  # what set the focal length
    details: dict = field(default_factory=dict)

    @property
    def adjusted(self) -> bool:
        return self.mode == "ba"

    @property
    def focal_std_pct(self) -> float | None:
        return (self.focal_uncertainty or {}).get("focal_std_pct")

    def to_dict(self) -> dict:
        out = dict(self.details)
        for f in fields(self):
            if f.name in ("details", "focal_refined") or (f.name.startswith("focal_") and not self.focal_refined):
                continue
            out[f.name] = self.verdict.to_dict() if f.name == "verdict" else getattr(self, f.name)
        return out

    @staticmethod
    def from_dict(record: dict) -> ReconstructionStats:
        record = dict(record)
        typed = {f.name for f in fields(ReconstructionStats)} - {"details", "focal_refined", "verdict"}
        values = {name: record.pop(name) for name in typed if name in record}
        verdict = Verdict.from_dict(record.pop("verdict", None)) or Verdict("good")
        return ReconstructionStats(**values, verdict=verdict, focal_refined="focal_uncertainty" in values,
                                   details=record)


@dataclass
class Reconstruction:
    """The refined estimate (the stage's result, in work/reconstruction/)."""

    world_from_cam: np.ndarray  # (frame, 4, 4)
    intrinsics: np.ndarray  # (3, 3) at the working size
    model_dir: Path  # the COLMAP model (binary) at the working size
    stats: ReconstructionStats
    pose_source: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    weak_keyframes: list[int] = field(default_factory=list)  # positions
    pieces: list[list[int]] = field(default_factory=list)  # positions of each model's keyframes, largest first
    # (always set by `reconstruct`: one piece of every keyframe when the video held together)
    unroll: dict | None = None  # the rolling shutter the observations were undone with: "velocity" (frame, 3),
    # "intrinsics" (3, 3), "readout", "axis" (`rolling.unroll`'s arguments); None: a global shutter

    def unrolled(self, xy: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """Pixels of keyframes `frame` moved as the observations were (`unroll`; unchanged without)."""
        if self.unroll is None:
            return np.asarray(xy, np.float64)
        return self._unrolled(xy, frame, np.asarray(self.unroll["velocity"]))

    def unrolled_between(self, xy: np.ndarray, index: float, keyframes: list[int], keyframe_indices) -> np.ndarray:
        """Pixels of video frame `index` between the keyframes moved alike, by the turn of these
        cameras over the gap it lies in (`rolling.gap_velocity`): `keyframes` the positions of the
        ones either side of it, in its piece (`frames.neighbours`), `keyframe_indices` every
        keyframe's frame number."""
        if self.unroll is None:
            return np.asarray(xy, np.float64)
        order = sorted(keyframes, key=lambda k: keyframe_indices[k])
        velocity = rolling.gap_velocity(self.world_from_cam[order], [keyframe_indices[k] for k in order], index)
        return self._unrolled(xy, np.zeros(len(xy), np.int64), velocity[None])

    def _unrolled(self, xy: np.ndarray, frame: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        u = self.unroll
        return rolling.unroll(xy, frame, velocity, np.asarray(u["intrinsics"]), tuple(u["size"]), u["readout"],
                              u["axis"])

    def main_piece(self) -> list[int]:
        """The keyframes (positions) of sparse/0: the largest piece."""
        return self.pieces[0]

    def model(self):
        return colmap.read_reconstruction(self.model_dir)

    def save(self, folder: Path) -> None:
        np.save(folder / "world_from_cam.npy", self.world_from_cam)
        (folder / "reconstruction.json").write_text(json.dumps({
            "version": VERSION, "intrinsics": self.intrinsics.tolist(), "stats": self.stats.to_dict(),
            "pose_source": self.pose_source, "warnings": self.warnings, "weak_keyframes": self.weak_keyframes,
            "pieces": self.pieces, "unroll": self.unroll},
            indent=1, default=_plain))

    @staticmethod
    def load(folder: Path) -> Reconstruction:
        record = read_record(folder / "reconstruction.json", "the reconstruction", VERSION)
        try:
            world = np.load(folder / "world_from_cam.npy")
        except (OSError, ValueError) as exc:
            raise InputError(f"the reconstruction in {folder} is unreadable ({exc})", "rerun 'flowcam poses'") from None
        return Reconstruction(world, np.array(record["intrinsics"]), folder / "model",
                              ReconstructionStats.from_dict(record["stats"]), record["pose_source"],
                              record["warnings"], record["weak_keyframes"], record["pieces"], record.get("unroll"))


def _plain(value):
    return value.tolist() if isinstance(value, np.ndarray) else float(value)


# -- 1. the tracks ----------------------------------------------------------------------------


@dataclass
class PreparedTracks:
    """What `prepare_tracks` gives the adjustments."""

    camera: object  # the pycolmap camera to start from
    refine_focal: bool
    refine_extra: bool  # distortion refined
    select_distortion: bool  # camera model auto: k1 kept only where the feature tracks determine it
    world_from_cam: np.ndarray  # the network's start (re-localised across broken pairs once `bridged`)
    pose_source: list[str]
    flow_tracks: Tracks  # cut, not thinned (the global mapper's and the network-free starts' input)
    all_tracks: Tracks  # flow and feature tracks, thinned and bounded
    calibration_tracks: Tracks | None  # the feature tracks that set an unknown focal length (or test a distortion)
    unbridged: list[tuple[int, int]]  # broken pairs no feature match re-localised (once `bridged`)
    features: object | None  # the feature matches the adjustments and mappers see (held-out ones removed)
    held_out: Tracks  # the feature tracks no adjustment or mapper sees, to score the starts by
    max_observations: int
    stats: dict
    warnings: list[str]

    @property
    def ba_iterations(self) -> int:
        """The most iterations one start's adjustments take (for progress)."""
        if self.calibration_tracks is None:
            return BA_ITERATIONS
        return BA_ITERATIONS * (3 if self.select_distortion and self.refine_extra else 2)


def prepare_tracks(inputs: ReconstructionInputs, options: ReconstructionOptions) -> PreparedTracks:
    """Phase 1 (see the module docstring)."""
    size = inputs.size
    warnings: list[str] = []
    pose_source = list(inputs.pose_source)
    camera, refine_focal, refine_extra = choose_camera(
        options.camera_model, size, inputs.intrinsics, intrinsics_known=inputs.intrinsics_known,
        distortion=tuple(options.distortion) if options.distortion else None)
    if inputs.static:
        refine_focal = refine_extra = False
    cap = options.max_observations()
    steps_cut = dropped = 0
    observations = len(inputs.tracks.point)
    tracks = split_at_pairs(inputs.tracks, inputs.broken)  # flow through a broken pair is chance, not evidence
    cut_at_breaks = observations - len(tracks.point)
    confidence = inputs.flow_confidence
    if options.flow_confidence > 0 and confidence is not None and len(confidence):
        observations = len(tracks.point)
        tracks, steps_cut = split_unconfident(tracks, confidence, size, options.flow_confidence)
        dropped = observations - len(tracks.point)
    if options.track_span:
        tracks = split_by_span(tracks, options.track_span)
    features, held_out = (heldout.split(inputs.features, options.held_out_share) if inputs.features is not None
                          else (None, heldout.empty()))
    parts = [thin_tracks(tracks, MAX_TRACK_OBSERVATIONS)]
    if features is not None and features.tracks.count:
        parts.append(thin_tracks(features.tracks, MAX_TRACK_OBSERVATIONS))
    all_tracks = merge_tracks(parts)
    uncapped = len(all_tracks.point)
    all_tracks, share = bounded(all_tracks, cap)
    # known intrinsics without distortion, camera model auto: whether the feature tracks support one beside them
    test_distortion = (options.camera_model == "auto" and inputs.intrinsics_known and not options.distortion
                       and not inputs.static and square_pixels(inputs.intrinsics))
    calibration_tracks = None  # the feature tracks that set the camera's unknowns: at most CALIBRATION_OBSERVATIONS
    if ((refine_focal and options.focal_from == "features") or test_distortion) and len(parts) > 1:
        calibration_tracks = bounded(parts[1], min(cap or CALIBRATION_OBSERVATIONS, CALIBRATION_OBSERVATIONS))[0]
    stats = {"broken_pairs": len(inputs.broken), "observations_before_cap": uncapped, "observation_cap": cap,
             "feature_tracks": features.tracks.count if features is not None else 0,
             "flow_confidence_share": options.flow_confidence, "flow_steps_cut_by_confidence": steps_cut,
             "flow_observations_dropped_by_confidence": dropped, "track_span": options.track_span,
             "flow_observations_dropped_at_breaks": cut_at_breaks, "held_out_tracks": held_out.count}
    if share < 1:
        stats["observations_share"] = share
        warnings.append(f"the bundle adjustment used {100 * share:.0f} % of the {uncapped} track observations, to "
                        f"stay within the memory bound (--max-memory)")
    return PreparedTracks(camera, refine_focal, refine_extra, options.camera_model == "auto", inputs.world_from_cam,
                          pose_source, tracks, all_tracks, calibration_tracks, [], features, held_out, cap, stats,
                          warnings)


def bridged(prepared: PreparedTracks, inputs: ReconstructionInputs) -> np.ndarray:
    """The network's cameras re-localised across broken pairs (`starts.bridge`), worked out the
    first time a start needs them (its report, warnings and pose sources into `prepared`). Its
    PnP matches are verified feature matches, already in the feature tracks: no adjustment
    counts them twice."""
    if "bridges" not in prepared.stats:
        prepared.world_from_cam, bridges, placed = bridge(
            inputs.world_from_cam, inputs.intrinsics, inputs.depth, inputs.size, inputs.broken, prepared.features)
        for b in placed:
            prepared.pose_source[b] = "re-localised by PnP on feature matches (flow failed before it)"
        relocalised = sum(e["bridged"] for e in bridges)
        if relocalised:
            prepared.warnings.append(f"optical flow failed between {len(bridges)} keyframe pair(s); {relocalised} "
                                     "re-localised with verified feature matches")
        prepared.unbridged = [tuple(e["pair"]) for e in bridges if not e["bridged"]]
        prepared.stats["bridges"] = bridges
    return prepared.world_from_cam


# -- 2. the starts ----------------------------------------------------------------------------


def track_pieces(tracks: Tracks, frames: int) -> int:
    """How many pieces the tracks hold the keyframes in (joined by at least MIN_COVISIBLE[1]
    points, as `find_pieces` joins a model's): no adjustment of them gives fewer."""
    return len(connected_pieces(tracks.point, tracks.frame, frames, MIN_COVISIBLE[1]))


def adjust_start(prepared: PreparedTracks, views: Views, options: ReconstructionOptions, world: np.ndarray,
                 camera, advance, init: str = "depth", adjusted: bool = False):
    """One start's adjustment (`adjustment.sparse_model`: the model, its figures, whether it is
    usable); the camera's unknowns from the feature tracks alone where they determine them, held
    while all tracks adjust: an unknown focal length (and k1), or a distortion beside known
    intrinsics (`adjustment.distortion_beside`). `adjusted`: the start is a mapper's answer,
    bundle-adjusted with its camera free (`adjustment.feature_calibration`)."""
    calibration, known = None, not prepared.refine_focal
    if prepared.calibration_tracks is not None:
        if known:
            held, calibration = distortion_beside(world, camera, views, prepared.calibration_tracks, options,
                                                  advance=advance, init=init)
        else:
            held, calibration = feature_calibration(world, camera, views, prepared.calibration_tracks, options,
                                                    refine_extra=prepared.refine_extra,
                                                    select_distortion=prepared.select_distortion, advance=advance,
                                                    init=init, adjusted=adjusted)
        if held is not None:  # from the features' cameras, which agree with it
            result = sparse_model(held[0], held[1], views, prepared.all_tracks, options, adjust=True,
                                  refine_focal=False, refine_extra=False, advance=advance, init="triangulate")
            result[1].update({"distortion": calibration, "distortion_source": "feature tracks (k1, k2 beside the "
                              "given intrinsics, held while all tracks adjust)"} if known else
                             {"calibration": calibration, "focal_source": "feature tracks (held while all tracks "
                              "adjust)", "focal_uncertainty": calibration["focal_uncertainty"]})
            return result
    result = sparse_model(world, camera, views, prepared.all_tracks, options, adjust=True,
                          refine_focal=prepared.refine_focal, refine_extra=prepared.refine_extra, advance=advance,
                          init=init)
    if calibration is not None:
        result[1].update({"distortion": calibration} if known else
                         {"calibration": calibration, "focal_source": f"all tracks ({calibration['rejected']})"})
    elif prepared.refine_focal:
        result[1]["focal_source"] = "all tracks"
    return result


def _unadjusted(prepared: PreparedTracks, inputs, views: Views, options: ReconstructionOptions,
                advance=lambda n=1: None):
    """The network's cameras with points from its depth, kept where they agree (no adjustment)."""
    return sparse_model(bridged(prepared, inputs), prepared.camera, views, prepared.all_tracks, options, adjust=False,
                        refine_focal=False, refine_extra=False, advance=advance)


@dataclass
class Starts:
    """What `run_starts` gives: every start's adjustment (model, figures, usable), the chosen
    one, whether the result is adjusted, and the figures of the starts."""

    results: dict
    chosen: str
    adjusted: bool
    stats: dict
    warnings: list[str]


def run_starts(prepared: PreparedTracks, inputs: ReconstructionInputs, options: ReconstructionOptions, folder: Path,
               reporter, only: str | None = None, rolled=None) -> Starts:
    """Phase 2 (see the module docstring; `folder`: the global mapper's scratch space). `only`: the
    one start of that name (a rolling-shutter pass: the start chosen before), none of the others.
    `rolled(name, model)`: whether a start's cameras show a rolling shutter that explains much of
    the held-out error (`look_for_shutter`), asked of COLMAP's answer as it is (`init` auto, the
    intrinsics known); where they do, its adjustment with all tracks is not run on the rolled
    observations (the passes of phase 2b rerun COLMAP's answer from the undone ones)."""
    frames, views = len(inputs.names), Views(inputs.names, inputs.images, inputs.depth, inputs.size)
    adjust = options.adjust and not inputs.static
    start, stats, warnings = options.init, {}, []
    if only is not None:  # the `init` that runs that start, and no other beside it
        start = {"features+tracks": "features"}.get(only, only)
    starts: dict = {}
    reasons: list[str] = []
    total = prepared.ba_iterations
    anchored = False  # COLMAP's own answer placed every keyframe in one model, without doubts
    if (adjust and (start in ("features", "all") or (start == "auto" and options.anchor))
            and 3 <= frames <= options.max_global_keyframes and prepared.features is not None
            and len(prepared.features.pairs)):
        with reporter.stage("global mapper (features)", total=None):
            world, mapped, report = features_start(inputs.names, prepared.camera, prepared.features,
                                                   intrinsics_known=not prepared.refine_focal, folder=folder)
        stats["features_mapper"] = report
        report["registered"] = 0 if world is None else int(np.isfinite(world[:, 0, 0]).sum())
        if report["registered"] == frames and len(report.get("models", [])) <= 1:
            starts["features"] = as_it_is(world, mapped, views, prepared.all_tracks, options)
            if prepared.refine_focal:
                starts["features"][1]["focal_source"] = "COLMAP's global mapper over the feature matches"
            shutter = (only is None and rolled is not None and start == "auto" and not prepared.refine_focal
                       and starts["features"][2] and rolled("features", starts["features"][0]))
            if shutter:  # the flow tracks, rolled alike, lose to it there and add nothing once undone
                stats["all_tracks_left_out"] = ("a rolling shutter seen in COLMAP's answer: it is rerun from the "
                                                "undone observations")
            if only in (None, "features+tracks") and not shutter:
                with reporter.stage("bundle adjustment (features start)", total=total) as advance:
                    starts["features+tracks"] = adjust_start(prepared, views, options, world, mapped, advance,
                                                             init="triangulate", adjusted=True)
            # unknown intrinsics: its mapper's camera can be far off (k1 of the wrong sign) unless our
            # feature tracks alone then determine it
            anchored = only is None and not mapper_doubts(starts["features"][0], True, frames) and (
                not prepared.refine_focal or camera_settled(*starts["features+tracks"][1:]))
    if adjust and (start in ("global", "all") or (start == "auto" and not anchored)) and frames >= 3:
        # the mapper's input bounded like the adjustment's: its memory grows with the correspondences
        known = not prepared.refine_focal
        if frames > options.max_global_keyframes:
            world, mapped, report = windowed_global_start(
                inputs.names, prepared.camera, prepared.flow_tracks, prepared.features, bridged(prepared, inputs),
                intrinsics_known=known, folder=folder, max_observations=prepared.max_observations, reporter=reporter,
                size=options.global_window, overlap=options.global_window_overlap)
        else:
            with reporter.stage("global mapper", total=None):
                world, mapped, report = global_start(inputs.names, prepared.camera,
                                                     bounded(prepared.flow_tracks, prepared.max_observations)[0],
                                                     prepared.features, intrinsics_known=known, folder=folder)
        stats["global_mapper"] = report
        registered = 0 if world is None else int(np.isfinite(world[:, 0, 0]).sum())
        report["registered"] = registered
        if registered == frames:
            with reporter.stage("bundle adjustment", total=total) as advance:
                starts["global"] = adjust_start(prepared, views, options, world, mapped, advance, init="triangulate",
                                                adjusted=frames <= options.max_global_keyframes)  # one mapper run
            reasons = mapper_doubts(starts["global"][0], starts["global"][2], frames)
            pieces = len(report.get("models", []))
            if pieces > 1 and track_pieces(prepared.all_tracks, frames) < pieces:  # ours may join what it left apart
                reasons.append(f"the global mapper placed the keyframes in {pieces} pieces")
            elif pieces > 1:  # a cut no track crosses: no adjustment joins the pieces, the network's start neither
                stats["pieces_no_track_joins"] = pieces
            if report.get("filled_from_network"):
                reasons.append(f"{len(report['filled_from_network'])} keyframe(s) no window of the global mapper "
                               "placed started from the network's motion")
        else:
            reasons = [f"the global mapper registered {registered} of {frames} keyframes"
                       + (f" in {len(report['models'])} pieces" if len(report.get("models", [])) > 1 else "")]
    if start in ("network", "all") or not adjust or (start == "auto" and not anchored and (reasons or not starts)):
        with reporter.stage("bundle adjustment (network start)" if adjust else "sparse points",
                            total=total if adjust else None) as advance:
            starts["network"] = adjust_start(prepared, views, options, bridged(prepared, inputs), prepared.camera,
                                             advance) if adjust else _unadjusted(prepared, inputs, views, options, advance)
    stats["network_start_because"] = reasons
    if adjust and start in NETWORK_FREE_STARTS:  # for measuring what the network's start is worth
        world = NETWORK_FREE_STARTS[start](prepared.flow_tracks, prepared.camera, frames)
        with reporter.stage(f"bundle adjustment ({start} start)", total=total) as advance:
            starts[start] = adjust_start(prepared, views, options, world, prepared.camera, advance, init="triangulate")
    if only is not None:  # the start it derives from (COLMAP's answer under its adjustment) is no candidate
        starts = {name: result for name, result in starts.items() if name == only}
    usable = {name: result for name, result in starts.items() if result[2] or not adjust}
    if not usable:
        warnings.append("bundle adjustment did not give a usable solution (or had too few tracks to run); "
                        "kept the feed-forward poses")
        usable = {"network": _unadjusted(prepared, inputs, views, options)}
        adjust = False
    models = {name: result[0] for name, result in {**starts, **usable}.items()}
    cameras = {name: colmap.read_model(rec, frames)[0] for name, rec in models.items()}
    held, errors = heldout.scores({name: (cameras[name], colmap.read_camera(rec)) for name, rec in models.items()},
                                  prepared.held_out)
    preferred = sorted(usable, key=lambda n: PREFERENCE.index(n) if n in PREFERENCE else len(PREFERENCE))
    chosen, stats["choice"] = heldout.choose({name: (usable[name][1], held[name]) for name in preferred},
                                             options.choose, errors, prepared.held_out)
    stats["start"] = chosen
    stats["starts"] = {name: {"observations_kept": r[1]["observations_kept"],
                              "reprojection_error_px": r[1]["reprojection_error_px_after"], "held_out": held[name]}
                       for name, r in starts.items()}
    # every start's cameras (work/reconstruction/candidates.npz), to measure what each is worth
    np.savez(folder / "candidates.npz", **{name.replace("+", "_plus_"): cameras[name] for name in starts})
    return Starts(usable, chosen, adjust, stats, warnings)


# -- 3. the result ----------------------------------------------------------------------------


def find_pieces(rec, frames: int) -> list[list[int]]:
    """The model's keyframes (positions) grouped into the pieces that its points hold together
    (see `tracks.connected_pieces`: keyframes joined by at least MIN_COVISIBLE[1] points),
    largest first; keyframes joined to no other are in none."""
    point, frame = colmap.track_elements(rec)
    return [p for p in connected_pieces(point, frame, frames, MIN_COVISIBLE[1]) if len(p) >= 2] or [list(range(frames))]


def describe(prepared: PreparedTracks, starts: Starts, inputs: ReconstructionInputs, options: ReconstructionOptions,
             folder: Path, unroll: dict | None = None) -> Reconstruction:
    """Phase 3 (see the module docstring): the chosen model written to folder/model, and the result."""
    frames, indices, static = len(inputs.names), inputs.indices, inputs.static
    rec, stats_model, _ = starts.results[starts.chosen]
    stats = {**prepared.stats, **{k: v for k, v in starts.stats.items() if k not in ("start", "starts")},
             **stats_model, "start": starts.chosen, "starts": starts.stats["starts"]}
    warnings = prepared.warnings + starts.warnings
    adjust = starts.adjusted
    if stats["points3D"] == 0:
        raise GeometryError("no 3D points could be triangulated from the flow tracks",
                            "the video may be too short, too blurry or without texture")
    refined, refined_k, _, _ = colmap.read_model(rec, frames)
    counts = colmap.observation_counts(rec, frames)
    stats["observations_per_frame"] = counts.tolist()
    weak = [] if static else [int(i) for i in np.flatnonzero(counts < MIN_FRAME_OBSERVATIONS)]
    pieces = [list(range(frames))] if static else find_pieces(rec, frames)
    stats["pieces"] = [[indices[i] for i in piece] for piece in pieces]  # source frame numbers
    registered = {i for piece in pieces for i in piece}
    unregistered = [i for i in range(frames) if i not in registered]
    if len(pieces) > 1:
        described = "; ".join(f"sparse/{n}: {len(p)} keyframes, frames {indices[p[0]]}–{indices[p[-1]]}"
                              for n, p in enumerate(pieces[:6])) + ("; …" if len(pieces) > 6 else "")
        warnings.append(f"the video came apart into {len(pieces)} pieces that no verified point joins ({described}); "
                        "each is its own model with its own scale and frame — transforms.json and the trajectories "
                        "hold sparse/0 only. A cut in the video, or frames too blurred or dark to match there? "
                        "Otherwise try --stride 1 or a lower --flow-target")
    piece_of = {i: n for n, piece in enumerate(pieces) for i in piece}
    guessed = [(a, b) for a, b in prepared.unbridged if a in piece_of and piece_of[a] == piece_of.get(b) and not adjust]
    if guessed:  # without the adjustment, nothing but the network's chained poses joins them
        named = ", ".join(f"{indices[a]}→{indices[b]}" for a, b in guessed[:5]) + ("…" if len(guessed) > 5 else "")
        warnings.append(f"optical flow failed between keyframes {named} and no verified feature match re-localised "
                        "the next keyframe: the path may be wrong there — a cut in the video? split it there, or "
                        "lower --flow-target")
    pose_source = list(prepared.pose_source)
    if unregistered:
        for i in unregistered:
            pose_source[i] = "not registered (it shares no points with another keyframe)"
        shown = [indices[i] for i in unregistered]
        warnings.append(f"{len(unregistered)} keyframe(s) share no points with any other and are left out of the "
                        f"model: {shown[:8]}{'…' if len(shown) > 8 else ''}")
    if len(weak) > frames / 2:
        raise GeometryError(
            f"the estimate is unusable: {len(weak)} of {frames} keyframes are seen by fewer than "
            f"{MIN_FRAME_OBSERVATIONS} consistent point tracks",
            "the video may lack texture or parallax, or have cuts; try another clip, a lower --flow-target, "
            "or --stride 1")
    if weak:
        shown = [indices[i] for i in weak]
        warnings.append(f"{len(weak)} keyframe(s) are weakly constrained (fewer than {MIN_FRAME_OBSERVATIONS} "
                        f"point tracks): {shown[:8]}{'…' if len(shown) > 8 else ''}")
    requested = options.adjust and not static
    stats["mode"] = "ba" if adjust else ("none (fallback)" if requested else "none")
    focal_refined = adjust and prepared.refine_focal
    if focal_refined and "focal_uncertainty" not in stats:  # (a held focal length has its own)
        stats["focal_uncertainty"] = colmap.focal_uncertainty(rec, refine_extra=prepared.refine_extra)
    verdict = assess(stats, rec, refined, refined_k, inputs.world_from_cam, inputs.size,
                     focal_prior=inputs.intrinsics[0, 0] if prepared.refine_focal else None, indices=indices,
                     weak=weak, static=static, depth=inputs.depth, pieces=pieces)
    stats.update(verdict.measured)
    if adjust:
        if starts.chosen == "global":
            filled = set(stats["global_mapper"].get("filled_from_network", []))
            pose_source = [s if s.startswith("not registered") else
                           ("the network's motion from the nearest keyframe the global mapper placed, then bundle "
                            "adjustment" if i in filled else
                            "global mapper over flow and feature matches, then bundle adjustment")
                           for i, s in enumerate(pose_source)]
        elif starts.chosen.startswith("features"):
            how = ("COLMAP's global mapper over the feature matches" if starts.chosen == "features" else
                   "COLMAP's global mapper over the feature matches, then bundle adjustment with the flow tracks")
            pose_source = [s if s.startswith("not registered") else how for s in pose_source]
        else:
            pose_source = [s if s == "static" or s.startswith("not registered") else
                           f"bundle adjustment (started from: {s})" for s in pose_source]
    typed = {"mode", "start", "points3D", "tracks", "observations_per_frame", "rms_px", "reprojection_error_px_before",
             "reprojection_error_px_after", "camera", "focal_uncertainty", "focal_source"}
    result_stats = ReconstructionStats(
        **{k: stats.get(k) for k in typed}, verdict=verdict, focal_refined=focal_refined,
        details={k: v for k, v in stats.items() if k not in typed})
    model_dir = folder / "model"
    colmap.write_model(rec, model_dir)
    result = Reconstruction(refined, refined_k, model_dir, result_stats, pose_source, warnings, weak, pieces, unroll)
    result.save(folder)
    return result


# -- 2b. a rolling shutter --------------------------------------------------------------------

ROLLING_TRIALS = (("y", 0.25), ("y", -0.25), ("x", 0.25), ("x", -0.25))  # the readout's direction, at a quarter of
# the frame interval (a half overshoots a readout of 0.3 so far that it scores below none)
ROLLING_MAGNITUDES = (0.5, 1.0)  # then the best direction's readout at these shares of the frame interval
ROLLING_MIN_SHIFT_PX = 1.0  # below this `rolling.largest_shift_px`, no readout could move an observation by a pixel
ROLLING_TRIAL_OBSERVATIONS = 10_000  # feature observations at most in each trial's adjustment
ROLLING_TRIAL_ITERATIONS = 10  # and its iterations
ROLLING_TRIAL_Z = 3.0  # the best of seven trials beats the one with no readout beyond this many standard errors
ROLLING_LEAVE_OUT_GAIN = 0.05  # a readout found in COLMAP's answer that raises the held-out share within the inlier
# bound by this much leaves its adjustment with all tracks out (benchmarks/README.md "A rolling shutter")
ROLLING_REFINE_STEP = 0.1  # from a kept pass's cameras, the readout tried again this share of the frame interval
# either side of the one it used


def _start_errors(prepared: PreparedTracks, rec, frames: int) -> tuple[np.ndarray, np.ndarray, object]:
    """A start's cameras (its model `rec`), their `heldout.errors` on the held-out tracks, and its camera."""
    world, camera = colmap.read_model(rec, frames)[0], colmap.read_camera(rec)
    return world, heldout.errors(world, camera, prepared.held_out), camera


def _readout_errors(prepared: PreparedTracks, views: Views, options: ReconstructionOptions, world: np.ndarray, camera,
                    velocity: np.ndarray):
    """A function of (axis, readout): the held-out tracks' errors (inf where the fit is unusable)
    after the feature tracks (bounded) moved by that readout are adjusted in one short pass from
    `world` with `camera` held (`adjustment.quick_fit`), the held-out tracks moved alike."""
    k = np.array(camera.calibration_matrix(), np.float64)
    fit = bounded(prepared.features.tracks, ROLLING_TRIAL_OBSERVATIONS)[0]

    def errors(axis: str, readout: float) -> np.ndarray:
        moved = rolling.unrolled(fit, velocity, k, views.size, readout, axis)
        cameras, usable = quick_fit(world, camera, views.names, moved, options, ROLLING_TRIAL_ITERATIONS)
        error = heldout.errors(cameras, camera, rolling.unrolled(prepared.held_out, velocity, k, views.size, readout,
                                                                 axis))
        return error if usable else np.full(len(error), np.inf)

    return errors


def _share(error: np.ndarray) -> float:
    return float((error <= heldout.INLIER_PX).mean())


def _parabola_peak(readouts: list[float], shares: list[float]) -> float | None:
    """The peak of the parabola through three (readout, share), kept between the outer two; None
    where it opens upward (no peak): near the peak three shares differ by their noise, the
    parabola through them is steadier than the best of them."""
    a, b, _ = np.polyfit(readouts, shares, 2)
    return float(np.clip(-b / (2 * a), readouts[0], readouts[-1])) if a < 0 else None


def readout_trials(prepared: PreparedTracks, views: Views, options: ReconstructionOptions, world: np.ndarray, camera,
                   velocity: np.ndarray, advance) -> tuple[tuple[str, float], float, list[dict]]:
    """The readout the held-out tracks favour: for no readout, each of ROLLING_TRIALS, the best
    direction at ROLLING_MAGNITUDES and at the peak of the parabola through its three shares, the
    feature tracks (bounded) moved by it and adjusted in one short pass from `world` with
    `camera` held (`adjustment.quick_fit`), and the held-out tracks moved alike scored against
    them; where no direction beats none, no magnitude is tried. The readout is the parabola's
    peak where it has one between them, else the best trial. Returns the best (axis, readout),
    how many standard errors its share lies above the trial with none (`heldout.paired_z`), and
    every trial's record."""
    scored = _readout_errors(prepared, views, options, world, camera, velocity)
    errors: dict[tuple[str, float], np.ndarray] = {}
    share: dict[tuple[str, float], float] = {}

    def trial(axis: str, readout: float) -> None:
        errors[(axis, readout)] = scored(axis, readout)
        share[(axis, readout)] = _share(errors[(axis, readout)])
        advance()

    none = ("y", 0.0)
    for key in (none, *ROLLING_TRIALS):
        trial(*key)
    axis, readout = best = max(ROLLING_TRIALS, key=share.get)
    if share[best] <= share[none]:  # every direction worse than none: no magnitude can mend it
        advance(len(ROLLING_MAGNITUDES) + 1)
    else:
        sign = float(np.sign(readout))
        for magnitude in ROLLING_MAGNITUDES:
            trial(axis, magnitude * sign)
        tried = sorted(abs(r) for a, r in errors if a == axis and r * sign > 0)
        peak = _parabola_peak(tried, [share[(axis, m * sign)] for m in tried])
        if peak is not None:
            peak = round(peak, 2)
            if (axis, peak * sign) not in errors:
                trial(axis, peak * sign)
            else:
                advance()
            best = (axis, peak * sign)
        else:
            advance()
            best = max((key for key in errors if key[1] != 0), key=share.get)
    z = heldout.paired_z(errors[best], errors[none], prepared.held_out)
    return best, z, [{"axis": a, "readout": r, "within_px_share": share[(a, r)]} for a, r in errors]


def refine_readout(prepared: PreparedTracks, views: Views, options: ReconstructionOptions, world: np.ndarray, camera,
                   velocity: np.ndarray, axis: str, readout: float, advance) -> tuple[float, list[dict]]:
    """The readout again from the cameras of a pass that undid `readout` (`world`, `velocity`
    from them): scored as in `readout_trials` at it and ROLLING_REFINE_STEP either side, the peak
    of the parabola through the three where it has one between them, else the best of them; at
    most a whole frame interval, at least half a step (the direction found stays). The first
    model's cameras, bent by the shutter, favour a readout short of the truth, and the three
    magnitudes the first trials span are a coarse parabola; from a pass's cameras the shares peak
    at it (benchmarks/README.md "A rolling shutter"). Returns the readout and the trials' records."""
    scored = _readout_errors(prepared, views, options, world, camera, velocity)
    sign, middle = float(np.sign(readout)), abs(readout)
    tried = [round(middle + step, 2) for step in (-ROLLING_REFINE_STEP, 0.0, ROLLING_REFINE_STEP)]
    shares = []
    for magnitude in tried:
        shares.append(_share(scored(axis, magnitude * sign)))
        advance()
    found = _parabola_peak(tried, shares)
    if found is None:
        found = tried[int(np.argmax(shares))]
    found = round(float(np.clip(found, ROLLING_REFINE_STEP / 2, 1.0)), 2)  # rows still read the way found
    return found * sign, [{"axis": axis, "readout": m * sign, "within_px_share": s} for m, s in zip(tried, shares)]


@dataclass
class ShutterLook:
    """The readout trials from one start's cameras (`look_for_shutter`): the phase's record so far,
    the cameras (`world`, `camera`), their held-out `error`s and angular `velocity`; `found`, the
    (axis, readout) beyond ROLLING_TRIAL_Z, None where there is nothing to undo, and its `gain`."""

    start: str
    record: dict
    world: np.ndarray | None = None
    camera: object = None
    error: np.ndarray | None = None
    velocity: np.ndarray | None = None
    found: tuple[str, float] | None = None
    gain: float = 0.0  # the best readout's held-out share within the inlier bound above none's
    seconds: float = 0.0  # the look's


def look_for_shutter(prepared: PreparedTracks, inputs: ReconstructionInputs, options: ReconstructionOptions,
                     start: str, rec, reporter) -> ShutterLook:
    """The readout trials (`readout_trials`) from the cameras of the start `start` (its model
    `rec`), where a readout could move an observation by ROLLING_MIN_SHIFT_PX."""
    frames, began = len(inputs.names), time.perf_counter()
    look = ShutterLook(start, {"checked": False})
    if (options.rolling_shutter == "off" or inputs.static or frames < 3 or prepared.features is None
            or not len(prepared.held_out.point) or not prepared.features.tracks.count):
        return look
    look.world, look.error, look.camera = _start_errors(prepared, rec, frames)
    look.velocity = rolling.angular_velocities(look.world, inputs.indices)
    k = np.array(look.camera.calibration_matrix(), np.float64)
    look.record["shift_px"] = shift = rolling.largest_shift_px(look.velocity, k)
    if shift < ROLLING_MIN_SHIFT_PX:
        look.seconds = time.perf_counter() - began
        return look
    views = Views(inputs.names, inputs.images, inputs.depth, inputs.size)
    with reporter.stage("rolling shutter", total=len(ROLLING_TRIALS) + len(ROLLING_MAGNITUDES) + 2) as advance:
        (axis, readout), z, trials = readout_trials(prepared, views, options, look.world, look.camera, look.velocity,
                                                    advance)
    share = {(t["axis"], t["readout"]): t["within_px_share"] for t in trials}
    look.gain = share[(axis, readout)] - share[("y", 0.0)]
    look.record.update(checked=True, trials_from=start, trials=trials, best={"axis": axis, "readout": readout},
                       trial_z=z, trial_gain=look.gain, passes=[])
    if z > ROLLING_TRIAL_Z:
        look.found = (axis, readout)
    look.seconds = time.perf_counter() - began
    return look


def undo_rolling_shutter(prepared: PreparedTracks, starts: Starts, inputs: ReconstructionInputs,
                         options: ReconstructionOptions, folder: Path, reporter, look: ShutterLook | None = None):
    """Phase 2b: where the camera turns fast enough for a readout to matter, the readout the
    held-out tracks favour (`look_for_shutter` from the chosen start's cameras, or `look`, made in
    phase 2 from COLMAP's answer: where it finds none, or that answer is chosen); beyond their
    noise, the chosen start again (alone) from the observations with it undone (`rolling_passes`
    times, each from the last kept one's angular velocities and with the readout tried again from
    its cameras: `refine_readout`), kept only where its held-out share beats the one before
    beyond SIGNIFICANT_Z standard errors.
    Returns the (prepared, starts, inputs) to describe and the phase's record."""
    frames = len(inputs.names)
    if not starts.adjusted:
        return prepared, starts, inputs, {"checked": False}
    if look is None or (look.found is not None and look.start != starts.chosen):  # its no stands for every start
        look = look_for_shutter(prepared, inputs, options, starts.chosen, starts.results[starts.chosen][0], reporter)
    record = look.record
    if look.found is None:
        return prepared, starts, inputs, record
    (axis, readout), error, velocity = look.found, look.error, look.velocity
    k = np.array(look.camera.calibration_matrix(), np.float64)
    views = Views(inputs.names, inputs.images, inputs.depth, inputs.size)
    best, used, kept_cameras = (prepared, starts, inputs), None, None
    scratch = folder / "unrolled"  # the passes' mapper space and candidates, the kept pass's moved up
    scratch.mkdir(exist_ok=True)
    for _ in range(options.rolling_passes):
        if kept_cameras is not None:  # the readout again from the kept pass's cameras, which the shutter bent less
            with reporter.stage("rolling shutter (readout again)", total=3) as advance:
                readout, retrials = refine_readout(prepared, views, options, *kept_cameras, velocity, axis, readout,
                                                   advance)
            record["passes"][-1]["readout_again"] = {"readout": readout, "trials": retrials}
        moved = rolling.unrolled_inputs(inputs, velocity, k, readout, axis)
        again = prepare_tracks(moved, options)
        retried = run_starts(again, moved, options, scratch, reporter, only=starts.chosen)
        if not retried.adjusted:
            break
        world_again, error_again, camera_again = _start_errors(again, retried.results[retried.chosen][0], frames)
        gain = heldout.paired_z(error_again, error, prepared.held_out)
        kept = bool(gain > heldout.SIGNIFICANT_Z)
        record["passes"].append({"z_against_before": gain, "kept": kept, "start": retried.chosen,
                                 "within_px_share": float((error_again <= heldout.INLIER_PX).mean())})
        if not kept:
            break
        (scratch / "candidates.npz").replace(folder / "candidates.npz")
        best, error = (again, retried, moved), error_again
        used = {"velocity": velocity, "intrinsics": k, "size": list(inputs.size), "readout": readout, "axis": axis}
        velocity = rolling.angular_velocities(world_again, inputs.indices)
        k = np.array(camera_again.calibration_matrix(), np.float64)
        kept_cameras = (world_again, camera_again)
    shutil.rmtree(scratch, ignore_errors=True)
    if best[1] is not starts:
        readout = used["readout"]  # the kept pass's (a later one tried again and not kept may differ)
        record["undone"] = {"axis": axis, "readout": readout}
        lines = "rows" if axis == "y" else "columns"
        first, last = ("top", "bottom") if axis == "y" else ("left", "right")
        if readout < 0:
            first, last = last, first
        best[1].warnings.append(f"a rolling shutter was undone: the {lines} read {first} to {last} over "
                                f"{100 * abs(readout):.0f} % of the frame interval while the camera turned (the poses "
                                "are those of each frame's middle line)")
    return (*best, {**record, "_unroll": used})


def reconstruct(inputs: ReconstructionInputs, options: ReconstructionOptions, folder: Path, reporter) -> Reconstruction:
    """The stage: the phases of the module docstring; the model is written to folder/model."""
    prepared = prepare_tracks(inputs, options)
    looks: list[ShutterLook] = []  # the trials from COLMAP's answer, where phase 2 asked for them

    def rolled(start: str, rec) -> bool:
        looks.append(look_for_shutter(prepared, inputs, options, start, rec, reporter))
        return looks[-1].found is not None and looks[-1].gain >= ROLLING_LEAVE_OUT_GAIN

    first = run_starts(prepared, inputs, options, folder, reporter, rolled=rolled)
    began = time.perf_counter()
    prepared, starts, inputs, record = undo_rolling_shutter(prepared, first, inputs, options, folder, reporter,
                                                            looks[0] if looks else None)
    unroll = record.pop("_unroll", None)
    if "all_tracks_left_out" in first.stats:  # a kept pass's figures replace the first's, not this
        starts.stats["all_tracks_left_out"] = first.stats["all_tracks_left_out"]
    starts.stats["rolling_shutter"] = {**record, "seconds": round(time.perf_counter() - began + sum(look.seconds for look in looks), 2)}
    return describe(prepared, starts, inputs, options, folder, unroll)
