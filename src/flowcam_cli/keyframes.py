"""Keyframe choice: the dynamic frame skip of FlowCam (supplement §2.4), made deterministic.

Frames are chosen so that the mean optical-flow magnitude between consecutive keyframes is close
to a target, given as a fraction of the image diagonal (resolution independent). The motion
from the last keyframe to each following frame is the displacement field accumulated from
consecutive-frame flow on small grayscale thumbnails, so slow and fast stretches of the same
video get different strides, large strides stay measurable, and jitter does not add up.
The last frame is kept when it moved enough (the tail is never silently dropped).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError
from .flow import DISFlow, warp

DEFAULT_TARGET_FRACTION = 0.03  # 3 % of the diagonal: ~10 px at 256×192, ~14 px at 384×288
STATIC_FRACTION = 0.004  # below 0.4 % of the diagonal (~0.8 px at 160 px thumbnails) nothing moved
TAIL_FRACTION = 0.25  # keep the last frame when it moved at least this share of the target
THUMBNAIL_LONG_SIDE = 160
STATIC_KEYFRAMES = 10  # a static video is still reported with this many evenly spaced frames


@dataclass
class KeyframeChoice:
    """Chosen keyframes as positions into the decoded frame list."""

    positions: list[int]
    motion_fraction: list[float]  # mean flow between consecutive keyframes / diagonal
    method: str  # "dynamic", "stride" or "even"
    target_fraction: float | None
    static: bool = False
    peak_motion_fraction: float = 0.0  # largest motion seen from the first frame (static test)
    warnings: list[str] = field(default_factory=list)


class _MotionMeter:
    """Mean displacement between any two frames, from flow accumulated over consecutive frames.

    Flow measured directly between distant frames fails once the displacement outgrows the
    flow's search range (DIS on small thumbnails: ~5 px), so each consecutive pair is measured
    once and the displacement fields are composed: A_{a→j} = A_{a→j-1} + F_{j-1→j}(p + A_{a→j-1}).
    Back-and-forth jitter cancels, as it should. The mean runs over pixels still inside the view."""

    def __init__(self, thumbnails: Sequence[np.ndarray], flow_fn):
        self.thumbnails = thumbnails
        self.flow_fn = flow_fn
        self._steps: dict[int, np.ndarray] = {}
        height, width = thumbnails[0].shape[:2]
        self.grid_x, self.grid_y = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))

    def step(self, j: int) -> np.ndarray:
        if j not in self._steps:
            self._steps[j] = self.flow_fn(self.thumbnails[j - 1], self.thumbnails[j])
        return self._steps[j]

    def advance(self, accumulated: np.ndarray | None, j: int) -> np.ndarray:
        """The displacement from some frame a to frame j, given the one from a to j-1."""
        step = self.step(j)
        if accumulated is None:
            return step.copy()
        return accumulated + warp(step, accumulated)

    def magnitude(self, accumulated: np.ndarray) -> float:
        height, width = accumulated.shape[:2]
        x = self.grid_x + accumulated[..., 0]
        y = self.grid_y + accumulated[..., 1]
        inside = (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
        lengths = np.sqrt((accumulated**2).sum(-1))
        return float(lengths[inside].mean()) if inside.any() else float(lengths.mean())

    def peak_from_first(self, n: int) -> float:
        """The largest displacement of any frame from frame 0 (the static test)."""
        peak, accumulated = 0.0, None
        for j in range(1, n):
            accumulated = self.advance(accumulated, j)
            peak = max(peak, self.magnitude(accumulated))
        return peak

    def between(self, a: int, b: int) -> float:
        accumulated = None
        for j in range(a + 1, b + 1):
            accumulated = self.advance(accumulated, j)
        return 0.0 if accumulated is None else self.magnitude(accumulated)


def _dynamic(meter: _MotionMeter, n: int, target_px: float) -> tuple[list[int], list[float], float]:
    selected, motions = [0], []
    peak = 0.0
    key, j, last_motion, accumulated = 0, 1, 0.0, None
    while j < n:
        accumulated = meter.advance(accumulated, j)
        motion = meter.magnitude(accumulated)
        if key == 0:
            peak = max(peak, motion)
        if motion >= target_px:
            # the frame whose motion is closest to the target, never the keyframe itself
            if j - 1 > key and target_px - last_motion < motion - target_px:
                choice, motion = j - 1, last_motion
            else:
                choice = j
            selected.append(choice)
            motions.append(motion)
            key, j, last_motion, accumulated = choice, choice + 1, 0.0, None
            continue
        last_motion = motion
        j += 1
    if selected[-1] != n - 1 and last_motion >= TAIL_FRACTION * target_px:
        selected.append(n - 1)
        motions.append(last_motion)
    return selected, motions, peak


def select_keyframes(
    thumbnails: Sequence[np.ndarray],
    *,
    target_fraction: float = DEFAULT_TARGET_FRACTION,
    stride: int | None = None,
    max_frames: int | None = None,
    min_keyframes: int = 3,
    flow_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> KeyframeChoice:
    """Choose keyframes from (frame, height, width) uint8 grayscale thumbnails.

    `stride`: every stride-th frame (plus the last) instead of the dynamic choice.
    `max_frames`: at most this many keyframes — the target is raised until they fit, then the
    choice is thinned evenly. `flow_fn(a, b)` gives the flow a → b in pixels (DIS by default).
    """
    n = len(thumbnails)
    if n < 2:
        raise ConfigError("keyframe selection needs at least two frames")
    if max_frames is not None and max_frames < 2:
        raise ConfigError(f"--max-frames {max_frames} is too small", "at least 2 (3 or more for poses)")
    if stride is not None and stride < 1:
        raise ConfigError(f"--stride {stride} must be a positive number of frames")
    if not 0 < target_fraction < 0.5:
        raise ConfigError(f"flow target {target_fraction} must be a fraction of the diagonal in (0, 0.5)")
    meter = _MotionMeter(thumbnails, flow_fn or DISFlow("medium"))
    height, width = thumbnails[0].shape[:2]
    diagonal = math.hypot(width, height)
    warnings: list[str] = []

    if stride is not None:
        positions = list(range(0, n, stride))
        if positions[-1] != n - 1:
            positions.append(n - 1)
        motions = [meter.between(a, b) for a, b in zip(positions[:-1], positions[1:])]
        peak = meter.peak_from_first(n)
        method, target = "stride", None
    else:
        target = target_fraction
        positions, motions, peak = _dynamic(meter, n, target * diagonal)
        for _ in range(6):
            if max_frames is None or len(positions) <= max_frames:
                break
            target *= len(positions) / max_frames
            positions, motions, _ = _dynamic(meter, n, target * diagonal)
        method = "dynamic"

    static = peak < STATIC_FRACTION * diagonal
    if static:
        warnings.append(
            f"the camera does not move: the largest mean flow from the first frame is {peak:.2f} px "
            f"({100 * peak / diagonal:.2f} % of the diagonal)"
        )
        if stride is None:  # the dynamic choice has nothing to go by: evenly spaced frames
            count = min(n, STATIC_KEYFRAMES, max_frames or STATIC_KEYFRAMES)
            positions = np.unique(np.round(np.linspace(0, n - 1, count)).astype(int)).tolist()
            motions = [meter.between(a, b) for a, b in zip(positions[:-1], positions[1:])]
            method = "even"
    if max_frames is not None and len(positions) > max_frames:
        keep = np.unique(np.round(np.linspace(0, len(positions) - 1, max_frames)).astype(int))
        positions = [positions[k] for k in keep]
        motions = [meter.between(a, b) for a, b in zip(positions[:-1], positions[1:])]
        warnings.append(f"thinned to --max-frames {max_frames} keyframes evenly")
    if len(positions) < min_keyframes and not static:
        positions = np.unique(np.round(np.linspace(0, n - 1, min(n, min_keyframes))).astype(int)).tolist()
        motions = [meter.between(a, b) for a, b in zip(positions[:-1], positions[1:])]
        method = "even"
        warnings.append(
            f"little camera motion ({100 * peak / diagonal:.1f} % of the diagonal at most): "
            f"using {len(positions)} evenly spaced frames"
        )
    return KeyframeChoice(
        positions=positions,
        motion_fraction=[m / diagonal for m in motions],
        method=method,
        target_fraction=target,
        static=static,
        peak_motion_fraction=peak / diagonal,
        warnings=warnings,
    )
