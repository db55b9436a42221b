"""Decode and optical-flow throughput at the default working resolution.

    python benchmarks/decode_flow.py [VIDEO ...]

Without arguments it measures the bundled example and, where ../shared/data exists, the shared
sequences encoded to mp4 in a temporary folder. Prints a table: decode frames/s (full
resolution, and with the resize to the working resolution), and DIS flow pairs/s (forward and
backward plus the consistency mask, i.e. what `flowcam poses` computes per keyframe pair) for
each preset, with the mean end-point error against the synthetic ground truth.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flowcam_cli import flow, video
from flowcam_cli.keyframes import working_size_for
from flowcam_cli.training import synthetic

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def encode_sequence(folder: Path, out: Path, fps: float = 10.0) -> Path:
    frames = (f.image for f in video.FrameSource(folder / "frames").frames())
    video.write_video(out, frames, fps)
    return out


def decode_rate(path: Path, resize: bool) -> tuple[float, int, tuple[int, int]]:
    source = video.FrameSource(path)
    size = working_size_for(source.info.width, source.info.height, None)
    start = time.perf_counter()
    count = 0
    for frame in source.frames():
        if resize:
            video.resize(frame.image, size)
        count += 1
    return count / (time.perf_counter() - start), count, size


def flow_rate(path: Path, preset: str, pairs: int = 20) -> float:
    source = video.FrameSource(path)
    size = working_size_for(source.info.width, source.info.height, None)
    images = []
    for frame in source.frames():
        images.append(video.resize(frame.image, size))
        if len(images) > pairs:
            break
    estimator = flow.DISFlow(preset)
    start = time.perf_counter()
    flow.pair_flows(images, estimator)
    return (len(images) - 1) / (time.perf_counter() - start)


def synthetic_epe(preset: str) -> float:
    seq = synthetic.render_sequence("orbit", "room", n_frames=4, width=384, height=288, seed=2)
    sys.path.insert(0, str(REPO / "tests"))
    from test_flow import _ground_truth_flow

    gt, visible = _ground_truth_flow(seq, 0, 3)
    estimate = flow.DISFlow(preset)(seq.images[0], seq.images[3])
    return float(np.sqrt(((estimate - gt) ** 2).sum(-1))[visible].mean())


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("videos", nargs="*", type=Path,
                        help="videos to measure (default: the bundled example and the shared sequences)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        videos = list(args.videos) or [REPO / "examples" / "orbit_room.mp4"]
        if not args.videos and SHARED.is_dir():
            for name in sorted(p.name for p in SHARED.iterdir() if (p / "frames").is_dir()):
                videos.append(encode_sequence(SHARED / name, Path(tmp) / f"{name}.mp4"))
        print("working resolution: the default of flowcam poses (about 640x480 pixels)")
        print(f"{'video':<34} {'frames':>6} {'size':>10} {'decode fps':>10} {'+resize':>8}  "
              + "  ".join(f"{p + ' pairs/s':>17}" for p in flow.DIS_PRESETS))
        for path in videos:
            full, count, _ = decode_rate(path, False)
            resized, _, size = decode_rate(path, True)
            rates = [flow_rate(path, p) for p in flow.DIS_PRESETS]
            print(f"{path.name:<34} {count:>6} {size[0]:>4}x{size[1]:<5} {full:>10.0f} {resized:>8.0f}  "
                  + "  ".join(f"{r:>17.1f}" for r in rates))
        print()
        print("flow accuracy on a synthetic orbit pair (3 frames apart, 384x288, visible pixels):")
        for preset in flow.DIS_PRESETS:
            print(f"  DIS {preset:<10} mean end-point error {synthetic_epe(preset):.3f} px")


if __name__ == "__main__":
    main(sys.argv[1:])
