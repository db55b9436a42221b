"""Reading and writing pixels: videos, image folders, PNG/NPY outputs (the OpenCV home for I/O).

Frames are streamed: a `FrameSource` yields one `Frame` at a time, so a long video is never held
in memory at full resolution. Every frame keeps its **source frame number** (the 0-based index
of the frame in the video, or of the image in the naturally sorted folder) and, for videos, its
timestamp in seconds. Images are always returned as RGB ``uint8`` (grayscale is repeated to
three channels, alpha dropped, 16-bit and float images rescaled), upright (EXIF orientation for
images, rotation metadata for videos via ``CAP_PROP_ORIENTATION_AUTO``).
"""

from __future__ import annotations

import math
import re
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError, ExportError, InputError

VIDEO_EXTENSIONS = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
# consecutive failed reads after which a video is considered ended
_MAX_CONSECUTIVE_FAILURES = 25


@dataclass(frozen=True)
class Frame:
    """One decoded frame. `image` is (height, width, 3) uint8 RGB."""

    index: int
    timestamp_s: float | None
    image: np.ndarray
    name: str = ""


@dataclass
class SourceInfo:
    """What is known about an input before decoding it all."""

    path: Path
    kind: str  # "video" or "images"
    width: int  # upright (after rotation metadata)
    height: int
    fps: float | None
    frame_count: int  # as reported by the container, or the number of image files
    names: list[str] = field(default_factory=list)  # image file names (folders only)

    def length_text(self) -> str:
        """The input's length as a user reads it: '75 frames (5.0 s at 15 fps)', or '40 images'."""
        if self.kind == "images":
            return f"{self.frame_count} images"
        seconds = f" ({self.frame_count / self.fps:.1f} s at {self.fps:g} fps)" if self.fps else ""
        return f"{self.frame_count} frames{seconds}"


@dataclass(frozen=True)
class FrameRange:
    """Which part of the input to use: bounds in frames, or in seconds (videos only).

    `start`/`end` given as strings like ``"12"`` (frame number) or ``"1.5s"`` (seconds)
    are parsed by `FrameRange.parse`. `end` is exclusive.
    """

    start_frame: int = 0
    end_frame: int | None = None
    start_s: float | None = None
    end_s: float | None = None

    @staticmethod
    def parse(start: str | None, end: str | None) -> FrameRange:
        kwargs: dict = {}
        for key, text in (("start", start), ("end", end)):
            if text is None or str(text).strip() == "":
                continue
            text = str(text).strip().lower()
            match = re.fullmatch(r"(\d+(?:\.\d*)?|\.\d+)\s*(s|sec|seconds)?", text)
            if not match:
                raise ConfigError(
                    f"--{key} {text!r} is neither a frame number nor a time",
                    "write a frame number like 120 or seconds like 4.5s",
                )
            value, unit = match.groups()
            if unit:
                kwargs[f"{key}_s"] = float(value)
            elif "." in value:
                raise ConfigError(
                    f"--{key} {text!r}: frame numbers are whole numbers",
                    "add an 's' for seconds, e.g. 4.5s",
                )
            else:
                kwargs[f"{key}_frame"] = int(value)
        rng = FrameRange(**kwargs)
        if rng.end_frame is not None and rng.end_frame <= rng.start_frame:
            raise ConfigError(f"--end {end} is not after --start {start or 0}")
        if rng.start_s is not None and rng.end_s is not None and rng.end_s <= rng.start_s:
            raise ConfigError(f"--end {end} is not after --start {start}")
        return rng

    def contains(self, index: int, timestamp_s: float | None) -> bool:
        if index < self.start_frame or (self.end_frame is not None and index >= self.end_frame):
            return False
        if timestamp_s is not None:
            if self.start_s is not None and timestamp_s < self.start_s - 1e-6:
                return False
            if self.end_s is not None and timestamp_s >= self.end_s - 1e-6:
                return False
        return True

    def count_within(self, frame_count: int, fps: float | None) -> int:
        """About how many frames of an input of `frame_count` frames the range holds (its bounds in
        seconds read at `fps`, without one as no bound): a progress bar's total."""
        start = self.start_frame
        end = frame_count if self.end_frame is None else min(self.end_frame, frame_count)
        if fps:
            if self.start_s is not None:
                start = max(start, math.ceil(self.start_s * fps - 1e-6))
            if self.end_s is not None:
                end = min(end, math.ceil(self.end_s * fps - 1e-6))
        return max(end - start, 0)

    def past_end(self, index: int, timestamp_s: float | None) -> bool:
        if self.end_frame is not None and index >= self.end_frame:
            return True
        return self.end_s is not None and timestamp_s is not None and timestamp_s >= self.end_s - 1e-6


@dataclass
class DecodeStats:
    """Counts kept while decoding, reported in the summary."""

    decoded: int = 0
    skipped_unreadable: int = 0
    warnings: list[str] = field(default_factory=list)


def natural_key(name: str) -> list:
    """Sort key that orders ``img2`` before ``img10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def to_rgb8(image: np.ndarray) -> np.ndarray:
    """Any OpenCV-decoded image (gray, BGR, BGRA; 8/16-bit or float) → (height, width, 3) uint8 RGB."""
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif image.dtype.kind == "f":
        scale = 255.0 if float(np.nanmax(image)) <= 1.0 + 1e-6 else 1.0
        image = np.clip(np.nan_to_num(image) * scale + 0.5, 0, 255).astype(np.uint8)
    elif image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_image(path: Path) -> np.ndarray | None:
    """Decode one image file to RGB uint8, applying EXIF orientation; None when undecodable."""
    try:
        data = np.fromfile(str(path), dtype=np.uint8)  # works with any path encoding
    except OSError:
        return None
    if data.size == 0:
        return None
    # ANYDEPTH|ANYCOLOR keeps 16-bit and gray as they are and still applies EXIF orientation
    image = cv2.imdecode(data, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    return None if image is None else to_rgb8(image)


def scale_intrinsics(intrinsics: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """K for an image resized from (width, height) to (width, height): with pixel centres at
    +0.5 the image spans [0, width] x [0, height], so the first row (fx, skew, cx) scales by the
    width's ratio and the second (fy, cy) by the height's (`geometry.scale_intrinsics` in torch)."""
    k = np.array(intrinsics, np.float64)
    k[0] *= to_size[0] / from_size[0]
    k[1] *= to_size[1] / from_size[1]
    return k


def box_inside(box, from_size: tuple[int, int], to_size: tuple[int, int]) -> tuple[int, int, int, int]:
    """A box (x0, y0, x1, y1, the end exclusive) of an image of `from_size` in an image of
    `to_size` (width, height), rounded inwards: every pixel it holds lies inside the box."""
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    return (math.ceil(box[0] * sx), math.ceil(box[1] * sy), math.floor(box[2] * sx), math.floor(box[3] * sy))


def working_size(width: int, height: int, long_side: int | None) -> tuple[int, int]:
    """(width, height) after scaling so the long side is at most `long_side` (never upscaled)."""
    if long_side is None or max(width, height) <= long_side:
        return width, height
    scale = long_side / max(width, height)
    return max(8, round(width * scale)), max(8, round(height * scale))


def resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize to (width, height) with area averaging when shrinking."""
    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    shrinking = size[0] < image.shape[1]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


def resize_nearest(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize to (width, height): for data such as depth, where blending
    invalid (0) pixels into valid ones would invent values."""
    return cv2.resize(image, tuple(size), interpolation=cv2.INTER_NEAREST)


def to_gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


class FrameSource:
    """A video file or a folder of images, opened and checked; iterate with `frames()`."""

    def __init__(self, path: str | Path):
        self.path = Path(path).expanduser()
        if not self.path.exists():
            raise InputError(f"input not found: {self.path}", "check the path (quote it if it has spaces)")
        if self.path.is_dir():
            self.info = self._probe_folder()
        else:
            self.info = self._probe_video()

    # -- probing ------------------------------------------------------------------------------

    def _probe_folder(self) -> SourceInfo:
        names = sorted(
            (p.name for p in self.path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
            key=natural_key,
        )
        if not names:
            raise InputError(
                f"no images in folder {self.path}",
                f"a folder input needs image files ({', '.join(IMAGE_EXTENSIONS)})",
            )
        first = None
        for name in names:
            first = read_image(self.path / name)
            if first is not None:
                self._reference_name = name
                break
        if first is None:
            raise InputError(f"none of the {len(names)} images in {self.path} can be decoded")
        height, width = first.shape[:2]
        return SourceInfo(self.path, "images", width, height, None, len(names), names)

    def _open_capture(self) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(str(self.path))
        if capture.isOpened():
            # apply phone rotation metadata; set explicitly, defaults differ between builds
            capture.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
        return capture

    def _probe_video(self) -> SourceInfo:
        capture = self._open_capture()
        try:
            if not capture.isOpened():
                raise InputError(
                    f"cannot open {self.path} as a video",
                    "give a video OpenCV can decode (mp4, mov, mkv, avi, webm) or a folder of images",
                )
            ok, first = capture.read()
            if not ok or first is None:
                raise InputError(f"{self.path} has no decodable frames", "the file may be empty or corrupt")
            fps = capture.get(cv2.CAP_PROP_FPS)
            count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            capture.release()
        height, width = first.shape[:2]
        fps = float(fps) if fps and math.isfinite(fps) and fps > 0 else None
        return SourceInfo(self.path, "video", width, height, fps, max(count, 1))

    # -- decoding -----------------------------------------------------------------------------

    def frames(
        self,
        frame_range: FrameRange = FrameRange(),
        *,
        only: set[int] | None = None,
        stats: DecodeStats | None = None,
    ) -> Iterator[Frame]:
        """Yield upright RGB frames in order. `only`: decode just these source frame numbers
        (others are skipped without converting them). Unreadable frames are skipped and
        counted in `stats` with a warning."""
        stats = stats if stats is not None else DecodeStats()
        if self.info.kind == "images":
            yield from self._folder_frames(frame_range, only, stats)
        else:
            yield from self._video_frames(frame_range, only, stats)

    def _folder_frames(self, frame_range, only, stats) -> Iterator[Frame]:
        if frame_range.start_s is not None or frame_range.end_s is not None:
            raise ConfigError(
                "--start/--end in seconds need a video; an image folder has no timestamps",
                "give frame numbers instead (e.g. --start 10 --end 200)",
            )
        for index, name in enumerate(self.info.names):
            if frame_range.past_end(index, None):
                return
            if not frame_range.contains(index, None) or (only is not None and index not in only):
                continue
            image = read_image(self.path / name)
            if image is None:
                stats.skipped_unreadable += 1
                stats.warnings.append(f"skipped unreadable image {name} (frame {index})")
                continue
            if image.shape[:2] != (self.info.height, self.info.width):
                raise InputError(
                    f"{self.path / name} is {_describe_size(image.shape[1], image.shape[0])}, but "
                    f"{self._reference_name} is {_describe_size(self.info.width, self.info.height)} (upright, after "
                    "EXIF orientation): one folder must hold the frames of one camera at one size",
                    "put images of other sizes or orientations in their own folder")
            stats.decoded += 1
            yield Frame(index, None, image, name)

    def _video_frames(self, frame_range, only, stats) -> Iterator[Frame]:
        fps = self.info.fps
        if fps is None and (frame_range.start_s is not None or frame_range.end_s is not None):
            raise ConfigError(f"{self.path.name} reports no frame rate, so --start/--end cannot be in seconds",
                              "give frame numbers instead")
        capture = self._open_capture()
        try:
            index = -1
            failures = 0
            previous_s = None
            last_wanted = max(only, default=-1) if only is not None else None
            while True:
                index += 1
                if frame_range.past_end(index, None):
                    return
                if only is not None and index > last_wanted:
                    return
                ok = capture.grab()
                if not ok:
                    failures += 1
                    # end of stream, or a broken frame mid-stream: keep going while the
                    # container says more frames follow
                    if index >= self.info.frame_count - 1 or failures >= _MAX_CONSECUTIVE_FAILURES:
                        if failures > 1:
                            stats.skipped_unreadable += failures - 1
                            stats.warnings.append(
                                f"{failures - 1} unreadable frame(s) at the end of {self.path.name}"
                            )
                        return
                    continue
                timestamp = _frame_time(capture, index, fps, previous_s)
                previous_s = timestamp
                if frame_range.past_end(index, timestamp):
                    return
                if failures:
                    stats.skipped_unreadable += failures
                    stats.warnings.append(
                        f"skipped {failures} unreadable frame(s) before frame {index} of {self.path.name}"
                    )
                    failures = 0
                if not (only is None or index in only) or not frame_range.contains(index, timestamp):
                    continue
                ok, image = capture.retrieve()
                if not ok or image is None:
                    stats.skipped_unreadable += 1
                    stats.warnings.append(f"skipped unreadable frame {index} of {self.path.name}")
                    continue
                stats.decoded += 1
                yield Frame(index, timestamp, to_rgb8(image), f"{self.path.stem}#{index}")
        finally:
            capture.release()


def _frame_time(capture: cv2.VideoCapture, index: int, fps: float | None, previous_s: float | None) -> float | None:
    """Presentation time (s) of the frame just grabbed, from the container (right for
    variable-frame-rate phone video); index / fps where the backend gives none that increases."""
    ms = capture.get(cv2.CAP_PROP_POS_MSEC)
    if math.isfinite(ms) and (ms > 0 or index == 0) and (previous_s is None or ms / 1000 > previous_s):
        return ms / 1000
    return index / fps if fps else None


def sample_bilinear(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of field (height, width, c) float32 at pixel positions xy (m, 2) in the
    project convention (pixel centres at +0.5); positions outside take the border. (m, c)."""
    count = len(xy)
    columns = 1024  # laid out as rows of this many: remap takes under 32 767 rows
    maps = np.zeros((-(-count // columns) * columns, 2), np.float32)
    maps[:count] = xy - 0.5
    maps = maps.reshape(-1, columns, 2)
    out = cv2.remap(field, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, *field.shape[2:])[:count].reshape(count, -1)


# -- writing ---------------------------------------------------------------------------------


def jpeg_roundtrip(image: np.ndarray, quality: int) -> np.ndarray:
    """An RGB uint8 image as it comes back from JPEG compression at `quality` (1-100)."""
    ok, data = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)


def write_image(path: Path, image: np.ndarray) -> None:
    """Write an RGB (or single-channel) uint8/uint16 image; the format follows the suffix."""
    data = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(path.suffix or ".png", data)
    if not ok:
        raise ExportError(f"could not encode image {path}")
    encoded.tofile(str(path))


def write_video(path: Path, images, fps: float) -> int:
    """Write RGB uint8 frames (an iterable) to an MP4 (mp4v). Returns the number written."""
    writer = None
    count = 0
    try:
        for image in images:
            if writer is None:
                height, width = image.shape[:2]
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height))
                if not writer.isOpened():
                    raise ExportError(f"cannot open a video writer for {path}")
            writer.write(cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
            count += 1
    finally:
        if writer is not None:
            writer.release()
    return count


def write_npz(path: Path, members: dict[str, tuple[Callable[[], np.ndarray], bool]]) -> None:
    """An .npz that `np.load` reads, written one array at a time (each made by its callable just
    before it is written, so at most one temporary copy is in memory), each either deflated at
    the fast level 1 (about 4x quicker than numpy's savez_compressed on images, almost as small)
    or stored as it is (for data that hardly compresses, such as float flow fields)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1, allowZip64=True) as archive:
        for name, (make, compress) in members.items():
            target = f"{name}.npy"
            if not compress:
                target = zipfile.ZipInfo(target)
                target.compress_type = zipfile.ZIP_STORED
            with archive.open(target, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, make(), allow_pickle=False)


def colorize_depth(depth: np.ndarray, near: float | None = None, far: float | None = None) -> np.ndarray:
    """A colour preview of a z-depth map (for people, not data): inverse depth, turbo colormap,
    invalid (0) pixels black. Returns (height, width, 3) uint8 RGB."""
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape + (3,), np.uint8)
    inv = np.divide(1.0, depth, out=np.zeros(depth.shape, np.float32), where=valid)
    values = inv[valid]
    lo = 1.0 / far if far else float(np.percentile(values, 2))
    hi = 1.0 / near if near else float(np.percentile(values, 98))
    norm = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    colored = cv2.cvtColor(cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    colored[~valid] = 0
    return colored


def _describe_size(width: int, height: int) -> str:
    shape = "portrait" if height > width else "landscape" if width > height else "square"
    return f"{width}x{height} ({shape})"


# -- keeping an image file's bytes and EXIF ---------------------------------------------------


def jpeg_exif_segment(data: bytes) -> bytes | None:
    """The APP1 'Exif' segment (marker included) of a JPEG file's bytes, or None."""
    if data[:2] != b"\xff\xd8":
        return None
    at = 2
    while at + 4 <= len(data) and data[at] == 0xFF:
        marker = data[at + 1]
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no more metadata
            return None
        length = int.from_bytes(data[at + 2 : at + 4], "big")
        if marker == 0xE1 and data[at + 4 : at + 10] == b"Exif\x00\x00":
            return data[at : at + 2 + length]
        at += 2 + length
    return None


def exif_with_upright_orientation(segment: bytes) -> bytes:
    """The APP1 Exif segment with its Orientation tag (0x0112) set to 1 (the pixels are upright)."""
    out = bytearray(segment)
    tiff = 10  # FF E1, 2 length bytes, 'Exif\0\0'
    order = "little" if out[tiff : tiff + 2] == b"II" else "big"
    try:
        ifd = tiff + int.from_bytes(out[tiff + 4 : tiff + 8], order)
        count = int.from_bytes(out[ifd : ifd + 2], order)
        for k in range(count):
            entry = ifd + 2 + 12 * k
            if int.from_bytes(out[entry : entry + 2], order) == 0x0112:
                out[entry + 8 : entry + 10] = (1).to_bytes(2, order)
    except (IndexError, ValueError):
        pass
    return bytes(out)


def _insert_segment(jpeg: bytes, segment: bytes) -> bytes:
    """Insert an APP segment after SOI (and after a JFIF APP0, if there is one)."""
    at = 2
    if jpeg[2:4] == b"\xff\xe0":
        at = 4 + int.from_bytes(jpeg[4:6], "big")
    return jpeg[:at] + segment + jpeg[at:]


def write_keyframe_image(dest: Path, image: np.ndarray, source_file: Path | None = None) -> str:
    """Write a keyframe image (RGB uint8, upright). From an image file (`source_file`) whose
    pixels are these as stored, the file's bytes are copied (exact, EXIF kept); a JPEG that
    needed rotating or resizing is re-encoded with its EXIF (orientation reset to upright).
    Returns "copied", "encoded with EXIF" or "encoded"."""
    suffix = dest.suffix.lower()
    if source_file is not None and source_file.suffix.lower() == suffix:
        data = Path(source_file).read_bytes()
        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR
                           | cv2.IMREAD_IGNORE_ORIENTATION)
        if raw is not None and raw.dtype == np.uint8 and raw.shape[:2] == image.shape[:2] \
                and np.array_equal(to_rgb8(raw), image):
            dest.write_bytes(data)
            return "copied"
        if suffix in (".jpg", ".jpeg"):
            segment = jpeg_exif_segment(data)
            ok, encoded = cv2.imencode(suffix, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
            if not ok:
                raise ExportError(f"could not encode image {dest}")
            payload = encoded.tobytes()
            if segment is not None:
                payload = _insert_segment(payload, exif_with_upright_orientation(segment))
            dest.write_bytes(payload)
            return "encoded with EXIF" if segment is not None else "encoded"
    if suffix in (".jpg", ".jpeg"):
        ok, encoded = cv2.imencode(suffix, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:
            raise ExportError(f"could not encode image {dest}")
        encoded.tofile(str(dest))
    else:
        write_image(dest, image)
    return "encoded"
