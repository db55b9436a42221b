"""Keyframes by the dynamic frame skip: even spacing for even motion, static detection."""

from __future__ import annotations

import numpy as np
import pytest

from flowcam_cli import video
from flowcam_cli.arrays import DiskArray
from flowcam_cli.bars import crop_inside, picture_box
from flowcam_cli.errors import ConfigError, InputError
from flowcam_cli.keyframes import (
    KeyframeOptions,
    KeyframeSet,
    choose_keyframes,
    decode_keyframes,
    select_keyframes,
    window_starts,
    working_size_for,
)
from flowcam_cli.progress import Reporter

from conftest import sliding_frames, texture, write_video


def grays(frames):
    return [video.to_gray(f) for f in frames]


def test_constant_motion_gives_evenly_spaced_keyframes():
    # 96x72: diagonal 120 px; target 3 % = 3.6 px; 2 px/frame → every 2nd frame (4 px)
    choice = select_keyframes(grays(sliding_frames(21, 2.0)), target_fraction=0.03)
    assert choice.method == "dynamic" and not choice.static
    assert choice.positions == list(range(0, 21, 2))
    assert np.allclose(np.array(choice.motion_fraction) * 120, 4.0, atol=0.3)


def test_faster_motion_gives_denser_keyframes_in_the_same_video():
    # one texture strip: 16 frames at 1 px per frame, then 16 at 4 px per frame
    strip = sliding_frames(16 + 16 * 4, 1.0, seed=3)
    slow = strip[:16]
    fast = [strip[15 + 4 * k] for k in range(1, 17)]
    choice = select_keyframes(grays(slow + fast), target_fraction=0.05)  # 6 px target
    gaps = np.diff(choice.positions)
    assert set(gaps[:2]) == {6}  # slow part: 6 frames of 1 px
    assert set(gaps[-4:]) <= {1, 2}  # fast part: 4 px per frame → every frame or two
    assert choice.positions[-1] == 31  # the tail is kept


def test_the_finer_target_is_kept_only_where_it_takes_at_most_half_the_frames():
    # 96x72: diagonal 120 px; 2 % = 2.4 px, 3 % = 3.6 px
    slow = grays(sliding_frames(31, 0.8))  # 2.4 px every 3rd frame: a third of the frames
    fine = select_keyframes(slow, target_fraction=0.03, finer_fraction=0.02)
    assert fine.target_fraction == 0.02
    assert fine.positions == select_keyframes(slow, target_fraction=0.02).positions
    assert len(fine.positions) > len(select_keyframes(slow, target_fraction=0.03).positions)
    fast = grays(sliding_frames(21, 2.0))  # 2 % would keep nearly every frame: 3 % instead
    assert len(select_keyframes(fast, target_fraction=0.02).positions) > 21 / 2
    coarse = select_keyframes(fast, target_fraction=0.03, finer_fraction=0.02)
    assert coarse.target_fraction == 0.03 and coarse.positions == list(range(0, 21, 2))
    assert len(select_keyframes(slow, target_fraction=0.03, finer_fraction=0.02, max_frames=6).positions) <= 6


def _rays(width: int, height: int, focal: float) -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    centre = np.array([(width - 1) / 2, (height - 1) / 2])
    return np.stack([(x - centre[0]) / focal, (y - centre[1]) / focal, np.ones_like(x)], -1), np.stack([x, y], -1)


def test_parallax_is_the_flow_a_rotation_of_the_camera_does_not_explain():
    """A turning camera moves every pixel without parallax (none left once the rotation fitted
    to the bearings is taken out); a sideways step in front of two depths keeps its parallax."""
    from flowcam_cli.keyframes import GUESSED_FOCAL, _Displacement, rotation_between

    width, height = 160, 120
    focal = GUESSED_FOCAL * width
    rays, pixels = _rays(width, height, focal)
    a, b = np.radians(6.0), np.radians(2.0)
    turn = (np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            @ np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]]))
    centre = [(width - 1) / 2, (height - 1) / 2]
    turned = rays @ turn.T
    moved = _Displacement()
    moved.field = (focal * turned[..., :2] / turned[..., 2:] + centre - pixels).astype(np.float32)
    assert moved.magnitude() > 10 and moved.parallax() < 0.02 * moved.magnitude()
    depth = np.where(pixels[..., 0] < width / 2, 2.0, 6.0)[..., None]
    stepped = focal * (rays[..., :2] * depth - [0.2, 0.0]) / depth + centre
    moved.field = (stepped - pixels).astype(np.float32)
    assert moved.parallax() > 0.3 * moved.magnitude()
    bearings = rays.reshape(-1, 3) / np.linalg.norm(rays.reshape(-1, 3), axis=1, keepdims=True)
    assert np.allclose(rotation_between(bearings, bearings @ turn.T), turn, atol=1e-9)


def test_rotation_compensated_keyframes_wait_for_parallax_up_to_the_flow_cap():
    """Sliding frames (every pixel moved alike, as a turn moves them, no parallax): the plain
    skip takes every second frame, the compensated one waits until all the flow reaches
    MAX_FLOW_TIMES the target."""
    from flowcam_cli.keyframes import MAX_FLOW_TIMES

    frames = grays(sliding_frames(41, 2.0))  # 96x72: target 3.6 px, cap 14.4 px
    plain = select_keyframes(frames, target_fraction=0.03)
    compensated = select_keyframes(frames, target_fraction=0.03, rotation_compensated=True)
    assert plain.positions == list(range(0, 41, 2))
    gaps = np.diff(compensated.positions)[:-1]  # (the tail apart)
    assert set(gaps) <= {6, 7, 8} and 6 <= len(compensated.positions) <= 8
    assert all(m * 120 <= MAX_FLOW_TIMES * 3.6 + 2.5 for m in compensated.motion_fraction)
    halved = select_keyframes(frames, target_fraction=0.03, rotation_compensated=True, max_flow_times=2.0)
    assert set(np.diff(halved.positions)[:-1]) <= {3, 4}


def test_a_sharper_frame_near_the_target_is_the_keyframe():
    """1 px a frame and a 10 px target: every 10th frame; with a sharpness window of 0.25 the
    keyframe is the sharpest of the frames at 7.5-12.5 px from the last where it is sharp enough
    (frame 8 here, then counting from it), the target's own pick otherwise; all equal, or no
    window, the plain choice."""
    from flowcam_cli.keyframes import DynamicSkip

    def choose(sharpness, window=0.25, sharper_by=1.2):
        skip = DynamicSkip(10.0, lambda a, b: np.tile(np.float32([1.0, 0.0]), (8, 8, 1)), sharpness=sharpness,
                           window=window, sharper_by=sharper_by)
        for _ in range(41):
            skip.push(np.zeros((8, 8), np.uint8))
        return skip.finish()[0]

    flat = [1.0] * 41
    assert choose(flat) == choose(None) == choose(flat, window=0) == [0, 10, 20, 30, 40]
    sharp = flat.copy()
    sharp[8] = 2.0  # 8 px from frame 0: within the window
    sharp[13] = 2.0  # 13 px from frame 0, 5 from frame 8: outside both windows
    sharp[21] = 1.1  # 13 from 8: outside; and not sharper by 1.2 anyway
    assert choose(sharp) == [0, 8, 18, 28, 38]  # (the tail, 2 px from 38, is below TAIL_FRACTION)
    assert choose(sharp, window=0) == [0, 10, 20, 30, 40]
    sharp[19] = 1.3  # 11 px from frame 8: within the window and 1.3 times as sharp as frame 18
    assert choose(sharp) == [0, 8, 19, 29, 39]

    # 12 px, then the camera stops: the choice still comes, SHARPNESS_FRAMES / 2 frames after the
    # target was reached, and never holds more than SHARPNESS_FRAMES steps
    from flowcam_cli.keyframes import SHARPNESS_FRAMES

    skip = DynamicSkip(10.0, lambda a, b: np.tile(np.float32([1.0 if b[0, 0] <= 12 else 0.0, 0.0]), (8, 8, 1)),
                       sharpness=[1.0] * 300, window=0.5, sharper_by=1.2)
    held = 0
    for i in range(300):
        skip.push(np.full((8, 8), min(i, 255), np.uint8))
        held = max(held, len(skip._history))
        if i == 10 + SHARPNESS_FRAMES // 2:
            assert skip.selected == [0, 10]
    assert skip.finish()[0] == [0, 10] and held <= SHARPNESS_FRAMES


def test_stride_and_max_frames():
    frames = grays(sliding_frames(20, 2.0))
    assert select_keyframes(frames, stride=6).positions == [0, 6, 12, 18, 19]
    limited = select_keyframes(frames, target_fraction=0.02, max_frames=5)
    assert 3 <= len(limited.positions) <= 5
    assert limited.positions[0] == 0 and limited.positions[-1] == 19  # first and last kept
    assert limited.positions == sorted(set(limited.positions))


def test_deterministic():
    frames = grays(sliding_frames(15, 1.7))
    assert select_keyframes(frames).positions == select_keyframes(frames).positions


def test_static_video_is_detected():
    rng = np.random.default_rng(0)
    base = texture(72, 96).astype(int)
    frames = [np.clip(base + rng.integers(-2, 3, base.shape), 0, 255).astype(np.uint8) for _ in range(12)]
    choice = select_keyframes(grays(frames))
    assert choice.static
    assert "does not move" in choice.warnings[0]
    moving = select_keyframes(grays(sliding_frames(12, 2.0)))
    assert not moving.static


def test_bad_options():
    frames = grays(sliding_frames(5, 1.0))
    with pytest.raises(ConfigError):
        select_keyframes(frames, target_fraction=0.9)
    with pytest.raises(ConfigError):
        select_keyframes(frames[:1])


def test_decode_keyframes_reports_source_frame_numbers(tmp_path):
    path = write_video(tmp_path / "clip.mp4", sliding_frames(30, 2.0), fps=10)
    options = KeyframeOptions(start="4", end="26", resolution=64)
    keyframes = decode_keyframes(video.FrameSource(path), options, tmp_path, Reporter())
    assert keyframes.frames_in_range == 22
    assert keyframes.indices[0] == 4 and keyframes.indices[-1] == 25
    assert keyframes.indices == sorted(keyframes.indices)
    assert keyframes.images.shape[1:] == (48, 64, 3)  # 96x72 scaled to a long side of 64
    assert keyframes.timestamps[0] == pytest.approx(0.4)
    again = KeyframeSet.load(tmp_path)  # the stage's result reads back as it was
    assert again.indices == keyframes.indices and np.array_equal(again.images[:], keyframes.images[:])


def test_decode_keyframes_takes_the_sharp_frames_near_the_target_when_asked(tmp_path):
    """Every frame but each third blurred: the target alone (6 px at 2 px a frame) takes frames
    0, 3, 6, ... (all blurred); with the sharpness window frame 4, the sharp one beside 3, and from
    there the target alone lands on sharp frames: one keyframe in the record taken for its sharpness."""
    import cv2

    from conftest import write_folder

    frames = [f if i % 3 == 1 else cv2.blur(f, (7, 7)) for i, f in enumerate(sliding_frames(31, 2.0))]
    folder = write_folder(tmp_path / "frames", frames)
    plain = decode_keyframes(video.FrameSource(folder), KeyframeOptions(flow_target=0.05), tmp_path / "a",
                             Reporter())
    sharp = decode_keyframes(video.FrameSource(folder), KeyframeOptions(flow_target=0.05, sharpness_window=0.5),
                             tmp_path / "b", Reporter())
    assert plain.indices[:5] == [0, 3, 6, 9, 12] and plain.choice["sharper_keyframes"] == 0
    inner = sharp.indices[1:-1]
    assert len(inner) >= 6 and all(i % 3 == 1 for i in inner)
    assert inner[0] == 4 and sharp.choice["sharper_keyframes"] == 1


def test_the_picture_is_what_lies_inside_edge_rows_and_columns_that_never_change():
    spans = np.array([0, 2, 8, 40, 3, 60, 9, 1])  # per row: the grey range over its pixels in every frame
    assert picture_box(spans, np.full(10, 50)) == (0, 3, 10, 7)  # a uniform row inside the picture stays
    assert picture_box(np.full(6, 50), spans) == (3, 0, 7, 6)
    assert picture_box(np.full(6, 50), np.full(4, 50)) == (0, 0, 4, 6)  # no bars
    assert picture_box(np.r_[np.zeros(9), 50, np.zeros(10)], np.full(4, 50)) == (0, 0, 4, 20)  # hardly varies: all


@pytest.mark.parametrize("bars", ["letterbox", "pillarbox"])
def test_bars_around_the_picture_do_not_thin_the_keyframes(tmp_path, bars):
    """Black bars neither move nor have flow: the keyframes are chosen by the motion inside the
    picture, as without the bars (with the bars in the mean flow and the diagonal they were not),
    and the run says where the picture is."""
    from conftest import write_folder

    frames = sliding_frames(40, 1.0)
    pad = ((30, 30), (0, 0), (0, 0)) if bars == "letterbox" else ((0, 0), (30, 30), (0, 0))
    plain = decode_keyframes(video.FrameSource(write_folder(tmp_path / "plain", frames)), KeyframeOptions(),
                             tmp_path / "a", Reporter())
    barred = decode_keyframes(video.FrameSource(write_folder(tmp_path / "bars", [np.pad(f, pad) for f in frames])),
                              KeyframeOptions(), tmp_path / "b", Reporter())
    assert plain.choice["picture"] is None and len(plain.indices) >= 6
    assert barred.indices == plain.indices
    x0, y0, x1, y1 = barred.choice["picture"]
    if bars == "letterbox":
        assert (x0, x1) == (0, 96) and 28 <= y0 <= 32 and 100 <= y1 <= 104
    else:
        assert (y0, y1) == (0, 72) and 28 <= x0 <= 32 and 124 <= x1 <= 128
    # cropped to the picture (found exactly: the thumbnails are the frames' size), the keyframes are
    # the unbarred clip's, pixel for pixel
    assert barred.crop == [pad[1][0], pad[0][0], pad[1][0] + 96, pad[0][0] + 72]
    assert barred.working_size == plain.working_size and barred.working_picture() is None
    assert all(np.array_equal(barred.images[k], plain.images[k]) for k in range(len(plain)))
    assert any("cropped to" in w for w in barred.warnings)
    kept = decode_keyframes(video.FrameSource(tmp_path / "bars"), KeyframeOptions(keep_bars=True), tmp_path / "c",
                            Reporter())
    assert kept.indices == plain.indices and kept.crop is None and kept.working_picture() is not None
    assert kept.images[0].shape[:2] != plain.images[0].shape[:2]
    assert any("crop=" in w for w in kept.warnings)


def test_a_picture_in_wide_bars_gets_the_keyframes_of_a_video_of_its_crop(tmp_path):
    """Bars that leave the picture a small part of the thumbnails (a portrait video in a wide
    frame): the choice reads thumbnails of the crop in a second pass, so the keyframes and their
    images are those of the video cropped as flowcam crops it."""
    from conftest import write_folder

    frames = sliding_frames(40, 1.0)
    barred = decode_keyframes(video.FrameSource(write_folder(tmp_path / "bars", [np.pad(f, ((0, 0), (80, 80), (0, 0)))
                                                                               for f in frames])),
                              KeyframeOptions(), tmp_path / "b", Reporter())
    x0, y0, x1, y1 = barred.crop
    assert y0 == 0 and y1 == 72 and 80 < x0 < 85 and 171 < x1 < 176  # inside the picture, a pixel or two in
    crop = write_folder(tmp_path / "crop", [f[:, x0 - 80:x1 - 80] for f in frames])
    cropped = decode_keyframes(video.FrameSource(crop), KeyframeOptions(), tmp_path / "c", Reporter())
    assert barred.indices == cropped.indices and len(barred) >= 6
    assert barred.choice["motion_fraction"] == cropped.choice["motion_fraction"]  # measured on the same thumbnails
    assert all(np.array_equal(barred.images[k], cropped.images[k]) for k in range(len(barred)))
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == sorted(p.name for p in (tmp_path / "c").iterdir())


def test_a_crop_inside_downscaled_thumbnails_holds_only_the_picture():
    """Thumbnails a quarter of the source's size: the box's edges are known to a thumbnail pixel,
    so the crop moves in by one (and a source pixel for the resize's blend); no bar pixel is kept."""
    assert crop_inside((0, 10, 40, 30), (40, 40), (160, 160)) == [0, 45, 160, 115]
    assert crop_inside((0, 10, 40, 30), (40, 40), (40, 40)) == [0, 10, 40, 30]  # the thumbnails at the source's size
    for top in range(36, 44):  # the picture's true top edge anywhere between thumbnail rows 9 and 11
        rows = np.r_[np.zeros(top), np.full(120 - top, 200.0), np.zeros(40)]
        thumb = rows.reshape(40, 4).mean(1)  # a block mean, as the thumbnails' area resize
        spans = np.where(thumb > 8, 50, 0)
        y0, y1 = picture_box(spans, np.full(40, 50))[1::2]
        crop = crop_inside((0, y0, 40, y1), (40, 40), (160, 160))
        assert top <= crop[1] and crop[3] <= 120


def test_streaming_choice_matches_the_choice_over_all_thumbnails(tmp_path):
    """The dynamic skip sees one thumbnail at a time: feeding it from disk (as the stage does)
    or from a list gives the same keyframes."""
    frames = grays(sliding_frames(40, 1.3, seed=2))
    in_memory = select_keyframes(frames, target_fraction=0.03)
    thumbs = DiskArray.create(tmp_path / "t.npy", (0, *frames[0].shape), np.uint8, growable=True)
    for f in frames:
        thumbs.append(f)
    streamed = choose_keyframes(lambda: (thumbs[i] for i in range(len(thumbs))), len(frames),
                                float(np.hypot(96, 72)), target_fraction=0.03)
    assert streamed.positions == in_memory.positions


def test_blank_frames_are_left_out_and_a_blank_video_is_refused(tmp_path):
    moving = sliding_frames(20, 2.0)
    black = np.zeros_like(moving[0])
    path = write_video(tmp_path / "fade.mp4", moving[:10] + [black] * 4 + moving[10:], fps=10)
    keyframes = decode_keyframes(video.FrameSource(path), KeyframeOptions(resolution=64), tmp_path / "a", Reporter())
    assert keyframes.blank_frames == [10, 11, 12, 13]
    assert not set(keyframes.indices) & {10, 11, 12, 13}
    assert any("blank" in w for w in keyframes.warnings)
    blank = write_video(tmp_path / "black.mp4", [black] * 12, fps=10)
    with pytest.raises(InputError, match="blank"):
        decode_keyframes(video.FrameSource(blank), KeyframeOptions(), tmp_path / "b", Reporter())


@pytest.mark.parametrize("size,expected", [
    ((1920, 1080), (739, 416)),  # 16:9: the pixels of 640x480, not a 640 px long side
    ((1241, 376), (1007, 305)),  # KITTI: a 640 px long side would keep 40 % of those pixels
    ((1080, 1920), (416, 739)),  # portrait
    ((640, 480), (640, 480)),
    ((320, 240), (640, 480)),  # small inputs are enlarged: DIS tracks better on them
    ((96, 72), (192, 144)),  # ... at most 2x
])
def test_default_working_size_keeps_about_640x480_pixels(size, expected):
    assert working_size_for(*size, None) == expected
    assert working_size_for(1920, 1080, 640) == (640, 360)  # an explicit long side wins
    assert working_size_for(320, 240, 640) == (320, 240)  # ... and never upscales


def test_window_starts_cover_every_keyframe_with_overlap():
    for frames in (3, 15, 16, 27, 40, 100):
        starts = window_starts(frames, 15, 3)
        covered = set()
        for a, b in zip(starts, starts[1:]):
            assert a + 15 - b >= 3  # shared keyframes
        for s in starts:
            covered |= set(range(s, min(s + 15, frames)))
        assert covered == set(range(frames))
    with pytest.raises(ConfigError):
        window_starts(20, 5, 1)
