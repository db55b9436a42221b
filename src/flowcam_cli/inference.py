"""Stage 3, the network: the intrinsics (given, or estimated), feed-forward poses and depth.

The intrinsics are the user's (`--focal`, `--fov`, `--intrinsics`, brought to the working size),
assumed for a static camera (a 60° lens: it cannot tell), or estimated by the network's focal
sweep on the keyframe pairs with the most motion (`network.estimate_intrinsics`); a sweep that
ends at the edge of its range starts the geometry from a 60° lens instead. What makes an
estimate doubtful is said (`focal_warnings`) and reported after the reconstruction unless the
bundle adjustment determined the focal length (`focal_doubts`). Then the network runs in
windows over all keyframes (`network.infer_windows`), after a test-time adaptation where asked.

The result (`Inference`, in work/inference/) is the feed-forward trajectory, the depth maps at
`network_depth_size`, the intrinsics at the working size, and per keyframe where its pose came
from. This module does not import torch (the options are checked before it loads).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError, InputError
from .keyframes import window_starts
from .video import SourceInfo, scale_intrinsics
from .workspace import read_record

VERSION = 2  # 2: the flow-confidence grids
SWEEP_PAIRS = 6  # the focal sweep runs on this many consecutive keyframe pairs with the most motion
USABLE_SWEEP_PAIRS = 3  # fewer keyframe pairs with usable flow make the focal sweep unreliable
FLAT_SWEEP = 0.05  # a sweep whose best score is within 5 % of the median barely chose
ASSUMED_FOV_DEG = 60.0  # the lens assumed where nothing tells (a static camera, a sweep at its range's end)


@dataclass(frozen=True)
class InferenceOptions:
    """The network and the intrinsics (`flowcam poses --focal/--fov/--intrinsics, --model,
    --window, --overlap, --network-depth-size, --finetune-steps`)."""

    focal: float | None = None  # focal length in pixels of the input video
    fov: float | None = None  # horizontal field of view in degrees
    intrinsics: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy in input pixels
    model: Path | None = None  # checkpoint; None = the shipped default
    window: int = 15  # keyframes per feed-forward window
    overlap: int = 3  # keyframes shared by consecutive windows (>= 2)
    network_depth_size: int = 64  # long side of the network's rendered depth maps (upsampled)
    finetune_steps: int = 0  # test-time adaptation steps before the final estimate

    def check(self) -> None:
        window_starts(self.window * 2, self.window, self.overlap)
        for name in ("focal", "fov"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise ConfigError(f"--{name} {value}: not a finite number")
        if self.intrinsics is not None:
            if len(self.intrinsics) != 4 or not all(math.isfinite(v) for v in self.intrinsics):
                raise ConfigError(f"--intrinsics {self.intrinsics}: four finite numbers fx,fy,cx,cy")
        if self.finetune_steps < 0:
            raise ConfigError("--finetune-steps cannot be negative")
        if self.network_depth_size < 16:
            raise ConfigError(f"--network-depth-size {self.network_depth_size}: at least 16")

    @property
    def intrinsics_given(self) -> bool:
        return any(v is not None for v in (self.focal, self.fov, self.intrinsics))

    def given_intrinsics(self, info: SourceInfo, picture=None) -> np.ndarray | None:
        """The user's intrinsics in pixels of the input, or None when they must be estimated. A
        focal length or field of view alone is centred on the picture (`picture`: x0, y0, x1, y1
        inside bars, or None: the whole frame), and the field of view spans its width."""
        given = [name for name in ("focal", "fov", "intrinsics") if getattr(self, name) is not None]
        if len(given) > 1:
            raise ConfigError(f"give only one of --focal, --fov, --intrinsics (got {', '.join('--' + g for g in given)})")
        x0, y0, x1, y1 = picture or (0, 0, info.width, info.height)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        if self.intrinsics is not None:
            fx, fy, cx, cy = self.intrinsics
        elif self.focal is not None:
            fx = fy = self.focal
        elif self.fov is not None:
            if not 1 < self.fov < 179:
                raise ConfigError(f"--fov {self.fov} is not a horizontal field of view in degrees (1-179)")
            fx = fy = (x1 - x0) / 2 / math.tan(math.radians(self.fov) / 2)
        else:
            return None
        if fx <= 0 or fy <= 0:
            raise ConfigError("focal lengths must be positive pixels")
        if not (0 <= cx <= info.width and 0 <= cy <= info.height):
            raise ConfigError(f"--intrinsics: the principal point ({cx:g}, {cy:g}) lies outside the "
                              f"{info.width}x{info.height} image", "give fx,fy,cx,cy in pixels of the input")
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)


def assumed_intrinsics(size: tuple[int, int]) -> np.ndarray:
    """A lens of ASSUMED_FOV_DEG horizontal field of view, centred, for an image of (width, height)."""
    focal = size[0] / 2 / math.tan(math.radians(ASSUMED_FOV_DEG / 2))
    return np.array([[focal, 0, size[0] / 2], [0, focal, size[1] / 2], [0, 0, 1]])


def most_motion_window(motion_px: list[float], pairs: int) -> tuple[int, int]:
    """The keyframes (start, end) of the `pairs` consecutive pairs with the most mean motion."""
    motion = np.asarray(motion_px, np.float64)
    if len(motion) <= pairs:
        return 0, len(motion) + 1
    sums = np.convolve(motion, np.ones(pairs), mode="valid")
    start = int(np.argmax(sums))
    return start, start + pairs + 1


def focal_warnings(info: dict, flows, start: int, end: int) -> list[str]:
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


def focal_doubts(warnings: list[str], focal_std_pct: float | None, max_std_pct: float) -> list[str]:
    """The focal-length estimate's warnings (`focal_warnings`) that still hold after the
    reconstruction: none where the bundle adjustment refined the focal length and measured it
    to within `max_std_pct` (1 sigma); all of them otherwise (--refine none, too many keyframes
    for the covariance, or a focal length the video hardly determines, which the verdict flags
    too)."""
    return [] if focal_std_pct is not None and focal_std_pct <= max_std_pct else list(warnings)


@dataclass
class Inference:
    """The network's estimate at the working size (the stage's result, in work/inference/)."""

    world_from_cam: np.ndarray  # (frame, 4, 4) float64, feed-forward (chained windows)
    depth: np.ndarray  # (frame, hd, wd) float32 z-depth, 0 = invalid
    intrinsics: np.ndarray  # (3, 3) at the working size
    intrinsics_info: dict
    pose_source: list[str]  # per keyframe: "network", "neighbour motion", "static"
    diagnostics: dict = field(default_factory=dict)  # windows (with their Sim(3) scale), invalid pairs
    # (pair, rows, cols) float16: the confidence MLP's trust in the flow match from keyframe i + 1
    # back to i, on the pose solve's grid over keyframe i + 1 (all ones with the ablation's
    # use_confidence=False)
    flow_confidence: np.ndarray | None = None

    def save(self, folder: Path) -> None:
        np.save(folder / "world_from_cam.npy", self.world_from_cam)
        np.save(folder / "depth.npy", self.depth)
        if self.flow_confidence is not None:
            np.save(folder / "flow_confidence.npy", self.flow_confidence)
        (folder / "inference.json").write_text(json.dumps({
            "version": VERSION, "intrinsics": self.intrinsics.tolist(), "intrinsics_info": self.intrinsics_info,
            "pose_source": self.pose_source, "diagnostics": self.diagnostics}, indent=1))

    @staticmethod
    def load(folder: Path) -> Inference:
        record = read_record(folder / "inference.json", "the network's results", VERSION)
        try:
            world = np.load(folder / "world_from_cam.npy")
            depth = np.load(folder / "depth.npy")
            confidence = np.load(folder / "flow_confidence.npy") if (folder / "flow_confidence.npy").exists() else None
        except (OSError, ValueError) as exc:
            raise InputError(f"the network's results in {folder} are unreadable ({exc})", "rerun 'flowcam poses'") from None
        return Inference(world, depth, np.array(record["intrinsics"]), record["intrinsics_info"],
                         record["pose_source"], record["diagnostics"], confidence)


def sweep_intrinsics(model, clips, flows, reporter) -> tuple[np.ndarray, dict]:
    """The focal sweep on the SWEEP_PAIRS keyframe pairs with the most motion: K at the working
    size and a record of the search with its warnings (see the module docstring)."""
    from . import network

    start, end = most_motion_window(flows.mean_motion_px, SWEEP_PAIRS)
    model_k, info = network.estimate_intrinsics(model, clips.clip(start, end, None), reporter)
    info["sweep_keyframes"] = [start, end]
    k = scale_intrinsics(model_k, clips.size, clips.working_size)
    info["warnings"] = focal_warnings(info, flows, start, end)
    if info["sweep_at_range_end"]:  # the network found no minimum: start the geometry from a common lens
        k = assumed_intrinsics(clips.working_size)
        info["start_fov_deg"] = ASSUMED_FOV_DEG
        info["warnings"].append(
            f"the network's field-of-view sweep ended at the edge of its range ({info['sweep_fov_deg']:.0f}°): "
            "the focal length is estimated from the geometry alone, starting from 60°")
    return k, info


def run_inference(model, clips, flows, options: InferenceOptions, *, given: np.ndarray | None, static: bool,
                  reporter, adapt: Callable | None = None, use_confidence: bool = True) -> Inference:
    """The stage on `clips` (`network.NetworkClips` of the keyframes and their flow): the
    intrinsics — `given` at the working size, assumed for a static camera, or swept — then
    `adapt(model, clips)` → (model, report) where given (test-time adaptation, with the clips'
    intrinsics set), then the windowed feed-forward poses and depth. `use_confidence=False`
    weighs every consistent flow match equally (the paper's ablation)."""
    from . import network

    width, height = clips.working_size
    warnings = []
    sweep = None
    if given is not None:
        intrinsics, info = given, {"method": "given"}
    elif static:
        intrinsics = assumed_intrinsics((width, height))
        info = {"method": "assumed: 60° horizontal field of view (a static camera cannot tell)"}
        warnings.append("static camera: the focal length cannot be estimated; assumed a 60° field of view")
    else:
        intrinsics, info = sweep = sweep_intrinsics(model, clips, flows, reporter)
    adapted = None
    if adapt is not None:
        clips.intrinsics = intrinsics
        model, adapted = adapt(model, clips)
    world, depth, source, diagnostics, confidence = network.infer_windows(
        model, clips, intrinsics, window=options.window, overlap=options.overlap,
        depth_size=options.network_depth_size, reporter=reporter, use_confidence=use_confidence)
    if static:
        world = np.repeat(np.eye(4)[None], clips.frames, 0)
        source = ["static"] * clips.frames
        warnings.append("static camera: all keyframes get the same pose; depth comes from single views")
    rigid = [w for w in diagnostics["windows"] if w["chained"].startswith("rigid")]
    if rigid and not static:
        warnings.append(f"{len(rigid)} window(s) were chained with scale 1 (their shared keyframes did not move): "
                        f"the feed-forward scale may jump at keyframes {[w['start'] for w in rigid][:5]}")
    if diagnostics["invalid_pairs"] and not static:
        warnings.append(f"the pose solve was ill-posed for {len(diagnostics['invalid_pairs'])} keyframe pair(s) "
                        "(too few consistent flow matches); their motion was taken from a neighbour")
    diagnostics["warnings"] = warnings
    diagnostics["finetune"] = adapted
    if sweep is not None:  # reported after the reconstruction, which may settle them (`focal_doubts`)
        diagnostics["focal_warnings"] = list(info["warnings"])
    return Inference(world, depth, intrinsics, info, source, diagnostics, confidence)
