"""Stage 1, keyframes: decode the input once, choose keyframes by the dynamic frame skip of
FlowCam (supplement §2.4, made deterministic), decode those at the working size.

Frames are chosen so that the mean optical-flow magnitude between consecutive keyframes is close
to a target, given as a fraction of the image diagonal (resolution independent). With
`rotation_compensated` (off: measured, it costs hand-held indoor video its accuracy; see
benchmarks/README.md), the target is for the parallax, the flow a rotation of the camera does not
explain (the rotation fitted to the flow's bearings in closed form, a focal length guessed at
GUESSED_FOCAL long sides): a turning head moves every pixel without parallax to triangulate from.
All the flow then still starts a keyframe at MAX_FLOW_TIMES the target. The motion
from the last keyframe to each following frame is the displacement field accumulated from
consecutive-frame flow on small grayscale thumbnails, so slow and fast stretches of the same
video get different strides, large strides stay measurable, and jitter does not add up.
The last frame is kept when it moved enough (the tail is never silently dropped). With
`sharpness_window` (off: measured, see benchmarks/README.md) the keyframe is the sharpest frame
near the target (the variance of the Laplacian), where it is clearly the sharper: motion blur.

The choice streams: it holds one accumulated field and one thumbnail (with the sharpness window
also the flows of up to SHARPNESS_FRAMES thumbnails), whatever the length of the video.
Thumbnails go to disk (about 19 kB a frame) so that `--max-frames` can re-run the choice with a
raised target without decoding again. Blank frames (a uniform colour: lens cap,
fades, dropped signal) are left out and counted; a mostly blank input is refused. Bars around
the picture (letterbox, pillarbox: edge rows and columns of the thumbnails that never change,
`bars.picture_box`) are found in the same pass; the motion is measured inside the picture, and the
keyframes are decoded cropped to it (`bars.crop_inside`, `KeyframeSet.crop`), so every later stage
and the written images and camera see the picture alone (with `--keep-bars` the images keep the
bars, and the flow and depth stages work inside the picture: `KeyframeSet.working_picture`).

The module is longer than most: the one pass over the input gathers all the choice reads
(thumbnails, blank frames, bars, sharpness), and the choice's rules are read together.

The result (`KeyframeSet`) lives in the work area, `work/keyframes/`: keyframes.json and the
keyframes at working size in images.npy (read in slices, never all at once).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import video
from .arrays import DiskArray, array_path
from .bars import Borders, crop_image, crop_inside, crop_size, source_box
from .errors import ConfigError, InputError
from .flow import DISFlow, warp
from .workspace import added_option, read_record, tuning

VERSION = 1  # of the stage's result; a change invalidates resumed runs
DEFAULT_TARGET_FRACTION = 0.03  # 3 % of the diagonal: ~10 px at 256×192, ~14 px at 384×288
FINER_TARGET_FRACTION = 0.02  # without --flow-target, this finer target first ...
FINER_MAX_SHARE = 0.5  # ... kept where it takes at most this share of the frames (else the default)
STATIC_FRACTION = 0.004  # below 0.4 % of the diagonal (~0.8 px at 160 px thumbnails) nothing moved
GUESSED_FOCAL = 0.8  # the focal length the rotation is fitted with, in long sides (about 64° across)
MAX_FLOW_TIMES = 4.0  # with rotation compensated, all the flow still makes a keyframe at this many targets
PARALLAX_STEP = 4  # the rotation is fitted to every this-many-th thumbnail pixel in each direction
TAIL_FRACTION = 0.25  # keep the last frame when it moved at least this share of the target
THUMBNAIL_LONG_SIDE = 160
SHARPNESS_LONG_SIDE = 320  # each frame's sharpness is measured on its grey image at this long side
# with a sharpness window w > 0 (a tuning constant, off: measured, see benchmarks/README.md), a keyframe is the
# sharpest frame whose motion from the last lies within 1 +- w targets, where it is at least SHARPER_BY times as
# sharp as the frame the target alone picks (motion blur)
SHARPNESS_WINDOW = 0.0
SHARPER_BY = 1.2
SHARPNESS_FRAMES = 64  # the frames it weighs at most: the choice holds their steps (bounded memory)
STATIC_KEYFRAMES = 10  # a static video is still reported with this many evenly spaced frames
BLANK_STD = 2.0  # a thumbnail whose grey levels vary less than this (standard deviation) is blank
PICTURE_WARNING_SHARE = 0.9  # with --keep-bars, a picture under this share of the frame's area: a warning
# where the picture's long side in the thumbnails is under this share of a thumbnail of the crop, the choice
# reads thumbnails of the crop (a second pass), as for a video of the picture alone
REDO_THUMBNAILS = 0.9
MAX_BLANK_SHARE = 0.5  # more blank frames than this share of the range: the input is refused
DEFAULT_PIXELS = 640 * 480  # default working size: about this many pixels, whatever the aspect ratio
MAX_UPSCALE = 2.0  # the default working size enlarges small inputs at most this much


def working_size_for(width: int, height: int, resolution: int | None) -> tuple[int, int]:
    """The working (width, height) of an input: long side `resolution` (never upscaled), or by
    default about DEFAULT_PIXELS pixels whatever the aspect ratio: 640x480 for 4:3, 739x416 for
    16:9, 1007x305 for KITTI (where a 640 px long side would leave 40 % of the pixels and double
    the drift). By default smaller inputs are upscaled, at most MAX_UPSCALE times: DIS flow on
    them tracks better (benchmarks/README.md, "Working resolution")."""
    if resolution is not None:
        return video.working_size(width, height, resolution)
    scale = min(MAX_UPSCALE, math.sqrt(DEFAULT_PIXELS / (width * height)))
    if scale <= 1:
        return video.working_size(width, height, round(max(width, height) * scale))
    return round(width * scale), round(height * scale)


def sharpness(gray: np.ndarray) -> float:
    """The variance of the Laplacian of a grey image: motion blur and defocus lower it."""
    import cv2

    return float(cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F).var())


def is_blank(thumbnail: np.ndarray) -> bool:
    """A frame of one colour (up to noise): nothing to track in it."""
    return float(thumbnail.std()) < BLANK_STD


# -- the choice -------------------------------------------------------------------------------


@dataclass
class KeyframeChoice:
    """Chosen keyframes as positions into the sequence of usable (decodable, not blank) frames."""

    positions: list[int]
    motion_fraction: list[float | None]  # mean flow between consecutive keyframes / diagonal (None: not measured)
    method: str  # "dynamic", "stride" or "even"
    target_fraction: float | None
    static: bool = False
    peak_motion_fraction: float = 0.0  # largest motion seen from the first frame (static test)
    sharper: int = 0  # keyframes taken for their sharpness instead of the frame the target alone picks
    warnings: list[str] = field(default_factory=list)


class _Displacement:
    """Mean displacement from some frame to the current one, from consecutive-frame flow:
    A_{a→j} = A_{a→j-1} + F_{j-1→j}(p + A_{a→j-1}). Flow measured directly between distant
    frames fails once the displacement outgrows the flow's search range (DIS on small
    thumbnails: ~5 px); back-and-forth jitter cancels, as it should."""

    def __init__(self):
        self.field: np.ndarray | None = None
        self._grid = None

    def reset(self) -> None:
        self.field = None

    def advance(self, step: np.ndarray) -> float:
        self.field = step.copy() if self.field is None else self.field + warp(step, self.field)
        return self.magnitude()

    def magnitude(self) -> float:
        """The mean length over pixels still inside the view."""
        if self.field is None:
            return 0.0
        height, width = self.field.shape[:2]
        if self._grid is None or self._grid[0].shape != (height, width):
            self._grid = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
        x = self._grid[0] + self.field[..., 0]
        y = self._grid[1] + self.field[..., 1]
        inside = (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
        lengths = np.sqrt((self.field**2).sum(-1))
        return float(lengths[inside].mean()) if inside.any() else float(lengths.mean())

    def parallax(self, focal: float = GUESSED_FOCAL, step: int = PARALLAX_STEP) -> float:
        """The mean length, over pixels still inside the view, of the displacement a rotation of
        the camera does not explain: the rotation that best maps the bearings of where pixels were
        to where they are now (`rotation_between`; a pinhole about the centre whose focal length
        is `focal` long sides)."""
        if self.field is None:
            return 0.0
        height, width = self.field.shape[:2]
        focal_px = focal * max(width, height)
        y, x = np.mgrid[0:height:step, 0:width:step].astype(np.float64)
        moved = self.field[::step, ::step].astype(np.float64)
        tx, ty = x + moved[..., 0], y + moved[..., 1]
        inside = (tx >= 0) & (tx <= width - 1) & (ty >= 0) & (ty <= height - 1)
        if inside.sum() < 8:
            return self.magnitude()
        centre = np.array([(width - 1) / 2, (height - 1) / 2])
        before = np.stack([x[inside], y[inside]], 1)
        after = np.stack([tx[inside], ty[inside]], 1)
        rays = _bearings(before, centre, focal_px)
        turned = rays @ rotation_between(rays, _bearings(after, centre, focal_px)).T
        explained = focal_px * turned[:, :2] / np.maximum(turned[:, 2:], 1e-6) + centre
        return float(np.linalg.norm(after - explained, axis=1).mean())


def _bearings(xy: np.ndarray, centre: np.ndarray, focal_px: float) -> np.ndarray:
    rays = np.concatenate([(xy - centre) / focal_px, np.ones((len(xy), 1))], 1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation R minimising sum |R a_i - b_i|^2 over unit vectors (n, 3) (Kabsch)."""
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


class DynamicSkip:
    """The dynamic frame skip, one thumbnail at a time (`push`, then `finish`): a new keyframe
    where the accumulated motion from the last one reaches `target_px`, at whichever of that
    frame and the one before lies closer to the target. With `max_px` the motion is the
    parallax (`_Displacement.parallax`), and all the flow reaching `max_px` starts a keyframe too.
    With `sharpness` (one value a frame) and a `window` w > 0, the keyframe is instead the
    sharpest frame whose progress lies within 1 +- w targets, where it is at least `sharper_by`
    times as sharp as that frame (the choice waits until the motion passes 1 + w targets, or
    SHARPNESS_FRAMES / 2 frames)."""

    def __init__(self, target_px: float, flow_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 max_px: float | None = None, sharpness: Sequence[float] | None = None,
                 window: float = SHARPNESS_WINDOW, sharper_by: float = SHARPER_BY):
        self.target = target_px
        self.flow_fn = flow_fn
        self.max = max_px
        self.sharpness = sharpness if window > 0 else None
        self.window, self.sharper_by = window, sharper_by
        # with sharpness: the frames (position, progress, motion, step) from the last one below the window on
        # (at most SHARPNESS_FRAMES), and the frame the target alone picks once the motion reached it
        self._history: list[tuple[int, float, float, np.ndarray]] = []
        self._default: int | None = None
        self.sharper: list[int] = []  # keyframes taken for their sharpness
        self.selected: list[int] = [0]
        self.motions: list[float | None] = []
        self.peak = 0.0  # largest motion from frame 0 while it is the keyframe (the static test)
        self.count = 0
        self._key = 0
        self._last_motion = self._last_progress = 0.0
        self._moved = _Displacement()
        self._previous: np.ndarray | None = None

    def push(self, thumbnail: np.ndarray) -> None:
        j = self.count
        self.count += 1
        if j > 0:
            self._consume(j, self.flow_fn(self._previous, thumbnail))
        self._previous = thumbnail

    def _consume(self, j: int, step: np.ndarray) -> None:
        motion = self._moved.advance(step)
        if self._key == 0:
            self.peak = max(self.peak, motion)
        # how far along to the next keyframe (1: there), by the parallax and by all the flow
        progress = motion / self.target if self.max is None else max(
            self._moved.parallax() / self.target, motion / self.max)
        if self.sharpness is not None:
            if self._default is None and progress < 1 - self.window:
                self._history = [(j, progress, motion, step)]  # (it may still be the target's own pick)
            else:
                self._history = self._history[-(SHARPNESS_FRAMES - 1):] + [(j, progress, motion, step)]
        if progress < 1:
            self._last_motion, self._last_progress = motion, progress
            return
        before = j - 1 > self._key and 1 - self._last_progress < progress - 1  # the frame before lies closer
        if self.sharpness is not None:
            if self._default is None:
                self._default = j - 1 if before else j
            if progress >= 1 + self.window or j - self._default >= SHARPNESS_FRAMES // 2:
                self._decide()
            return
        if before:
            self._select(j - 1, self._last_motion)
            self._consume(j, step)  # frame j again, from the new keyframe
            return
        self._select(j, motion)

    def _decide(self) -> None:
        """The keyframe among the frames near the target (see the class), then the frames after it
        again from there."""
        default = self._default
        near = [p for p, progress, _, _ in self._history if abs(progress - 1) <= self.window or p == default]
        sharpest = max(near, key=lambda p: self.sharpness[p])
        chosen = sharpest if self.sharpness[sharpest] >= self.sharper_by * self.sharpness[default] else default
        if chosen != default:
            self.sharper.append(chosen)
        history = self._history
        self._select(chosen, next(m for p, _, m, _ in history if p == chosen))
        for p, _, _, step in history:
            if p > chosen:
                self._consume(p, step)

    def _select(self, position: int, motion: float) -> None:
        self.selected.append(position)
        self.motions.append(motion)
        self._key = position
        self._last_motion = self._last_progress = 0.0
        self._moved.reset()
        self._history, self._default = [], None

    def finish(self) -> tuple[list[int], list[float | None], float]:
        while self._default is not None:  # the motion reached the target but not the window's end
            self._decide()
        last = self.count - 1
        if last > 0 and self.selected[-1] != last and self._last_progress >= TAIL_FRACTION:
            self.selected.append(last)
            self.motions.append(self._last_motion)
        return self.selected, self.motions, self.peak


class StrideSkip:
    """Every `stride`-th frame and the last one, with the motion between them measured."""

    def __init__(self, stride: int, flow_fn):
        self.stride = stride
        self.flow_fn = flow_fn
        self.selected: list[int] = [0]
        self.motions: list[float | None] = []
        self.peak = 0.0
        self.sharper: list[int] = []  # (none: a fixed stride weighs no sharpness)
        self.count = 0
        self._since_key = _Displacement()
        self._since_first = _Displacement()
        self._previous = None

    def push(self, thumbnail: np.ndarray) -> None:
        j = self.count
        self.count += 1
        if j > 0:
            step = self.flow_fn(self._previous, thumbnail)
            self.peak = max(self.peak, self._since_first.advance(step))
            motion = self._since_key.advance(step)
            if j % self.stride == 0:
                self.selected.append(j)
                self.motions.append(motion)
                self._since_key.reset()
        self._previous = thumbnail

    def finish(self) -> tuple[list[int], list[float | None], float]:
        last = self.count - 1
        if last > 0 and self.selected[-1] != last:
            self.selected.append(last)
            self.motions.append(self._since_key.magnitude())
        return self.selected, self.motions, self.peak


def choose_keyframes(
    thumbnails: Callable[[], Iterable[np.ndarray]],
    count: int,
    diagonal: float,
    *,
    target_fraction: float = DEFAULT_TARGET_FRACTION,
    stride: int | None = None,
    max_frames: int | None = None,
    min_keyframes: int = 3,
    flow_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    rotation_compensated: bool = False,
    max_flow_times: float = MAX_FLOW_TIMES,
    finer_fraction: float | None = None,
    finer_max_share: float = FINER_MAX_SHARE,
    sharpness: Sequence[float] | None = None,
    sharpness_window: float = SHARPNESS_WINDOW,
    sharper_by: float = SHARPER_BY,
) -> KeyframeChoice:
    """Choose keyframes among `count` frames whose thumbnails `thumbnails()` yields in order (it
    may be called again: `max_frames` re-runs the choice with a raised target, at most 6 times,
    then thins it evenly). `diagonal`: of the thumbnails, in pixels. `rotation_compensated`: the
    target is for the parallax, all the flow capped at `max_flow_times` the target.
    `finer_fraction`: a finer target tried first, kept where it takes at most `finer_max_share` of
    the frames (and no more than `max_frames`), else `target_fraction` as usual: denser keyframes
    where the video has frames to spare, where our time (per keyframe) stays well under a
    mapper's that registers every frame. `sharpness` (a value per frame), `sharpness_window` and
    `sharper_by`: the sharpest frame near the target (see `DynamicSkip`)."""
    if count < 2:
        raise ConfigError("keyframe selection needs at least two frames")
    if max_frames is not None and max_frames < 2:
        raise ConfigError(f"--max-frames {max_frames} is too small", "at least 2 (3 or more for poses)")
    if stride is not None and stride < 1:
        raise ConfigError(f"--stride {stride} must be a positive number of frames")
    if not 0 < target_fraction < 0.5:
        raise ConfigError(f"flow target {target_fraction} must be a fraction of the diagonal in (0, 0.5)")
    flow_fn = flow_fn or DISFlow("medium")
    warnings: list[str] = []

    def run(skip):
        for thumbnail in thumbnails():
            skip.push(thumbnail)
        return (*skip.finish(), skip.sharper)

    sharper: list[int] = []
    if stride is not None:
        positions, motions, peak, _ = run(StrideSkip(stride, flow_fn))
        method, target = "stride", None
    else:
        target = target_fraction
        def skip(fraction):
            return DynamicSkip(fraction * diagonal, flow_fn,
                               max_flow_times * fraction * diagonal if rotation_compensated else None,
                               sharpness=sharpness, window=sharpness_window, sharper_by=sharper_by)

        finer = run(skip(finer_fraction)) if finer_fraction is not None and finer_fraction < target else None
        if finer is not None and len(finer[0]) <= min(max(finer_max_share * count, 2), max_frames or count):
            positions, motions, peak, sharper = finer
            target = finer_fraction
        else:
            positions, motions, peak, sharper = run(skip(target))
        for _ in range(6):
            if max_frames is None or len(positions) <= max_frames:
                break
            target = min(0.49, target * len(positions) / max_frames)
            positions, motions, _, sharper = run(skip(target))
        method = "dynamic"

    static = peak < STATIC_FRACTION * diagonal
    if static:
        warnings.append(
            f"the camera does not move: the largest mean flow from the first frame is {peak:.2f} px "
            f"({100 * peak / diagonal:.2f} % of the diagonal)"
        )
        if stride is None:  # the dynamic choice has nothing to go by: evenly spaced frames
            positions = _even(count, min(count, STATIC_KEYFRAMES, max_frames or STATIC_KEYFRAMES))
            motions = [None] * (len(positions) - 1)
            method = "even"
    if max_frames is not None and len(positions) > max_frames:
        keep = np.unique(np.round(np.linspace(0, len(positions) - 1, max_frames)).astype(int))
        positions = [positions[k] for k in keep]
        motions = [None] * (len(positions) - 1)
        warnings.append(f"thinned to --max-frames {max_frames} keyframes evenly")
    if len(positions) < min_keyframes and not static:
        positions = _even(count, min(count, min_keyframes))
        motions = [None] * (len(positions) - 1)
        method = "even"
        warnings.append(
            f"little camera motion ({100 * peak / diagonal:.1f} % of the diagonal at most): "
            f"using {len(positions)} evenly spaced frames"
        )
    return KeyframeChoice(
        positions=positions,
        motion_fraction=[None if m is None else m / diagonal for m in motions],
        method=method,
        target_fraction=target,
        static=static,
        peak_motion_fraction=peak / diagonal,
        sharper=len(set(sharper) & set(positions)),
        warnings=warnings,
    )


def _even(count: int, number: int) -> list[int]:
    return np.unique(np.round(np.linspace(0, count - 1, number)).astype(int)).tolist()


def select_keyframes(thumbnails: Sequence[np.ndarray], **options) -> KeyframeChoice:
    """`choose_keyframes` on (frame, height, width) uint8 grayscale thumbnails in memory."""
    if len(thumbnails) < 2:
        raise ConfigError("keyframe selection needs at least two frames")
    height, width = thumbnails[0].shape[:2]
    return choose_keyframes(lambda: iter(thumbnails), len(thumbnails), math.hypot(width, height), **options)


def window_starts(frames: int, window: int, overlap: int) -> list[int]:
    """Start keyframe of each window: consecutive windows share `overlap` keyframes, every
    keyframe is covered, the last window ends at the last keyframe (deterministic)."""
    if window < 3 or not 2 <= overlap < window:
        raise ConfigError(f"--window {window} / --overlap {overlap}: need window >= 3 and 2 <= overlap < window")
    if frames <= window:
        return [0]
    starts = list(range(0, frames - window + 1, window - overlap))
    if starts[-1] + window < frames:
        starts.append(frames - window)
    return starts


# -- the stage --------------------------------------------------------------------------------


@dataclass(frozen=True)
class KeyframeOptions:
    """Which frames to read, how to choose keyframes, and at what size (`flowcam poses --start,
    --end, --max-frames, --resolution, --stride, --flow-target, --keep-bars`)."""

    start: str | None = None  # first frame: a frame number, or seconds with an 's' (videos)
    end: str | None = None  # end (exclusive), same forms
    max_frames: int | None = None  # at most this many keyframes
    resolution: int | None = None  # working long side in pixels (never upscaled); None = about DEFAULT_PIXELS
    stride: int | None = None  # fixed keyframe stride instead of the dynamic choice
    # mean flow between keyframes, fraction of the diagonal; None: FINER_TARGET_FRACTION where it
    # takes at most FINER_MAX_SHARE of the frames, else DEFAULT_TARGET_FRACTION
    flow_target: float | None = None
    rotation_compensated: bool = tuning(False)  # the target for the flow a rotation does not explain
    max_flow_times: float = tuning(MAX_FLOW_TIMES)  # with it, all the flow capped at this many targets
    sharpness_window: float = tuning(SHARPNESS_WINDOW)  # > 0: the sharpest frame within 1 +- this many targets
    sharper_by: float = tuning(SHARPER_BY)  # where it is at least this many times as sharp
    keep_bars: bool = added_option(False)  # bars around the picture kept in the working and written images

    def check(self) -> None:
        if self.flow_target is not None:
            if not math.isfinite(self.flow_target):
                raise ConfigError(f"--flow-target {self.flow_target}: not a finite number")
            if not 0 < self.flow_target < 0.5:
                raise ConfigError(f"--flow-target {self.flow_target} must be a fraction of the diagonal in (0, 0.5)")
        video.FrameRange.parse(self.start, self.end)


@dataclass
class KeyframeSet:
    """The keyframes of an input (the stage's result, in work/keyframes/)."""

    indices: list[int]  # source frame numbers
    timestamps: list[float | None]  # seconds (videos; None for image folders)
    names: list[str]  # source names: image file names, or VIDEO#N
    working_size: tuple[int, int]  # (width, height) of `images`
    source: dict  # path, kind, width, height, fps, frame_count
    choice: dict  # method, target_fraction, motion_fraction, static, peak_motion_fraction, sharper_keyframes
    frames_in_range: int  # frames decoded from the range (blank ones included)
    frames_unreadable: int
    blank_frames: list[int]  # source numbers of the frames left out as blank
    warnings: list[str]
    folder: Path | None = None  # where images.npy lies
    # the source pixels (x0, y0, x1, y1, the end exclusive) the images show: the picture inside
    # bars, cropped (None: the whole frame; a result of a release before the crop has none)
    crop: list[int] | None = None

    @property
    def images(self) -> DiskArray:
        """(frame, height, width, 3) uint8 RGB at the working size, read in slices."""
        return DiskArray(array_path(self.folder, "images"))

    @property
    def static(self) -> bool:
        return bool(self.choice["static"])

    def working_picture(self) -> tuple[int, int, int, int] | None:
        """The picture inside bars the images still hold (`choice["picture"]`, not cropped: --keep-bars
        or a result of an earlier release) at the working size, x0, y0, x1, y1 rounded inwards;
        None: no bars in the images."""
        box = self.choice.get("picture")
        source_size = (self.source["width"], self.source["height"])
        return None if box is None or self.crop else video.box_inside(box, source_size, self.working_size)

    @property
    def shown_size(self) -> tuple[int, int]:
        """(width, height) in source pixels of what the images show: the crop, or the whole frame."""
        return crop_size(self.crop, (self.source["width"], self.source["height"]))

    def shown(self, image: np.ndarray) -> np.ndarray:
        """A source frame as the images show it (the crop), at its own resolution."""
        return crop_image(image, self.crop)

    def to_working(self, image: np.ndarray) -> np.ndarray:
        """A source frame as a working image: cropped, then resized to the working size."""
        return video.resize(self.shown(image), self.working_size)

    def shown_intrinsics(self, intrinsics: np.ndarray) -> np.ndarray:
        """Intrinsics in source pixels moved into the crop's pixels (the principal point shifted)."""
        k = np.array(intrinsics, np.float64)
        if self.crop:
            k[0, 2] -= self.crop[0]
            k[1, 2] -= self.crop[1]
        return k

    def __len__(self) -> int:
        return len(self.indices)

    def save(self) -> None:
        record = {k: v for k, v in asdict(self).items() if k != "folder"}
        (self.folder / "keyframes.json").write_text(json.dumps({"version": VERSION, **record}, indent=1))

    @staticmethod
    def load(folder: Path) -> KeyframeSet:
        record = read_record(Path(folder) / "keyframes.json", "the keyframes", VERSION)
        record.pop("version")
        record["working_size"] = tuple(record["working_size"])
        return KeyframeSet(**record, folder=Path(folder))


def decode_keyframes(source: video.FrameSource, options: KeyframeOptions, folder: Path, reporter) -> KeyframeSet:
    """Stream the input once for thumbnails, choose keyframes, decode those at the working size
    into `folder` (images.npy) and return the set (also saved as folder/keyframes.json)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    info = source.info
    frame_range = video.FrameRange.parse(options.start, options.end)
    stats = video.DecodeStats()
    thumb_size = video.working_size(info.width, info.height, THUMBNAIL_LONG_SIDE)
    thumbs = DiskArray.create(array_path(folder, "thumbnails"), (0, thumb_size[1], thumb_size[0]), np.uint8,
                              growable=True)
    usable: list[int] = []  # source numbers of the usable frames, in order
    blank: list[int] = []
    sharp: list[float] = []  # of the usable frames, when the choice uses it
    sharp_size = video.working_size(info.width, info.height, SHARPNESS_LONG_SIDE)
    measure = options.sharpness_window > 0 and options.stride is None
    borders = Borders(thumb_size)
    decoded = 0
    with reporter.stage("decode", total=frame_range.count_within(info.frame_count, info.fps)) as advance:
        for frame in source.frames(frame_range, stats=stats):
            decoded += 1
            thumbnail = video.to_gray(video.resize(frame.image, thumb_size))
            advance(1)
            if is_blank(thumbnail):
                blank.append(frame.index)
                continue
            thumbs.append(thumbnail)
            borders.add(thumbnail)
            usable.append(frame.index)
            if measure:
                sharp.append(sharpness(video.to_gray(video.resize(frame.image, sharp_size))))
    for message in stats.warnings:
        reporter.warn(message)
    ranged = frame_range != video.FrameRange()
    if decoded == 0:
        raise InputError(f"no decodable frames in {source.path}" + (" in the requested range" if ranged else ""),
                         f"check --start/--end against the input's length: {info.length_text()}" if ranged else None)
    if decoded == 1:
        raise InputError(f"{source.path} gives a single frame; camera poses need a video or at least 3 images "
                         "with camera motion")
    if len(blank) > MAX_BLANK_SHARE * decoded or len(usable) < 2:
        raise InputError(
            f"{source.path} is blank: {len(blank)} of {decoded} frames" + (" in the range" if ranged else "")
            + " are a single uniform colour", "check the video (lens cap, black screen, wrong stream?)")
    warnings = []
    if blank:
        warnings.append(f"left out {len(blank)} blank frame(s) (a uniform colour): {_ranges(blank)}")

    # the motion is measured inside the picture: letterbox or pillarbox bars neither move nor
    # count towards the diagonal (benchmarks/README.md "A video's own changes")
    x0, y0, x1, y1 = borders.box()
    picture = None if (x0, y0, x1, y1) == (0, 0, *thumb_size) else (x0, y0, x1, y1)
    source_picture = None if picture is None else source_box(picture, thumb_size, (info.width, info.height))
    crop = None
    if source_picture is not None:
        px0, py0, px1, py1 = source_picture
        bars = f"bars of one colour around the picture (x {px0}-{px1}, y {py0}-{py1} of {info.width}x{info.height})"
        if not options.keep_bars:
            crop = crop_inside(picture, thumb_size, (info.width, info.height))
            warnings.append(f"{bars}: the picture alone is used and written, cropped to x {crop[0]}-{crop[2]}, "
                            f"y {crop[1]}-{crop[3]} (the camera's principal point in the crop's pixels; --keep-bars "
                            "keeps the whole frame)")
            own = video.working_size(*crop_size(crop), THUMBNAIL_LONG_SIDE)
            if max(x1 - x0, y1 - y0) < REDO_THUMBNAILS * max(own):  # the choice sees the crop as a video of it would
                thumbs = _thumbnails(source, frame_range, usable, crop, own, folder, reporter)
                x0, y0, x1, y1 = 0, 0, *own
        elif (px1 - px0) * (py1 - py0) < PICTURE_WARNING_SHARE * info.width * info.height:
            warnings.append(
                f"{bars}: the keyframes follow the motion inside it, but the working resolution spends pixels on the "
                "bars: leave out --keep-bars to crop them, or crop the input "
                f"(a video: ffmpeg -vf crop={px1 - px0}:{py1 - py0}:{px0}:{py0})")
    with reporter.stage("keyframes", total=None):
        choice = choose_keyframes(
            lambda: (np.ascontiguousarray(thumbs[i][y0:y1, x0:x1]) for i in range(len(thumbs))), len(usable),
            math.hypot(x1 - x0, y1 - y0),
            target_fraction=DEFAULT_TARGET_FRACTION if options.flow_target is None else options.flow_target,
            finer_fraction=FINER_TARGET_FRACTION if options.flow_target is None else None,
            stride=options.stride, max_frames=options.max_frames,
            rotation_compensated=options.rotation_compensated, max_flow_times=options.max_flow_times,
            sharpness=sharp if measure else None, sharpness_window=options.sharpness_window,
            sharper_by=options.sharper_by,
        )
    chosen = [usable[p] for p in choice.positions]
    size = working_size_for(*crop_size(crop, (info.width, info.height)), options.resolution)
    images = DiskArray.create(array_path(folder, "images"), (len(chosen), size[1], size[0], 3), np.uint8)
    timestamps, names = [], []
    with reporter.stage("load keyframes", total=len(chosen)) as advance:
        for k, frame in enumerate(source.frames(frame_range, only=set(chosen))):
            if frame.index != chosen[k]:
                break
            images.write(k, video.resize(crop_image(frame.image, crop), size))
            timestamps.append(frame.timestamp_s)
            names.append(frame.name)
            advance(1)
    if len(names) != len(chosen):
        raise InputError(f"{source.path} changed while reading: {len(chosen)} keyframes chosen, {len(names)} decoded")
    result = KeyframeSet(
        indices=chosen, timestamps=timestamps, names=names, working_size=size,
        source={"path": str(Path(source.path).resolve()), "kind": info.kind, "width": info.width,
                "height": info.height, "fps": info.fps, "frame_count": info.frame_count},
        choice={"method": choice.method, "target_fraction": choice.target_fraction,
                "motion_fraction": choice.motion_fraction, "static": choice.static,
                "peak_motion_fraction": choice.peak_motion_fraction,
                "sharper_keyframes": choice.sharper,
                "picture": source_picture,
                "rotation_compensated": options.rotation_compensated and choice.method == "dynamic"},
        frames_in_range=decoded, frames_unreadable=stats.skipped_unreadable, blank_frames=blank,
        warnings=stats.warnings + warnings + choice.warnings, folder=folder, crop=crop,
    )
    for message in warnings + choice.warnings:
        reporter.warn(message)
    result.save()
    for name in ("thumbnails.npy", "picture_thumbnails.npy"):  # only the choice needed them
        (folder / name).unlink(missing_ok=True)
    return result


def _thumbnails(source: video.FrameSource, frame_range, usable: list[int], crop: list[int], size: tuple[int, int],
                folder: Path, reporter) -> DiskArray:
    """The usable frames' thumbnails again, of the crop at `size` (a second pass over the input)."""
    thumbs = DiskArray.create(array_path(folder, "picture_thumbnails"), (len(usable), size[1], size[0]), np.uint8)
    with reporter.stage("decode the picture", total=len(usable)) as advance:
        k = 0
        for frame in source.frames(frame_range, only=set(usable)):
            if k == len(usable) or frame.index != usable[k]:
                break
            thumbs.write(k, video.to_gray(video.resize(crop_image(frame.image, crop), size)))
            k += 1
            advance(1)
    if k != len(usable):
        raise InputError(f"{source.path} changed while reading: {len(usable)} frames, then {k}")
    return thumbs


def _ranges(numbers: list[int], shown: int = 4) -> str:
    """'3-7, 12, 40-41' for sorted frame numbers."""
    spans, start = [], numbers[0]
    for a, b in zip(numbers, numbers[1:] + [None]):
        if b != a + 1:
            spans.append(f"{start}" if start == a else f"{start}-{a}")
            start = b
    return ", ".join(spans[:shown]) + ("…" if len(spans) > shown else "")
