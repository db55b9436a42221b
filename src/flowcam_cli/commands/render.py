"""`flowcam render DIR`: novel views of a `poses` result along a camera path.

    the result's keyframes, cameras and depth (or the network) → a path, pulled toward the
    filmed cameras until every view was filmed → views, written as they come → render.mp4,
    depth.mp4, frames/, depth/, cameras.tum, render.json
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .. import video
from ..depth import depth_names, read_confidence
from ..errors import ConfigError, InputError
from ..flow import FlowSet
from ..keyframes import KeyframeSet
from ..progress import Reporter
from ..runtime import model_path
from ..summary import Summary, read_result
from ..workspace import OutputFolder, adopt, write_json_atomic
from .poses import FINETUNE_CHECKPOINT

RENDER = "render"  # the kind of result `render` writes
RENDERERS = ("ibr", "nerf", "points")
UNSEEN_LIMIT = 0.05  # the share of a view that may show space nobody filmed before the video says so
NERF_LONG_SIDE = 128  # the radiance field's default size (the shipped model's training size)
FIT_STEPS = (1.0, 0.75, 0.5, 0.35, 0.25, 0.15, 0.1, 0.05, 0.0)  # how much of a generated path's way from
# the filmed cameras is kept, tried in turn
COVERAGE_LONG_SIDE = 320  # the path's coverage is checked at this size, with about 2 points a pixel,
COVERAGE_MARGIN = 0.6  # against this share of UNSEEN_LIMIT (the cheap look is not the view)


@dataclass
class RenderCommand:
    """Options of `flowcam render`."""

    trajectory: str = "orbit"  # orbit, spiral, interp, input, or a TUM file of world_from_cam
    frames: int = 120
    degrees: float | None = None  # orbit: the arc (None: the arc the cameras cover, or 360)
    radius_scale: float | None = None  # orbit/spiral: scale of the cameras' radius (None: 1)
    elevation: float | None = None  # orbit: degrees above the cameras' horizontal plane
    size: str | None = None  # "WIDTHxHEIGHT" or a long side (None: the working size; 128 px for nerf)
    resolution: int | None = None  # the long side (older spelling of `size`)
    fps: float = 24.0
    context: str | None = None  # comma-separated source frame numbers of the context keyframes
    renderer: str = "ibr"  # "ibr" (nearest keyframes blended), "nerf" (radiance field) or "points"
    out: Path | None = None  # default DIR/render/TRAJECTORY (TRAJECTORY_nerf, TRAJECTORY_points)
    device: str = "auto"
    overwrite: bool = False

    @property
    def fits_path(self) -> bool:
        """A generated orbit or spiral whose shape the user left to us: pulled toward the filmed
        cameras where it would show space nobody filmed."""
        return self.trajectory in ("orbit", "spiral") and self.degrees is None and self.radius_scale is None \
            and self.elevation is None


@dataclass
class Scene:
    """What `render` reads of a `poses` result: cameras in scene units (keyframe order), the
    keyframes of sparse/0 (`piece`, positions), the keyframe images and the working size and K."""

    folder: Path
    summary: Summary
    world: np.ndarray
    piece: list[int]
    keyframes: KeyframeSet
    intrinsics: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.keyframes.working_size)

    def depth_file(self, k: int) -> Path:
        return self.folder / "depth" / depth_names(self.summary.images[k])[0]

    def source(self, k: int):
        """Keyframe k as an `ibr.Source` (image, depth, confidence, camera)."""
        from ..ibr import make_source

        image = self.keyframes.images[k]
        confidence = read_confidence(self.folder / "depth", self.summary.images[k], image.shape[:2])
        return make_source(image, np.load(self.depth_file(k)), confidence, self.world[k], self.intrinsics)

    def source_loader(self, positions: list[int], cached: int = 12):
        """`load(i)` → the `ibr.Source` of keyframe positions[i], the last `cached` kept."""
        return lru_cache(maxsize=cached)(lambda i: self.source(positions[i]))

    def check_depth(self, positions: list[int]) -> None:
        missing = [p.name for p in (self.depth_file(k) for k in positions) if not p.is_file()]
        if missing:
            raise InputError(f"{self.folder}/depth lacks {missing[0]} (and {len(missing) - 1} more)",
                             "the ibr and points renderers need the depth maps 'flowcam poses' writes; "
                             "--renderer nerf does without")


def scene_cameras(folder: Path, summary: Summary):
    """The keyframe cameras of a result in scene units, in keyframe order, the keyframes
    (positions) of its main model, sparse/0, and the reconstruction."""
    from ..reconstruction import Reconstruction

    recon = Reconstruction.load(folder / "work" / "reconstruction")
    world = recon.world_from_cam.copy()
    world[:, :3, 3] *= summary.scene_scale
    return world, recon.main_piece(), recon


def load_scene(folder: Path) -> Scene:
    folder = Path(folder)
    summary = read_result(folder)
    world, piece, recon = scene_cameras(folder, summary)
    return Scene(folder, summary, world, piece, KeyframeSet.load(folder / "work" / "keyframes"), recon.intrinsics)


def camera_path(command: RenderCommand, world: np.ndarray) -> tuple[np.ndarray, float | None, list[str]]:
    """The path the command asks for around the cameras `world` (sparse/0's), the orbit's arc
    and what the user should know about it."""
    from .. import render
    from ..evaluation import read_tum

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
                            "space nobody filmed (marked on screen)")
    if command.trajectory in render.TRAJECTORIES:
        path = render.camera_path(command.trajectory, world, frames=command.frames, degrees=degrees or 360.0,
                                  radius_scale=command.radius_scale or 1.0, elevation_deg=command.elevation)
    else:
        poses = read_tum(command.trajectory)
        path = np.stack([poses[k] for k in sorted(poses)]) if poses else np.zeros((0, 4, 4))
    if len(path) == 0:
        raise ConfigError("the camera path is empty", "check --frames or the TUM file")
    return path, degrees if command.trajectory == "orbit" else None, warnings


def fit_path(path: np.ndarray, scene: Scene, positions: list[int]) -> tuple[np.ndarray, float, float]:
    """The path pulled toward the filmed cameras (the smooth path through them, frame for frame)
    by the largest of `FIT_STEPS` that keeps every view's unfilmed share within UNSEEN_LIMIT
    (times COVERAGE_MARGIN), by a cheap look at every fourth view (`ibr.unseen_share` at
    COVERAGE_LONG_SIDE with about 2 points a pixel, the fills scaled) and a bisection of the
    steps (the unfilmed share grows with the way kept). Returns the path, how much of its way
    from the filmed cameras it keeps (1: all of it) and the worst unfilmed share as asked."""
    from .. import ibr, render

    small = scaled_size(scene.size, str(COVERAGE_LONG_SIDE))
    k = render_intrinsics(scene.intrinsics, scene.size, small)
    stride = max(1, (scene.size[0] * scene.size[1]) // (2 * small[0] * small[1]))
    scale = small[0] / scene.size[0]
    defaults = ibr.ViewOptions()
    options = ibr.ViewOptions(crack_passes=max(1, round(defaults.crack_passes * scale)),
                              hole_fill=max(1, round(defaults.hole_fill * scale)))
    world = scene.world[positions]
    reference = render.interp_path(world, len(path))
    spacing = ibr.source_spacing(world)
    points = lru_cache(maxsize=128)(lambda i: scene.source(positions[i]).points[::stride])
    checked = sorted(set(range(0, len(path), 4)) | {len(path) - 1})

    def blended(amount: float) -> np.ndarray:
        return path if amount == 1.0 else render.blend_paths(reference, path, amount)

    def worst(amount: float) -> float:
        candidate = blended(amount)
        return max(ibr.unseen_share([points(i) for i in ibr.nearest_sources(world, candidate[f], 4, spacing)],
                                    candidate[f], k, small, options) for f in checked)

    limit = UNSEEN_LIMIT * COVERAGE_MARGIN
    asked = worst(FIT_STEPS[0])
    if asked <= limit:
        return path, 1.0, asked
    low, high = 0, len(FIT_STEPS) - 1  # FIT_STEPS[low] fails; FIT_STEPS[high] (0: the filmed path) is taken
    while high - low > 1:
        middle = (low + high) // 2
        if worst(FIT_STEPS[middle]) <= limit:
            high = middle
        else:
            low = middle
    return blended(FIT_STEPS[high]), FIT_STEPS[high], asked


def scaled_size(size: tuple[int, int], text: str) -> tuple[int, int]:
    """The rendered (width, height) for `--size`: "WIDTHxHEIGHT", or a long side keeping the
    aspect ratio (enlarging too; the short side at least 8)."""
    try:
        if "x" in text.lower():
            width, height = (int(v) for v in text.lower().split("x"))
        else:
            long_side = int(text)
            scale = long_side / max(size)
            short = max(8, round(min(size) * scale))
            width, height = (long_side, short) if size[0] >= size[1] else (short, long_side)
    except ValueError:
        raise ConfigError(f"--size {text!r}: give WIDTHxHEIGHT (e.g. 640x480) or a long side (e.g. 640)") from None
    if max(width, height) > 8192 or min(width, height) < 8:
        raise ConfigError(f"--size {text!r}: each side must be 8 to 8192 pixels")
    return width, height


def render_intrinsics(k: np.ndarray, size: tuple[int, int], out: tuple[int, int]) -> np.ndarray:
    """K at the rendered size: the working K scaled by the widths' ratio in both axes (square
    pixels stay square), the principal point moved with the centre where the aspect differs."""
    scale = out[0] / size[0]
    result = np.array(k, np.float64)
    result[:2] *= scale
    result[1, 2] += (out[1] - size[1] * scale) / 2
    return result


def _check(command: RenderCommand) -> str:
    """The command's options checked; returns the trajectory's name."""
    from .. import render

    if command.renderer not in RENDERERS:
        raise ConfigError(f"--renderer {command.renderer!r}: choose one of {', '.join(RENDERERS)}")
    if command.degrees is not None and not math.isfinite(command.degrees):
        raise ConfigError(f"--degrees {command.degrees}: not a finite number")
    if not (math.isfinite(command.fps) and command.fps > 0):
        raise ConfigError(f"--fps {command.fps}: must be a positive number")
    if command.trajectory in render.TRAJECTORIES:
        return command.trajectory
    if not Path(command.trajectory).is_file():
        raise ConfigError(f"unknown trajectory {command.trajectory!r}",
                          f"choose one of {', '.join(render.TRAJECTORIES)} or a TUM file")
    return Path(command.trajectory).stem


def run_render(folder: Path, command: RenderCommand, reporter: Reporter = Reporter()) -> dict:
    """`flowcam render DIR`: frames, an MP4 and a depth MP4 along a camera path. Returns the
    record written to render.json, with the output folder under "out"."""
    from .. import export, render

    started = time.perf_counter()
    folder = Path(folder)
    name = _check(command)
    scene = load_scene(folder)
    out = Path(command.out) if command.out else folder / "render" / (
        name if command.renderer == "ibr" else f"{name}_{command.renderer}")
    world = scene.world[scene.piece]  # the path follows sparse/0's cameras (the only ones in one frame)
    path, degrees, warnings = camera_path(command, world)
    if command.renderer != "nerf":
        scene.check_depth(scene.piece)
    kept = 1.0
    if command.fits_path and len(scene.piece) >= 2 and scene.depth_file(scene.piece[0]).is_file():
        path, kept, asked = fit_path(path, scene, scene.piece)
        if kept < 1.0:
            warnings.append(f"the {command.trajectory} would show views up to {asked * 100:.0f}% unfilmed: it keeps "
                            f"{kept * 100:.0f}% of its way from the filmed cameras (give --degrees, --radius-scale "
                            "or --elevation to render it as asked, the unfilmed share marked on screen)")
    text = command.size or (str(command.resolution) if command.resolution else None)
    if text is None:
        text = str(NERF_LONG_SIDE) if command.renderer == "nerf" else f"{scene.size[0]}x{scene.size[1]}"
    size = scaled_size(scene.size, text)
    render_k = render_intrinsics(scene.intrinsics, scene.size, size)
    if out.resolve().is_relative_to(folder.resolve()):
        adopt(folder, out.resolve().relative_to(folder.resolve()).parts[0])
    target = OutputFolder(out, RENDER, overwrite=command.overwrite, resumable=False).open()
    for message in target.notices + warnings:
        reporter.warn(message)
    contexts: list[int] = []
    with target:
        if command.renderer == "ibr":
            views = render.render_blended(scene.source_loader(scene.piece), world, path, render_k, size)
        elif command.renderer == "points":
            views = render.render_points(
                (scene.keyframes.images[k] for k in scene.piece), (np.load(scene.depth_file(k)) for k in scene.piece),
                world, scene.intrinsics, path, render_k, size,
                stride=render.point_stride(len(scene.piece), scene.size))
        else:
            from ..model import load_checkpoint, resolve_device
            from ..network import NetworkClips

            device = resolve_device(command.device)
            finetuned = folder / FINETUNE_CHECKPOINT
            checkpoint = load_checkpoint(finetuned if scene.summary.finetune and finetuned.is_file()
                                         else model_path(scene.summary.settings.get("model")), device=device)
            clips = NetworkClips(scene.keyframes.images, FlowSet.load(folder / "work" / "flow"), checkpoint, device)
            contexts = context_positions(command.context, scene.keyframes.indices, scene.piece)
            views = render.render_radiance_field(checkpoint.model, clips, contexts, scene.world, scene.intrinsics,
                                                 path, render_k, size, scene.summary.network_to_scene or 1.0)
        with target.guard("render"), reporter.stage(f"render ({command.renderer})", total=len(path)) as advance:
            writer = ViewWriter(target.partial, command.fps, unseen=command.renderer == "ibr")
            writer.write(views, advance)  # one view in memory at a time
            (target.partial / "cameras.tum").write_text(export.tum_lines(list(range(len(path))), path,
                                                                         "time = rendered frame number"))
        record = {
            "command": "render",
            "scene": str(folder.resolve()),
            "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(command).items()},
            "renderer": command.renderer,
            "degrees": degrees,
            "path_kept": kept,
            "context_keyframes": [scene.keyframes.indices[c] for c in contexts],
            "frames": writer.count,
            "size": list(size),
            "seconds_per_frame": round(writer.seconds / max(writer.count, 1), 4),
            "seconds_total": round(time.perf_counter() - started, 3),
            "unseen_share": [round(v, 4) for v in writer.unseen],  # ibr only
            "unseen_limit": UNSEEN_LIMIT,
            "warnings": warnings,
            "files": {"video": "render.mp4", "depth_video": "depth.mp4", "frames": "frames/", "depth": "depth/",
                      "cameras": "cameras.tum"},
        }
        write_json_atomic(target.partial / "render.json", record)
        target.commit()
    record["out"] = str(out)
    return record


class ViewWriter:
    """Views written as they come (one in memory at a time): frames/*.png and depth/*.npy as
    rendered, render.mp4 (with `unseen`, for `ibr.View`s: each view whose unfilmed share is over
    UNSEEN_LIMIT marked on screen), then depth.mp4 (colours from the 2nd to the 98th percentile
    of all views' depth)."""

    def __init__(self, root: Path, fps: float, unseen: bool = True):
        self.root, self.fps, self.measure_unseen = root, fps, unseen
        self.count, self.seconds, self.unseen = 0, 0.0, []
        self._depth_sample: list[np.ndarray] = []

    def _frames(self, views, advance):
        (self.root / "frames").mkdir()
        (self.root / "depth").mkdir()
        views = iter(views)
        while True:
            tick = time.perf_counter()
            view = next(views, None)
            self.seconds += time.perf_counter() - tick
            if view is None:
                return
            rgb, depth = (view.rgb, view.depth) if hasattr(view, "rgb") else view  # an ibr.View or (rgb, depth)
            video.write_image(self.root / "frames" / f"{self.count:06d}.png", rgb)
            np.save(self.root / "depth" / f"{self.count:06d}.npy", depth.astype(np.float32))
            self._depth_sample.append(depth[::4, ::4][depth[::4, ::4] > 0])
            self.count += 1
            advance(1)
            if self.measure_unseen:
                self.unseen.append(view.unseen_share)
                if view.unseen_share > UNSEEN_LIMIT:
                    rgb = mark(rgb, f"not filmed: {view.unseen_share * 100:.0f}% of this view")
            yield rgb

    def write(self, views, advance=lambda n=1: None) -> None:
        video.write_video(self.root / "render.mp4", self._frames(views, advance), self.fps)
        sample = np.concatenate(self._depth_sample) if self._depth_sample else np.zeros(0)
        near, far = (np.percentile(sample, 2), np.percentile(sample, 98)) if sample.size else (None, None)
        video.write_video(self.root / "depth.mp4", (
            video.colorize_depth(np.load(self.root / "depth" / f"{i:06d}.npy"), near, far) for i in range(self.count)),
            self.fps)


def mark(rgb: np.ndarray, text: str) -> np.ndarray:
    """A copy of `rgb` with `text` in its bottom-left corner (white on a dark band)."""
    import cv2

    out = rgb.copy()
    height, width = out.shape[:2]
    scale = max(0.3, width / 1600)
    thickness = max(1, round(scale * 2))
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    top = max(0, height - h - base - 6)
    out[top:, : min(width, w + 8)] //= 3
    cv2.putText(out, text, (4, height - base - 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness,
                cv2.LINE_AA)
    return out


def context_positions(text: str | None, indices: list[int], piece: list[int]) -> list[int]:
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
