"""Shared test helpers: small videos and image folders made on the fly with OpenCV."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SHARED_DATA = SHARED / "data"


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A colourful band-limited noise image (height, width, 3) uint8, rich enough for flow."""
    rng = np.random.default_rng(seed)
    out = np.zeros((height, width, 3), np.float32)
    for sigma, weight in ((1.5, 0.35), (4.0, 0.4), (12.0, 0.25)):
        noise = rng.standard_normal((height, width, 3)).astype(np.float32)
        noise = cv2.GaussianBlur(noise, (0, 0), sigma)
        out += weight * noise / (noise.std() + 1e-6)
    return np.clip(128 + 50 * out, 0, 255).astype(np.uint8)


def sliding_frames(n: int, speed_px: float, width: int = 96, height: int = 72, seed: int = 0) -> list[np.ndarray]:
    """n RGB frames of a window sliding right over a texture at `speed_px` per frame
    (so the image content moves left: flow a → b is (-speed, 0) per frame)."""
    big = texture(height, int(width + speed_px * n + 8), seed)
    frames = []
    for i in range(n):
        shift = speed_px * i
        m = np.float32([[1, 0, -shift], [0, 1, 0]])
        frames.append(cv2.warpAffine(big, m, (width, height), flags=cv2.INTER_LINEAR))
    return frames


def write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0, fourcc: str = "mp4v") -> Path:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    assert writer.isOpened(), f"test setup: cannot write {path}"
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def write_folder(folder: Path, frames: list[np.ndarray], pattern: str = "img{:d}.png") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        cv2.imwrite(str(folder / pattern.format(i)), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    return folder


@pytest.fixture
def moving_video(tmp_path) -> Path:
    """A 24-frame mp4 sliding 3 px per frame."""
    return write_video(tmp_path / "moving.mp4", sliding_frames(24, 3.0))


def shared_sequence(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"shared test data {path} is not present")
    return path


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory):
    """A `flowcam poses` result on a small synthetic orbit (128x96), with its ground truth."""
    from flowcam_cli import pipeline
    from flowcam_cli.training import synthetic

    seq = synthetic.render_sequence("orbit", "room", n_frames=30, width=128, height=96, seed=21, motion_scale=1.5)
    folder = tmp_path_factory.mktemp("small_seq")
    synthetic.write_sequence(seq, folder)
    out = tmp_path_factory.mktemp("small_run") / "scene"
    pipeline.run_poses(folder / "video.mp4", out, pipeline.PosesOptions())
    return out, folder, seq
