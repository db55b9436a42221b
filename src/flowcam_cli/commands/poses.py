"""`flowcam poses VIDEO --out DIR`: every stage from decoding to the written folder.

    keyframes → flow → inference → tracks → matches → reconstruction → depth → export

Each stage writes a typed result into the run's work area (DIR/work/ once complete) under a key:
the hash of its options, its VERSION and the keys of the stages it reads. A killed run restarts
with `resume` from the last complete stage and gives the same result; with other options, or on
a complete result, `resume` reuses the stages whose keys they leave unchanged. torch is imported
only once a stage needs it, so bad input and bad options are reported at once.
"""

from __future__ import annotations

import time
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path

from .. import depth as depth_stage
from .. import export, video
from .. import flow as flow_stage
from .. import inference as inference_stage
from .. import keyframes as keyframes_stage
from ..depth import DepthMaps, DepthOptions
from ..errors import ConfigError, GeometryError, InputError, Interrupted
from ..export import ExportOptions
from ..flow import FlowOptions, FlowSet, run_flow
from ..frames import FrameSet, FramesOptions
from ..inference import Inference, InferenceOptions
from ..keyframes import KeyframeOptions, KeyframeSet, decode_keyframes
from ..matching import MatchingOptions
from ..progress import Reporter
from ..reconstruction import ReconstructionOptions
from ..runtime import configure_threads, load_model, model_identity, threads
from ..summary import FILE, SCENE, Summary, focal_doubts, scene_fields
from ..workspace import OutputFolder, Stages, file_identity, flag_values, settings_hash, stage_key

FINETUNE_CHECKPOINT = "finetune/checkpoint.pt"  # where adapted weights are kept in a result


# -- options ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PosesOptions:
    """The options of `flowcam poses`: one options object per stage, and how the run goes.

    Every stage option's name is its flag's (`--flow-preset` is `flow.flow_preset`), and names
    are unique across the stages, so that `from_flags` and `settings` map between the two."""

    keyframes: KeyframeOptions = field(default_factory=KeyframeOptions)
    flow: FlowOptions = field(default_factory=FlowOptions)
    inference: InferenceOptions = field(default_factory=InferenceOptions)
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    reconstruction: ReconstructionOptions = field(default_factory=ReconstructionOptions)
    depth: DepthOptions = field(default_factory=DepthOptions)
    export: ExportOptions = field(default_factory=ExportOptions)
    frames: FramesOptions = field(default_factory=FramesOptions)
    # how the run goes, not what it computes (not in the result's key)
    device: str = "auto"
    threads: int | None = None  # CPU threads (flow, torch, Ceres); None = the cores this process may use
    overwrite: bool = False  # replace an existing output folder written by flowcam
    resume: bool = False  # continue an interrupted run in the output folder

    @staticmethod
    def from_flags(strict: bool = True, **values) -> PosesOptions:
        """The options from flag names (`resolution=128, refine="none"`); with `strict=False`,
        names no stage has are ignored (the settings of an older result)."""
        stages: dict[str, dict] = {name: {} for name in STAGE_OPTIONS}
        run = {}
        for name, value in values.items():
            if name in FLAG_STAGE:
                stages[FLAG_STAGE[name]][name] = value
            elif name in RUN_FLAGS:
                run[name] = value
            elif strict:
                raise TypeError(f"no poses option is called {name!r}")
        return PosesOptions(**{stage: cls(**stages[stage]) for stage, cls in STAGE_OPTIONS.items()}, **run)

    def with_flags(self, **values) -> PosesOptions:
        """These options with some flags changed."""
        changed = {stage: replace(getattr(self, stage), **{k: v for k, v in values.items() if FLAG_STAGE.get(k) == stage})
                   for stage in STAGE_OPTIONS}
        return replace(self, **changed, **{k: v for k, v in values.items() if k in RUN_FLAGS})

    def settings(self) -> dict:
        """Every flag's value (and tuning constants changed from their defaults), as summary.json
        records them."""
        out = {}
        for stage in STAGE_OPTIONS:
            out.update(flag_values(getattr(self, stage)))
        out.update({name: getattr(self, name) for name in RUN_FLAGS})
        return out

    def check(self) -> None:
        """Every option checked before anything is decoded or loaded (torch is not imported)."""
        for stage in STAGE_OPTIONS:
            getattr(self, stage).check()
        if self.reconstruction.distortion is not None and not self.inference.intrinsics_given:
            raise ConfigError("--distortion needs the intrinsics too", "give --intrinsics fx,fy,cx,cy (or --focal)")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"--threads {self.threads}: at least 1")

    def result_key(self, video_path: Path) -> str:
        """The hash that says whether a finished result was made from this input with these options."""
        stages = {stage: flag_values(getattr(self, stage)) for stage in STAGE_OPTIONS}
        return settings_hash("poses", _version(), file_identity(video_path), stages,
                             model_identity(self.inference.model), file_identity(self.flow.flow_weights))


STAGE_OPTIONS = {f.name: f.default_factory for f in fields(PosesOptions) if f.default_factory is not MISSING}
RUN_FLAGS = tuple(f.name for f in fields(PosesOptions) if f.name not in STAGE_OPTIONS)
FLAG_STAGE = {f.name: stage for stage, cls in STAGE_OPTIONS.items() for f in fields(cls)}
if len(FLAG_STAGE) != sum(len(fields(cls)) for cls in STAGE_OPTIONS.values()):  # a developer's slip, said at import
    raise TypeError("two stages have an option of the same name: from_flags and settings need them unique")


def _version() -> str:
    from .. import __version__

    return __version__


def disk_estimate(frames: int, working: tuple[int, int], written: tuple[int, int]) -> float:
    """Bytes a result of `frames` keyframes needs: images (and their downscaled copies), flow,
    depth (work and export; its PNGs at the images' size)."""
    return frames * (working[0] * working[1] * 21 + written[0] * written[1] * 5) + 20 * 2**20


# -- the command ------------------------------------------------------------------------------


def run_poses(video_path: Path, out: Path, options: PosesOptions, reporter: Reporter = Reporter()) -> Summary:
    """`flowcam poses`: every stage from decoding to the written folder. Returns the summary."""
    started = time.perf_counter()
    options.check()
    source = video.FrameSource(video_path)
    options.inference.given_intrinsics(source.info)  # bad intrinsics are refused before the heavy work
    configure_threads(options.threads)
    folder = OutputFolder(Path(out), SCENE, settings=options.result_key(video_path), overwrite=options.overwrite,
                          resume=options.resume,
                          inputs=(video_path, options.inference.model, options.flow.flow_weights)).open()
    for notice in folder.notices:
        reporter.warn(notice)
    with folder:
        estimator = options.flow.estimator(options.device)
        stages = Stages(folder)
        keyframes = stages.run(
            "keyframes", stage_key("keyframes", keyframes_stage.VERSION, options.keyframes, file_identity(video_path)),
            lambda path: decode_keyframes(source, options.keyframes, path, reporter), KeyframeSet.load)
        if len(keyframes) < 3 and not keyframes.static:
            raise InputError(
                f"only {len(keyframes)} keyframes could be chosen from {keyframes.frames_in_range} frames; poses "
                "need at least 3", "use a longer clip, or lower --flow-target (or --stride 1) to take more frames")
        original = (source.info.width, source.info.height)
        given = options.inference.given_intrinsics(source.info, keyframes.choice.get("picture"))
        size_out = options.export.written_size(keyframes.working_size, keyframes.shown_size)
        written_frames = len(keyframes) if not options.frames.wanted else \
            max(len(keyframes), -(-keyframes.frames_in_range // options.frames.every))
        folder.check_free_space(disk_estimate(written_frames, keyframes.working_size, size_out),
                                f"{written_frames} {'keyframes' if written_frames == len(keyframes) else 'frames'}")
        flows = stages.run(
            "flow", stage_key("flow", flow_stage.VERSION, options.flow, stages.key("keyframes"),
                              file_identity(options.flow.flow_weights)),
            lambda path: run_flow(keyframes.images, estimator, path, reporter, workers=threads(),
                                  picture=keyframes.working_picture()), FlowSet.load)
        working_given = None if given is None else video.scale_intrinsics(
            keyframes.shown_intrinsics(given), keyframes.shown_size, keyframes.working_size)
        inference = stages.run(
            "inference", stage_key("inference", inference_stage.VERSION, options.inference, stages.key("flow"),
                                   model_identity(options.inference.model), working_given),
            lambda path: _inference(folder, path, keyframes, flows, options, working_given, reporter), Inference.load,
            outside=options.inference.finetune_steps > 0)  # the adapted weights go into the result
        names = export.image_names(keyframes.indices, keyframes.names, keyframes.source["kind"],
                                   options.export.image_names)
        scene = estimate_scene(stages, keyframes, flows, inference, names, options, intrinsics_known=given is not None,
                               reporter=reporter)
        summary = Summary(
            command="poses",
            input={"path": str(Path(video_path).resolve()), "kind": source.info.kind, "size": list(original),
                   "fps": source.info.fps, "frames_in_range": keyframes.frames_in_range,
                   "frames_unreadable": keyframes.frames_unreadable, "frames_blank": len(keyframes.blank_frames)},
            model={"checkpoint": str(options.inference.model) if options.inference.model else "default (shipped)"},
            finetune=inference.diagnostics.get("finetune"), resumed_stages=stages.resumed,
            **scene_fields(keyframes, options.settings(), inference, scene.reconstruction, scene.depth, scene.matches,
                           names, size_out, given is not None, scene.warnings))
        frame_range = video.FrameRange.parse(options.keyframes.start, options.keyframes.end)
        frames, frame_names = None, []
        if options.frames.wanted and keyframes.static:
            reporter.warn("--frames all: the camera does not move; only the keyframes are written")
        elif options.frames.wanted:
            frames, frame_names = register_all_frames(stages, source, frame_range, keyframes, scene, names, options,
                                                      reporter, keyframe_flow=estimator)
            summary.frames = {**frames.stats, "indices": frames.indices, "images": frame_names}
        tick = time.perf_counter()
        wanted = sorted(set(keyframes.indices) | set(frames.indices if frames else []))
        if options.export.image_size == "original":
            images = (keyframes.shown(f.image) for f in source.frames(frame_range, only=set(wanted)))
        elif frames:
            images = (keyframes.to_working(f.image) for f in source.frames(frame_range, only=set(wanted)))
        else:
            images = (keyframes.images[k] for k in range(len(keyframes)))
        files = None
        if keyframes.source["kind"] == "images":
            by_index = dict(zip(keyframes.indices, keyframes.names)) | dict(zip(frames.indices, frames.names) if frames
                                                                            else {})
            files = [Path(keyframes.source["path"]) / by_index[i] for i in wanted]
        with stages.guard("export"):
            folder.clear_export(keep=(Path(FINETUNE_CHECKPOINT).parts[0],))  # a killed export's files
            written = export.export_scene(folder.partial, keyframes, names, scene.reconstruction, scene.depth,
                                          size_out, options.export, reporter, images=images, source_files=files,
                                          frames=frames, frame_names=frame_names)
            for name, value in written.items():
                setattr(summary, name, value)
            stages.time("export", tick)
            summary.timings_s = {**stages.timings, "total": round(time.perf_counter() - started, 3)}
            summary.write(folder.partial)
        stages.prune()
        folder.commit(extra={"summary": FILE})
    return summary


def frame_namer(keyframes: KeyframeSet, names: list[str]):
    """The written name of a registered frame (number, source name), by the rule that named the
    keyframes `names` (`export.image_names`: frame numbers, or an image folder's own names)."""
    kind = keyframes.source["kind"]
    mode = "frame" if names == export.image_names(keyframes.indices, keyframes.names, kind, "frame") else "source"
    return lambda index, source_name: export.image_names([index], [source_name], kind, mode)[0]


def register_all_frames(stages: Stages, source, frame_range, keyframes: KeyframeSet, scene, names: list[str],
                        options: PosesOptions, reporter, keyframe_flow=None) -> tuple[FrameSet, list[str]]:
    """`--frames all`: every frame of `source` in `frame_range` registered against the scene's
    keyframe model (`register`), and the names they are written under. The frames' flow is DIS at
    `frames_flow_preset` (back to the keyframe at `check_flow_preset`), or the keyframes' learned
    flow both ways (`keyframe_flow`, if loaded already)."""
    name_of = frame_namer(keyframes, names)
    if options.flow.flow == "dis":
        estimators = tuple(replace(options.flow, flow_preset=preset).estimator(options.device)
                           for preset in (options.frames.frames_flow_preset, options.frames.check_flow_preset))
    else:
        estimators = (keyframe_flow or options.flow.estimator(options.device),) * 2
    frames = register(stages, source, frame_range, keyframes, scene, name_of, estimators, options, reporter)
    return frames, [name_of(i, n) for i, n in zip(frames.indices, frames.names)]


def register(stages: Stages, source, frame_range, keyframes: KeyframeSet, scene, name_of, estimators: tuple,
             options: PosesOptions, reporter) -> FrameSet:
    """The frames stage (`frames.register_frames`), its depth maps into work/frames/maps (the
    export links them into depth/, beside the keyframes')."""
    from .. import frames as frames_stage

    def compute(path: Path) -> FrameSet:
        result = frames_stage.register_frames(
            source, frame_range, keyframes, scene.reconstruction, scene.depth, path / frames_stage.MAPS,
            name_of, estimators, options.frames, reporter, workers=threads())
        result.save(path)
        return result

    return stages.run("frames", stage_key("frames", frames_stage.VERSION, options.frames, stages.key("depth"),
                                          options.export.image_names), compute, FrameSet.load)


def _inference(folder: OutputFolder, path: Path, keyframes: KeyframeSet, flows: FlowSet, options: PosesOptions,
               given, reporter) -> Inference:
    """The network's stage, with the test-time adaptation `--finetune-steps` asks for (its weights
    are kept in the result, for `render`)."""
    from ..inference import run_inference
    from ..memory import release_memory
    from ..network import NetworkClips

    checkpoint, device = load_model(options.inference.model, options.device)
    clips = NetworkClips(keyframes.images, flows, checkpoint, device)

    def adapt(model, clips):
        from ..finetune import FinetuneOptions
        from ..finetune import adapt as adapt_model
        from ..model import save_checkpoint

        model, info = adapt_model(model, clips, options=FinetuneOptions(steps=options.inference.finetune_steps),
                                  reporter=reporter)
        if info["interrupted"]:
            raise Interrupted(info["interrupted_by"] or 2)
        info["base_model"] = None if options.inference.model is None else str(options.inference.model)
        info["checkpoint"] = FINETUNE_CHECKPOINT
        save_checkpoint(folder.partial / FINETUNE_CHECKPOINT, model, step=info["steps"],
                        metadata={"train_config": checkpoint.metadata.get("train_config"),
                                  "base_model": info["base_model"]})
        return model, info

    result = run_inference(checkpoint.model, clips, flows, options.inference, given=given, static=keyframes.static,
                           reporter=reporter, adapt=adapt if options.inference.finetune_steps > 0 else None)
    result.save(path)
    del clips
    release_memory()
    for message in result.diagnostics.get("warnings", []):
        reporter.warn(message)
    return result


# -- from the network's estimate to the scene (shared with `finetune`) ------------------------


@dataclass
class Scene:
    """The estimate the export writes: the reconstruction and the depth maps, in scene units."""

    reconstruction: object  # reconstruction.Reconstruction (reconstruction units)
    depth: DepthMaps  # scene_scale: scene units per reconstruction unit
    warnings: list
    matches: dict | None = None  # the feature-matching stage's statistics


def estimate_scene(stages: Stages, keyframes: KeyframeSet, flows: FlowSet, inference: Inference, names: list[str],
                   options: PosesOptions, *, intrinsics_known: bool, reporter) -> Scene:
    """Tracks and feature matches, the reconstruction, the depth maps (into work/depth/maps; the
    export links them into depth/), with their keys from `stages.key("inference")`."""
    from .. import matching
    from .. import reconstruction as recon
    from .. import tracks as tracks_stage

    tracks = stages.run("tracks", stage_key("tracks", tracks_stage.VERSION, None, stages.key("flow")),
                        lambda path: tracks_stage.run_tracks(flows, path, reporter), tracks_stage.load_tracks)
    known_k = inference.intrinsics if intrinsics_known else None
    features = None
    if not keyframes.static and options.matching.feature_matches:
        features = stages.run(
            "matches", stage_key("matches", matching.VERSION, options.matching, stages.key("flow"),
                                 None if known_k is None else known_k.tolist()),
            lambda path: matching.run_matching(keyframes.images, known_k, path, reporter, options.matching,
                                               workers=threads()),
            matching.FeatureMatches.load)
    broken = [] if keyframes.static else tracks_stage.broken_pairs(flows)
    inputs = recon.ReconstructionInputs.from_stages(inference, keyframes, tracks, broken, features, names,
                                                    intrinsics_known=intrinsics_known)
    reconstruction = stages.run(
        "reconstruction", stage_key("reconstruction", recon.VERSION, options.reconstruction, stages.key("inference"),
                                    stages.key("tracks"), stages.key("matches") if features is not None else "",
                                    names, intrinsics_known),
        lambda path: recon.reconstruct(inputs, options.reconstruction, path, reporter), recon.Reconstruction.load)
    doubts = focal_doubts(inference.diagnostics.get("focal_warnings", []), reconstruction.stats)
    for message in doubts + reconstruction.warnings:
        reporter.warn(message)
    verdict = reconstruction.stats.verdict
    if verdict.overall == "failed":
        raise GeometryError(f"the reconstruction failed: {'; '.join(verdict.reasons('failed'))}",
                            "try --stride 1 or a lower --flow-target (more keyframes), give the intrinsics if you "
                            "know them (--fov, --focal), or check the video for cuts and motion blur")
    for check in verdict.checks:
        reporter.warn(f"weak: {check['reason']}")

    def compute_depth(path: Path) -> DepthMaps:
        maps = depth_stage.run_depth(inference.depth, reconstruction, flows, names, path / depth_stage.MAPS,
                                     options.depth, reporter, workers=threads(), picture=keyframes.working_picture())
        maps.save(path)
        return maps

    maps = stages.run("depth", stage_key("depth", depth_stage.VERSION, options.depth, stages.key("reconstruction")),
                      compute_depth, DepthMaps.load)
    return Scene(reconstruction, maps, doubts + list(inference.diagnostics.get("warnings", [])) + reconstruction.warnings,
                 features.stats if features is not None else None)
