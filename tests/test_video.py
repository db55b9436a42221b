"""Decoding: containers, image folders, odd pixel formats, rotation metadata, bad input."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from flowcam_cli import video
from flowcam_cli.cli import app
from flowcam_cli.errors import ConfigError, InputError

from conftest import sliding_frames, texture, write_folder, write_video

runner = CliRunner()


def decode_all(path, **kwargs):
    source = video.FrameSource(path)
    stats = video.DecodeStats()
    frames = list(source.frames(stats=stats, **kwargs))
    return source, frames, stats


@pytest.mark.parametrize(
    "suffix,fourcc", [(".mp4", "mp4v"), (".mov", "mp4v"), (".mkv", "mp4v"), (".avi", "MJPG"), (".webm", "VP80")]
)
def test_each_container_decodes_every_frame_in_order(tmp_path, suffix, fourcc):
    frames = sliding_frames(7, 2.0)
    path = write_video(tmp_path / f"clip{suffix}", frames, fps=12.5, fourcc=fourcc)
    source, decoded, stats = decode_all(path)
    assert source.info.kind == "video"
    assert (source.info.width, source.info.height) == (96, 72)
    assert source.info.fps == pytest.approx(12.5, rel=1e-3)
    assert [f.index for f in decoded] == list(range(7))
    assert [f.timestamp_s for f in decoded] == pytest.approx([i / 12.5 for i in range(7)])
    assert stats.decoded == 7 and stats.skipped_unreadable == 0
    for original, frame in zip(frames, decoded):
        assert frame.image.dtype == np.uint8 and frame.image.shape == (72, 96, 3)
        # lossy codecs: close, and in RGB order (a BGR mix-up would swap channel means)
        assert np.abs(frame.image.astype(int) - original).mean() < 12


def test_channel_order_is_rgb(tmp_path):
    red = np.zeros((32, 48, 3), np.uint8)
    red[..., 0] = 220  # R
    path = write_video(tmp_path / "red.avi", [red] * 3, fourcc="MJPG")
    _, decoded, _ = decode_all(path)
    r, g, b = decoded[0].image.reshape(-1, 3).mean(0)
    assert r > 180 and g < 40 and b < 40


def test_range_in_frames_and_seconds_keeps_source_numbers(tmp_path):
    path = write_video(tmp_path / "clip.mp4", sliding_frames(20, 1.0), fps=10)
    source = video.FrameSource(path)
    by_frame = [f.index for f in source.frames(video.FrameRange.parse("5", "9"))]
    assert by_frame == [5, 6, 7, 8]
    by_time = [f.index for f in source.frames(video.FrameRange.parse("0.5s", "1.2s"))]
    assert by_time == [5, 6, 7, 8, 9, 10, 11]
    only = [f.index for f in source.frames(only={3, 11, 17})]
    assert only == [3, 11, 17]
    for start, end in (("5", "9"), ("0.5s", "1.2s"), (None, "25"), ("15", None), ("1.5s", None), ("30", None)):
        frames = len(list(source.frames(video.FrameRange.parse(start, end))))
        assert video.FrameRange.parse(start, end).count_within(20, 10.0) == frames, (start, end)  # the bar's total


@pytest.mark.parametrize("text", ["abc", "1.5", "-3", "2m"])
def test_bad_range_text_is_a_config_error(text):
    with pytest.raises(ConfigError):
        video.FrameRange.parse(text, None)


def test_end_before_start_is_rejected():
    with pytest.raises(ConfigError, match="not after"):
        video.FrameRange.parse("10", "5")


def test_image_folder_natural_order_ignores_other_files(tmp_path):
    frames = sliding_frames(12, 1.0)
    folder = write_folder(tmp_path / "imgs", frames, pattern="img{:d}.png")  # img2 < img10 naturally
    (folder / "notes.txt").write_text("not an image")
    (folder / "thumbs.db").write_bytes(b"\0\1")
    source, decoded, _ = decode_all(folder)
    assert source.info.kind == "images"
    assert source.info.names[:3] == ["img0.png", "img1.png", "img2.png"]
    assert source.info.names[10] == "img10.png"
    for original, frame in zip(frames, decoded):
        assert np.array_equal(frame.image, original)  # PNG is lossless: exact, RGB


def test_folder_of_jpg_and_tif(tmp_path):
    frames = sliding_frames(3, 1.0)
    folder = tmp_path / "mixed"
    folder.mkdir()
    cv2.imwrite(str(folder / "a_0.jpg"), cv2.cvtColor(frames[0], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / "a_1.jpeg"), cv2.cvtColor(frames[1], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / "a_2.tif"), cv2.cvtColor(frames[2], cv2.COLOR_RGB2BGR))
    _, decoded, _ = decode_all(folder)
    assert len(decoded) == 3
    assert np.array_equal(decoded[2].image, frames[2])


def test_grayscale_rgba_16bit_and_odd_sizes(tmp_path):
    folder = tmp_path / "formats"
    folder.mkdir()
    base = texture(37, 53, seed=1)  # odd size
    gray = cv2.cvtColor(base, cv2.COLOR_RGB2GRAY)
    cv2.imwrite(str(folder / "0.png"), gray)
    rgba = np.dstack([cv2.cvtColor(base, cv2.COLOR_RGB2BGR), np.full(base.shape[:2], 128, np.uint8)])
    cv2.imwrite(str(folder / "1.png"), rgba)
    cv2.imwrite(str(folder / "2.png"), (cv2.cvtColor(base, cv2.COLOR_RGB2BGR).astype(np.uint16) * 257))
    _, decoded, _ = decode_all(folder)
    assert all(f.image.shape == (37, 53, 3) and f.image.dtype == np.uint8 for f in decoded)
    assert np.array_equal(decoded[0].image[..., 0], gray) and np.array_equal(decoded[0].image[..., 2], gray)
    assert np.array_equal(decoded[1].image, base)  # alpha dropped, colour kept
    assert np.abs(decoded[2].image.astype(int) - base).max() <= 1  # 16-bit scaled down


def _rotate_mp4_90(path):
    """Set the track header's display matrix of an OpenCV-written mp4 to a 90° rotation,
    as phones do, without re-encoding."""
    data = bytearray(path.read_bytes())
    box = data.find(b"tkhd")
    version = data[box + 4]
    matrix = box + 8 + (20 if version == 0 else 32) + 16
    data[matrix : matrix + 36] = struct.pack(">9i", 0, 0x10000, 0, -0x10000, 0, 0, 0, 0, 0x40000000)
    path.write_bytes(bytes(data))


def test_rotation_metadata_is_applied(tmp_path):
    image = np.zeros((48, 64, 3), np.uint8)
    image[:10, :20] = 255  # a white block at the top left
    path = write_video(tmp_path / "phone.mp4", [image] * 3)
    _rotate_mp4_90(path)
    source, decoded, _ = decode_all(path)
    assert (source.info.width, source.info.height) == (48, 64)
    upright = np.rot90(image, k=-1)  # 90° clockwise: the block goes to the top right
    assert decoded[0].image.shape == upright.shape
    assert np.abs(decoded[0].image.astype(int) - upright).mean() < 10


def test_exif_orientation_of_jpeg_is_applied(tmp_path):
    image = np.zeros((40, 60, 3), np.uint8)
    image[:8, :16] = 255
    ok, jpg = cv2.imencode(".jpg", image)
    assert ok
    jpg = jpg.tobytes()
    # APP1 Exif segment with Orientation = 6 (rotate 90° clockwise to display)
    tiff = b"MM\0*" + struct.pack(">I", 8) + struct.pack(">H", 1) + struct.pack(">HHII", 0x0112, 3, 1, 6 << 16)
    tiff += struct.pack(">I", 0)
    app1 = b"Exif\0\0" + tiff
    segment = b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1
    folder = tmp_path / "exif"
    folder.mkdir()
    (folder / "0.jpg").write_bytes(jpg[:2] + segment + jpg[2:])
    (folder / "1.jpg").write_bytes(jpg[:2] + segment + jpg[2:])
    _, decoded, _ = decode_all(folder)
    assert decoded[0].image.shape == (60, 40, 3)
    assert np.abs(decoded[0].image.astype(int) - np.rot90(image, k=-1)).mean() < 10


def test_unreadable_image_mid_sequence_is_skipped_and_counted(tmp_path):
    folder = write_folder(tmp_path / "seq", sliding_frames(6, 1.0), pattern="{:03d}.png")
    (folder / "003.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    source, decoded, stats = decode_all(folder)
    assert [f.index for f in decoded] == [0, 1, 2, 4, 5]  # source numbers kept, 3 skipped
    assert stats.skipped_unreadable == 1
    assert "003.png" in stats.warnings[0]


def test_paths_with_spaces_and_unicode(tmp_path):
    folder = tmp_path / "my vidéos ✓ 日本"
    folder.mkdir()
    path = write_video(folder / "clip één.mp4", sliding_frames(4, 1.0))
    _, decoded, _ = decode_all(path)
    assert len(decoded) == 4
    images = write_folder(folder / "frames ü", sliding_frames(3, 1.0))
    _, decoded, _ = decode_all(images)
    assert len(decoded) == 3


def test_working_size_scales_long_side_and_never_upscales():
    assert video.working_size(1920, 1080, 384) == (384, 216)
    assert video.working_size(1080, 1920, 384) == (216, 384)
    assert video.working_size(200, 100, 384) == (200, 100)
    assert video.working_size(1226, 370, 384) == (384, 116)


# -- bad input through the CLI: one red line, non-zero exit -------------------------------------


def _poses(*args):
    return runner.invoke(app, ["poses", *map(str, args)])


def test_missing_file(tmp_path):
    result = _poses(tmp_path / "nope.mp4", "--out", tmp_path / "out")
    assert result.exit_code == 1
    assert "input not found" in result.output
    assert "Traceback" not in result.output


def test_not_a_video(tmp_path):
    path = tmp_path / "notes.mp4"
    path.write_text("this is text, not a video\n" * 50)
    result = _poses(path, "--out", tmp_path / "out")
    assert result.exit_code == 1
    assert "video" in result.output


def test_empty_file_has_no_decodable_frames(tmp_path):
    path = tmp_path / "empty.mp4"
    path.write_bytes(b"")
    with pytest.raises(InputError):
        video.FrameSource(path)
    assert _poses(path, "--out", tmp_path / "out").exit_code == 1


def test_folder_without_decodable_images(tmp_path):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "a.png").write_bytes(b"garbage")
    (folder / "b.jpg").write_bytes(b"garbage")
    result = _poses(folder, "--out", tmp_path / "out")
    assert result.exit_code == 1
    assert "can be decoded" in result.output


def test_single_frame_is_refused(tmp_path):
    path = write_video(tmp_path / "one.mp4", sliding_frames(1, 0.0))
    result = _poses(path, "--out", tmp_path / "out")
    assert result.exit_code == 1
    assert "single frame" in result.output


def test_range_outside_the_video(tmp_path):
    path = write_video(tmp_path / "short.mp4", sliding_frames(5, 1.0))
    result = _poses(path, "--out", tmp_path / "out", "--start", "50")
    assert result.exit_code == 1
    assert "requested range" in result.output and "input's length: 5 frames (0.5 s at 10 fps)" in result.output


def test_seconds_on_an_image_folder_is_a_config_error(tmp_path):
    folder = write_folder(tmp_path / "imgs", sliding_frames(4, 1.0))
    result = _poses(folder, "--out", tmp_path / "out", "--start", "1s")
    assert result.exit_code == 2
    assert "seconds" in result.output


class _VariableRateCapture:
    """A capture whose container timestamps are irregular (a phone's variable frame rate)."""

    def __init__(self, capture, times_ms):
        self.capture, self.times_ms, self.grabbed = capture, times_ms, -1

    def grab(self):
        ok = self.capture.grab()
        self.grabbed += ok
        return ok

    def retrieve(self):
        return self.capture.retrieve()

    def get(self, prop):
        return self.times_ms[self.grabbed] if prop == cv2.CAP_PROP_POS_MSEC else self.capture.get(prop)

    def release(self):
        self.capture.release()


def test_timestamps_come_from_the_container_for_variable_frame_rate(tmp_path, monkeypatch):
    path = write_video(tmp_path / "clip.mp4", sliding_frames(8, 2.0), fps=10)
    source = video.FrameSource(path)
    times_ms = [0.0, 100.0, 150.0, 400.0, 410.0, 700.0, 800.0, 1000.0]
    real_open = source._open_capture
    monkeypatch.setattr(source, "_open_capture", lambda: _VariableRateCapture(real_open(), times_ms))
    frames = list(source.frames())
    assert [f.timestamp_s for f in frames] == pytest.approx([t / 1000 for t in times_ms])  # not index / fps
    # a range in seconds follows the real times: [0.15 s, 0.75 s) holds frames 2..5
    window = list(source.frames(video.FrameRange.parse("0.15s", "0.75s")))
    assert [f.index for f in window] == [2, 3, 4, 5]


def test_timestamps_fall_back_to_frame_rate_without_container_times(tmp_path, monkeypatch):
    path = write_video(tmp_path / "clip.mp4", sliding_frames(5, 2.0), fps=10)
    source = video.FrameSource(path)
    real_open = source._open_capture
    monkeypatch.setattr(source, "_open_capture", lambda: _VariableRateCapture(real_open(), [0.0] * 5))
    assert [f.timestamp_s for f in source.frames()] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])


def test_image_folders_of_mixed_sizes_are_refused(tmp_path):
    frames = sliding_frames(8, 2.0, width=96, height=72)
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i, frame in enumerate(frames):
        image = frame if i != 5 else np.ascontiguousarray(np.rot90(frame))
        cv2.imwrite(str(folder / f"img{i}.png"), image)
    result = runner.invoke(app, ["poses", str(folder), "--out", str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 1 and "img5.png is 72x96 (portrait)" in result.output
    assert "96x72 (landscape)" in result.output and not (tmp_path / "out").exists()


def test_all_black_frames_are_not_a_static_camera(tmp_path):
    path = write_video(tmp_path / "black.mp4", [np.zeros((72, 96, 3), np.uint8)] * 20)
    result = runner.invoke(app, ["poses", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 1 and "blank" in result.output and "static" not in result.output
    assert not (tmp_path / "out").exists()


def test_the_depth_preview_maps_near_to_the_hot_end_and_leaves_holes_black():
    """colorize_depth: inverse depth between its 2nd and 98th percentiles on turbo (near: the
    red end, far: the dark blue end), invalid pixels black; near/far given fix the range."""
    depth = np.tile(np.linspace(1.0, 10.0, 64, dtype=np.float32), (8, 1))
    depth[:, 10] = 0.0
    preview = video.colorize_depth(depth)
    turbo = cv2.cvtColor(cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)[0]
    assert preview.shape == (8, 64, 3) and preview.dtype == np.uint8
    assert not preview[:, 10].any()  # a hole
    assert np.array_equal(preview[0, 0], turbo[1]) and np.array_equal(preview[0, -1], turbo[0])
    fixed = video.colorize_depth(depth, near=0.5, far=20.0)  # the whole ramp inside the range: no saturation
    assert not np.array_equal(fixed[0, 0], turbo[1]) and not np.array_equal(fixed[0, -1], turbo[0])
    assert not video.colorize_depth(np.zeros((4, 4), np.float32)).any()
