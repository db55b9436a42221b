"""summary.json: what a `flowcam poses` (or `finetune`) result says about itself — the contract
between the commands, `flowcam batch`, the CLI's report and the benchmarks.

`Summary` is written and read back through this one class; `SCHEMA_VERSION` says which layout
a file has (a summary without one has the first layout). `read_result` opens a finished result
folder and checks that it is one.
"""

from __future__ import annotations

import json
import math
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

import numpy as np

from .errors import InputError
from .reconstruction import ReconstructionStats
from .verdict import MAX_FOCAL_STD_PCT, Verdict, assess_depth
from .workspace import read_marker, write_json_atomic

SCHEMA_VERSION = 2  # 2: the depth's own verdict, the verdicts' notes
FILE = "summary.json"
SCENE = "scene"  # the kind of result (in the folder's marker) that `poses` and `finetune` write
OPTIONAL = ("images_written", "dense_workspace", "previous")  # keys written only where they have a value


def _version() -> str:
    from . import __version__

    return __version__


@dataclass
class Summary:
    """A result's summary. The fields are summary.json's keys; `refinement` and `verdict` are
    typed (`reconstruction.ReconstructionStats`, `verdict.Verdict`), the rest is JSON as written."""

    command: str  # "poses" or "finetune"
    settings: dict  # the options, by their flag names
    input: dict  # path, kind, size, fps, frames_in_range, frames_unreadable, frames_blank
    keyframes: dict  # indices (source frame numbers), timestamps_s, names, method, ...
    images: list[str]  # the written image names, in keyframe order
    frames_total: int  # keyframes
    frames_registered: int  # keyframes in sparse/0 that are well seen
    models: list[dict]  # sparse/N: its keyframes
    working_size: list[int]
    written_image_size: list[int]
    intrinsics: dict  # how they were found (given, swept, ...)
    intrinsics_given: bool
    intrinsics_working: dict  # fx, fy, cx, cy at the working size
    fov_deg: float
    depth_size: list[int]
    scale: dict  # scene_scale, network_to_scene, depth_png_unit
    windows: list | None  # the network's windows
    refinement: ReconstructionStats
    verdict: Verdict | None  # the poses' verdict
    depth_verdict: Verdict | None  # the depth maps' (None in a summary of schema 1)
    matches: dict | None  # the feature matches' figures (None: not matched)
    pose_source: dict  # image name → where its pose came from
    depth: dict  # the depth stage's figures
    warnings: list[str]
    model: dict  # the checkpoint
    finetune: dict | None  # the test-time adaptation's report (None: none)
    resumed_stages: list[str]
    points_written: dict = field(default_factory=dict)
    intrinsics_written: dict = field(default_factory=dict)  # the written camera
    images_written: dict | None = None  # how the images were written (encoded, copied, ...)
    consumer_layout: dict = field(default_factory=dict)  # colmap/sparse/0, images_N, the depth PNGs' size
    frames: dict | None = None  # --frames all / --every: the frames registered beside the keyframes
    dense_workspace: dict | None = None  # with --dense-depth
    previous: dict | None = None  # finetune: the key figures of the result it replaced
    timings_s: dict = field(default_factory=dict)
    flowcam_version: str = field(default_factory=_version)
    schema_version: int = SCHEMA_VERSION

    # -- what readers ask most ----------------------------------------------------------------
    @property
    def overall(self) -> str:
        """The verdict ("good", "weak", "failed"); for a summary without one, "good" where every
        keyframe was registered."""
        if self.verdict is not None:
            return self.verdict.overall
        return "good" if self.frames_registered == self.frames_total else "weak"

    @property
    def indices(self) -> list[int]:
        """The keyframes' source frame numbers."""
        return self.keyframes["indices"]

    @property
    def scene_scale(self) -> float:
        return float(self.scale["scene_scale"])

    @property
    def network_to_scene(self) -> float:
        return float(self.scale["network_to_scene"])

    # -- the file -------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in OPTIONAL and value is None:
                continue
            out[f.name] = value.to_dict() if hasattr(value, "to_dict") else value
        return out

    @staticmethod
    def from_dict(record: dict) -> Summary:
        record = dict(record)
        version = record.get("schema_version", 1)
        if version > SCHEMA_VERSION:
            raise InputError(f"the summary has schema version {version}, newer than this flowcam's {SCHEMA_VERSION}",
                             "upgrade flowcam-cli")
        record["schema_version"] = version
        record["refinement"] = ReconstructionStats.from_dict(record["refinement"])
        record["verdict"] = Verdict.from_dict(record.get("verdict"))
        record["depth_verdict"] = Verdict.from_dict(record.get("depth_verdict"))
        known = {f.name for f in fields(Summary)}
        unknown = sorted(set(record) - known)
        if unknown:
            raise InputError(f"the summary holds keys this flowcam does not know: {', '.join(unknown[:5])}",
                             "rerun 'flowcam poses'")
        missing = [f.name for f in fields(Summary) if f.name not in record
                   and f.default is MISSING and f.default_factory is MISSING]
        if missing:
            raise InputError(f"the summary lacks {', '.join(missing[:5])}", "rerun 'flowcam poses'")
        return Summary(**record)

    def write(self, folder: Path) -> None:
        """folder/summary.json, written to a temporary file and renamed (never half-written)."""
        write_json_atomic(Path(folder) / FILE, self.to_dict())

    @staticmethod
    def read(folder: Path) -> Summary:
        path = Path(folder) / FILE
        try:
            return Summary.from_dict(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"{path} is unreadable ({exc})", "rerun 'flowcam poses'") from None


def scene_fields(keyframes, settings: dict, inference, reconstruction, maps, matches: dict | None,
                 names: list[str], size_out: tuple[int, int], intrinsics_given: bool, warnings: list[str]) -> dict:
    """The fields every scene summary has, from the stages' results (the commands add theirs)."""
    k = reconstruction.intrinsics
    width = keyframes.working_size[0]
    stats = reconstruction.stats
    info = inference.intrinsics_info
    settled = info.get("warnings") and not focal_doubts(info["warnings"], stats)
    return {
        "flowcam_version": _version(),
        "settings": settings,
        "keyframes": {
            "indices": keyframes.indices,
            "timestamps_s": keyframes.timestamps,
            "names": keyframes.names,
            "method": keyframes.choice["method"],
            "target_fraction": keyframes.choice["target_fraction"],
            "motion_fraction": keyframes.choice["motion_fraction"],
            "sharper_keyframes": keyframes.choice.get("sharper_keyframes", 0),
            # the picture inside letterbox or pillarbox bars, where the motion was measured: x0, y0, x1, y1
            # in source pixels (None: no bars)
            "picture": keyframes.choice.get("picture"),
            # the source pixels the images and camera show, x0, y0, x1, y1: the picture cropped inside
            # its bars (None: the whole frame, or --keep-bars)
            "crop": keyframes.crop,
            "static": keyframes.static,
            "blank_frames": keyframes.blank_frames,
        },
        "images": names,
        "frames_total": len(keyframes),
        "frames_registered": len(set(reconstruction.main_piece()) - set(reconstruction.weak_keyframes)),
        "models": [{"folder": f"sparse/{n}", "keyframes": len(piece), "frames": [keyframes.indices[i] for i in piece]}
                   for n, piece in enumerate(reconstruction.pieces)],
        "working_size": list(keyframes.working_size),
        "written_image_size": list(size_out),
        "intrinsics": {**info, **({"warnings_settled": "the bundle adjustment determined the focal length "
                                                        "(refinement.focal_uncertainty)"} if settled else {})},
        "intrinsics_given": intrinsics_given,
        "intrinsics_working": {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]},
        "fov_deg": math.degrees(2 * math.atan(width / 2 / k[0, 0])),
        "depth_size": list(maps.size or keyframes.working_size),
        "scale": {"unit": "arbitrary (monocular): poses, points3D and depth maps share it",
                  "scene_scale": maps.scene_scale,
                  "network_to_scene": maps.scene_scale * float(np.median(maps.point_scale_per_frame or [1.0])),
                  "depth_png_unit": _png_unit()},
        "windows": inference.diagnostics.get("windows"),
        "refinement": stats,
        "verdict": stats.verdict,
        "depth_verdict": assess_depth(stats.verdict, maps.stats, stats.details.get("network_depth_agreement")),
        "matches": matches,
        "pose_source": dict(zip(names, reconstruction.pose_source)),
        "depth": maps.stats,
        "warnings": keyframes.warnings + warnings,
    }


def _png_unit() -> float:
    from .depth import PNG_UNIT

    return PNG_UNIT


def focal_doubts(warnings: list[str], stats: ReconstructionStats) -> list[str]:
    """The focal sweep's warnings that still hold after the reconstruction (see
    `inference.focal_doubts`: none where the adjustment determined the focal length to
    verdict.MAX_FOCAL_STD_PCT)."""
    from .inference import focal_doubts as doubts

    return doubts(warnings, stats.focal_std_pct if stats.focal_refined else None, MAX_FOCAL_STD_PCT)


def read_result(folder: Path) -> Summary:
    """The summary of a complete folder written by `flowcam poses` (or `finetune`), checked."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder", "give the --out folder of 'flowcam poses'")
    marker = read_marker(folder)
    if marker is None or marker.get("kind") != SCENE:
        old = (folder / FILE).is_file()
        raise InputError(f"{folder} was not written by 'flowcam poses'"
                         + (" (or by an older flowcam that left no .flowcam.json)" if old else " (no .flowcam.json)"),
                         "run 'flowcam poses VIDEO --out DIR' first")
    if marker.get("status") != "complete":
        raise InputError(f"{folder} holds an incomplete result (it was interrupted while being written)",
                         "rerun 'flowcam poses ... --overwrite'")
    summary = Summary.read(folder)
    if not (folder / "work").is_dir():
        raise InputError(f"{folder}/work is missing: finetune and render need the stage results",
                         "rerun 'flowcam poses'")
    return summary
