"""`flowcam finetune DIR`: adapt the network to the scene in a `poses` result, then rewrite it.

    the result's keyframes, flow, tracks, matches (kept) → adapt the network → inference →
    reconstruction → depth → (the frames of a `--frames all` result, registered again from the
    input video) → export

The adapted checkpoint is saved to DIR/finetune/checkpoint.pt every `checkpoint_every` steps
(and on Ctrl-C or SIGTERM, after which DIR's results stay as they were: resume with
`resume=True`). The new result replaces DIR's once complete; its summary keeps the previous
one's key figures under "previous".
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path

from .. import video
from ..errors import ConfigError
from ..export import export_scene
from ..flow import FlowSet
from ..keyframes import KeyframeSet
from ..progress import Reporter
from ..runtime import configure_threads, configured_threads, model_path
from ..summary import FILE, SCENE, Summary, read_result, scene_fields
from ..workspace import OutputFolder, Stages, adopt, link_tree, read_marker, settings_hash
from .poses import FINETUNE_CHECKPOINT, PosesOptions, estimate_scene, register_all_frames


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


@dataclass
class FinetuneResult:
    """What `run_finetune` did: the new summary (None where it was interrupted and DIR was left as
    it was) and the adaptation's report (steps, losses, the checkpoint)."""

    summary: Summary | None
    report: dict
    folder: Path

    @property
    def interrupted(self) -> bool:
        return bool(self.report.get("interrupted"))


class _FirstFrames:
    """The sub-clips of a clip source that stay within its first `frames` keyframes."""

    def __init__(self, source, frames: int):
        self.source, self.frames = source, frames

    def sub_clip(self, start: int, end: int):
        return self.source.sub_clip(start, end)


def parse_duration(text: str | None) -> float | None:
    """'90s', '10m', '1h30m', '45' (seconds) → seconds."""
    if text is None:
        return None
    match = re.fullmatch(r"\s*(?:(\d+(?:\.\d+)?)h)?\s*(?:(\d+(?:\.\d+)?)m)?\s*(?:(\d+(?:\.\d+)?)s?)?\s*", text.lower())
    if not match or not any(match.groups()):
        raise ConfigError(f"--time {text!r} is not a duration", "write e.g. 90s, 10m or 1h30m")
    hours, minutes, seconds = (float(g) if g else 0.0 for g in match.groups())
    return hours * 3600 + minutes * 60 + seconds


def input_changed(summary: Summary, options: PosesOptions, keyframes_key: str) -> str | None:
    """Why a result's input video cannot be read again as it was (None: it can): it is gone, or
    it is not the file its keyframes were decoded from (`keyframes_key`, the keyframe stage's
    key, holds the file's size and time)."""
    from .. import keyframes as keyframes_stage
    from ..workspace import file_identity, stage_key

    path = Path((summary.input or {}).get("path") or "")
    if not path.name or not path.exists():
        return f"its input {path} is not there any more"
    if stage_key("keyframes", keyframes_stage.VERSION, options.keyframes, file_identity(path)) != keyframes_key:
        return f"its input {path} has changed since the keyframes were taken from it"
    return None


def result_options(summary: Summary) -> PosesOptions:
    """The options a result was made with (its summary's settings)."""
    settings = dict(summary.settings)
    if "network_depth_size" not in settings:  # a result from before --depth-size sized the written maps
        settings["network_depth_size"], settings["depth_size"] = settings.get("depth_size", 64), 0
    return PosesOptions.from_flags(strict=False, **settings)


def run_finetune(folder: Path, command: FinetuneCommand, reporter: Reporter = Reporter()) -> FinetuneResult:
    """`flowcam finetune DIR` (see the module docstring)."""
    from ..finetune import AdaptState, FinetuneOptions, adapt
    from ..inference import run_inference
    from ..model import load_checkpoint, resolve_device, save_checkpoint
    from ..network import NetworkClips
    from ..reconstruction import Reconstruction

    started = time.perf_counter()
    folder = Path(folder)
    previous = read_result(folder)
    options = result_options(previous)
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
                                                               command.time, command.lr), overwrite=True,
                       resumable=False).open()
    for notice in out.notices:
        reporter.warn(notice)
    with out:
        for stage in ("keyframes", "flow", "tracks", "matches"):  # what fine-tuning does not change
            if (folder / "work" / stage).is_dir():
                link_tree(folder / "work" / stage, out.work / stage)
        stages = Stages(out)
        keyframes = KeyframeSet.load(out.work / "keyframes")
        flows = FlowSet.load(out.work / "flow")
        intrinsics = Reconstruction.load(folder / "work" / "reconstruction").intrinsics
        device = resolve_device(command.device)
        if command.resume:
            checkpoint = load_checkpoint(checkpoint_path, device=device)
            state = AdaptState(checkpoint.step, checkpoint.optimizer_state, checkpoint.metadata.get("losses"),
                               checkpoint.metadata.get("seconds", 0.0))
            base_model = model_path(checkpoint.metadata.get("base_model") or options.inference.model)
            if budget.steps is not None and budget.steps <= state.step:
                raise ConfigError(f"the checkpoint is already at step {state.step}; ask for more --steps to continue")
        else:  # always from the model `poses` used, so runs with different budgets compare
            base_model = model_path((previous.finetune or {}).get("base_model") or options.inference.model)
            checkpoint = load_checkpoint(base_model, device=device)
            state = AdaptState()
        if configured_threads():
            import torch

            torch.set_num_threads(configured_threads())
        clips = NetworkClips(keyframes.images, flows, checkpoint, device)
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
        model, info = adapt(checkpoint.model, source, options=budget, state=state, reporter=reporter, save=save)
        info["held_out_keyframes"] = keyframes.indices[len(keyframes) - command.hold_out:] if command.hold_out else []
        stages.time("finetune", tick)
        info.update(base_model=base_model, checkpoint=FINETUNE_CHECKPOINT)
        if info["interrupted"]:
            out.discard()
            return FinetuneResult(None, info, folder)

        def infer(path: Path):
            result = run_inference(model, clips, flows, options.inference, given=intrinsics, static=keyframes.static,
                                   reporter=reporter)
            result.intrinsics_info = {**previous.intrinsics, "finetune": "kept from the result being fine-tuned"}
            result.save(path)
            return result

        # a key of its own every time: the adapted weights are new, so is everything downstream
        inference = stages.run("inference", settings_hash("finetuned inference", state.step, time.time()), infer,
                               lambda path: None)
        names = previous.images
        scene = estimate_scene(stages, keyframes, flows, inference, names, options,
                               intrinsics_known=previous.intrinsics_given, reporter=reporter)
        fields_now = scene_fields(keyframes, options.settings(), inference, scene.reconstruction, scene.depth,
                                  scene.matches, names, tuple(previous.written_image_size), previous.intrinsics_given,
                                  scene.warnings)
        fields_now["intrinsics"] = previous.intrinsics
        before = previous.to_dict()
        summary = Summary.from_dict({
            **{k: v for k, v in before.items() if k != "previous"},
            **{k: v.to_dict() if hasattr(v, "to_dict") else v for k, v in fields_now.items()},
            "command": "finetune",
            "previous": {key: before.get(key) for key in ("command", "frames_registered", "intrinsics_written",
                                                          "refinement", "finetune", "timings_s", "frames")},
            "finetune": {**info, "losses": state.losses[-200:]},
        })
        frames, frame_names = None, []
        if previous.frames:  # registered again against the new keyframe cameras, from the input video
            gone = input_changed(previous, options, stages.key("keyframes"))
            if gone is None:
                frames, frame_names = register_all_frames(
                    stages, video.FrameSource(Path(previous.input["path"])),
                    video.FrameRange.parse(options.keyframes.start, options.keyframes.end), keyframes, scene, names,
                    options, reporter)
                summary.frames = {**frames.stats, "indices": frames.indices, "images": frame_names}
            else:
                summary.frames = None
                summary.warnings = summary.warnings + [
                    f"the {len(previous.frames.get('indices', []))} frames 'poses --frames all' registered are not in "
                    f"this result: {gone}, so only the keyframes are exported again (run 'flowcam poses' with "
                    "--frames all to register them)"]
                reporter.warn(summary.warnings[-1])
        for images in [folder / "images", *sorted(folder.glob("images_[0-9]*"))]:  # and the downscaled copies
            link_tree(images, out.partial / images.name)
        tick = time.perf_counter()
        with stages.guard("export"):
            written = export_scene(out.partial, keyframes, names, scene.reconstruction, scene.depth,
                                   tuple(previous.written_image_size), options.export, reporter, frames=frames,
                                   frame_names=frame_names)
            for name, value in written.items():
                setattr(summary, name, value)
            stages.time("export", tick)
            summary.timings_s = {**stages.timings, "total": round(time.perf_counter() - started, 3)}
            summary.write(out.partial)
        out.commit(keep=("finetune", "render"), extra={"summary": FILE})
    return FinetuneResult(summary, summary.finetune, folder)
