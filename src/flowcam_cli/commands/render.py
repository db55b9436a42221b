"""`flowcam render DIR`: novel views of a `poses` result along a camera path.

    the result's keyframes, cameras and depth (or the network) → a path → views → render.mp4,
    depth.mp4, frames/, depth/, cameras.tum, render.json
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .. import video
from ..depth import depth_names
from ..errors import ConfigError, InputError
from ..flow import FlowSet
from ..keyframes import KeyframeSet
from ..progress import Reporter
from ..runtime import model_path
from ..summary import Summary, read_result
from ..workspace import OutputFolder, adopt, write_json_atomic
from .poses import FINETUNE_CHECKPOINT

RENDER = "render"  # the kind of result `render` writes
RENDERERS = ("nerf", "points")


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


def scene_cameras(folder: Path, summary: Summary):
    """The keyframe cameras of a result in scene units, in keyframe order, the keyframes
    (positions) of its main model, sparse/0, and the reconstruction."""
    from ..reconstruction import Reconstruction

    recon = Reconstruction.load(folder / "work" / "reconstruction")
    world = recon.world_from_cam.copy()
    world[:, :3, 3] *= summary.scene_scale
    return world, recon.main_piece(), recon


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
                            "space nobody filmed (grey fog)")
    if command.trajectory in render.TRAJECTORIES:
        path = render.camera_path(command.trajectory, world, frames=command.frames, degrees=degrees or 360.0,
                                  radius_scale=command.radius_scale, elevation_deg=command.elevation)
    else:
        poses = read_tum(command.trajectory)
        path = np.stack([poses[k] for k in sorted(poses)]) if poses else np.zeros((0, 4, 4))
    if len(path) == 0:
        raise ConfigError("the camera path is empty", "check --frames or the TUM file")
    return path, degrees if command.trajectory == "orbit" else None, warnings


def _check(command: RenderCommand) -> str:
    """The command's options checked; returns the trajectory's name."""
    from .. import render

    if command.renderer not in RENDERERS:
        raise ConfigError(f"--renderer {command.renderer!r}: choose 'nerf' or 'points'")
    if command.degrees is not None and not math.isfinite(command.degrees):
        raise ConfigError(f"--degrees {command.degrees}: not a finite number")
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
    summary = read_result(folder)
    name = _check(command)
    out = Path(command.out) if command.out else folder / "render" / (
        name if command.renderer == "nerf" else f"{name}_{command.renderer}")
    world_all, piece, recon = scene_cameras(folder, summary)
    world = world_all[piece]  # the path follows sparse/0's cameras (the only ones in one frame)
    path, degrees, warnings = camera_path(command, world)
    if out.resolve().is_relative_to(folder.resolve()):
        adopt(folder, out.resolve().relative_to(folder.resolve()).parts[0])
    target = OutputFolder(out, RENDER, overwrite=command.overwrite, resumable=False).open()
    for message in target.notices + warnings:
        reporter.warn(message)
    with target:
        keyframes = KeyframeSet.load(folder / "work" / "keyframes")
        size = keyframes.working_size
        render_size = video.working_size(size[0], size[1], command.resolution)
        render_k = video.scale_intrinsics(recon.intrinsics, size, render_size)
        contexts: list[int] = []
        tick = time.perf_counter()
        if command.renderer == "points":
            files = [folder / "depth" / depth_names(summary.images[k])[0] for k in piece]
            missing = [p.name for p in files if not p.is_file()]
            if missing:
                raise InputError(f"{folder}/depth lacks {missing[0]} (and {len(missing) - 1} more)",
                                 "the point renderer needs the depth maps 'flowcam poses' writes")
            frames_rgb, frames_depth = render.render_points(
                (keyframes.images[k] for k in piece), (np.load(p) for p in files), world, recon.intrinsics, path,
                render_k, render_size, reporter, stride=render.point_stride(len(files), size))
        else:
            from ..model import load_checkpoint, resolve_device
            from ..network import NetworkClips

            device = resolve_device(command.device)
            finetuned = folder / FINETUNE_CHECKPOINT
            checkpoint = load_checkpoint(finetuned if summary.finetune and finetuned.is_file()
                                         else model_path(summary.settings.get("model")), device=device)
            clips = NetworkClips(keyframes.images, FlowSet.load(folder / "work" / "flow"), checkpoint, device)
            contexts = context_positions(command.context, keyframes.indices, piece)
            frames_rgb, frames_depth = render.render_radiance_field(
                checkpoint.model, clips, contexts, world_all, recon.intrinsics, path, render_k, render_size,
                summary.network_to_scene or 1.0, reporter)
        seconds = time.perf_counter() - tick
        with target.guard("render"):
            written = _write_views(target.partial, frames_rgb, frames_depth, command.fps)
            (target.partial / "cameras.tum").write_text(export.tum_lines(list(range(len(path))), path,
                                                                         "time = rendered frame number"))
        record = {
            "command": "render",
            "scene": str(folder.resolve()),
            "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(command).items()},
            "renderer": command.renderer,
            "degrees": degrees,
            "context_keyframes": [keyframes.indices[c] for c in contexts],
            "frames": written,
            "size": list(render_size),
            "seconds_per_frame": round(seconds / max(written, 1), 4),
            "seconds_total": round(time.perf_counter() - started, 3),
            "warnings": warnings,
            "files": {"video": "render.mp4", "depth_video": "depth.mp4", "frames": "frames/", "depth": "depth/",
                      "cameras": "cameras.tum"},
        }
        write_json_atomic(target.partial / "render.json", record)
        target.commit()
    record["out"] = str(out)
    return record


def _write_views(root: Path, frames_rgb: list, frames_depth: list, fps: float) -> int:
    """frames/*.png, depth/*.npy, render.mp4 and depth.mp4 (colours from the 2nd to the 98th
    percentile of all views' depth); returns the frames written to the video."""
    (root / "frames").mkdir()
    (root / "depth").mkdir()
    valid = [d[d > 0] for d in frames_depth if (d > 0).any()]
    near, far = (np.percentile(np.concatenate(valid), 2), np.percentile(np.concatenate(valid), 98)) if valid \
        else (None, None)
    previews = [video.colorize_depth(d, near, far) for d in frames_depth]
    for i, (rgb, z) in enumerate(zip(frames_rgb, frames_depth)):
        video.write_image(root / "frames" / f"{i:06d}.png", rgb)
        np.save(root / "depth" / f"{i:06d}.npy", z.astype(np.float32))
    written = video.write_video(root / "render.mp4", frames_rgb, fps)
    video.write_video(root / "depth.mp4", previews, fps)
    return written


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
