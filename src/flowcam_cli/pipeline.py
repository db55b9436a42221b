"""The stages of each command as plain functions over typed records.

Nothing here prints or exits: progress and warnings go through a `Reporter` (the CLI gives one
that draws tqdm bars on stderr), failures raise `FlowcamError`s.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import video
from .errors import InputError
from .flow import PairFlow, make_flow_estimator, pair_flows
from .keyframes import DEFAULT_TARGET_FRACTION, THUMBNAIL_LONG_SIDE, KeyframeChoice, select_keyframes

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
