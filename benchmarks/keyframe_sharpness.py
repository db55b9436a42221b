"""How sharp the dynamic skip's keyframes are, with and without a sharpness window.

    python benchmarks/keyframe_sharpness.py [--sequences NAME ...] [--windows 0.25:1.2 0.5:1.2 ...]

For every sequence (default: the real ones in ../shared/data; any folder with frames/ also works)
it runs the keyframe choice alone (`keyframes.choose_keyframes` on the frames' thumbnails, the
default flow target rule) with the target alone and with each WINDOW:MARGIN
(`KeyframeOptions.sharpness_window`, `sharper_by`), and prints per setting the keyframes, how many
differ from the target alone's, their median sharpness (the variance of the Laplacian at
`keyframes.SHARPNESS_LONG_SIDE`, against all frames') and the share of keyframes under 0.7 of the
sharpest frame within two of them (blurry against their neighbours). No ATE: the choice alone, in
seconds a sequence (benchmarks/README.md "Sharper keyframes").
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from compare_colmap import SHARED


def measure(folder: Path) -> tuple[list[np.ndarray], np.ndarray]:
    """The frames' thumbnails and sharpness, read and sized as `keyframes.decode_keyframes` does."""
    from flowcam_cli import video
    from flowcam_cli.keyframes import SHARPNESS_LONG_SIDE, THUMBNAIL_LONG_SIDE, sharpness

    source = video.FrameSource(folder / "frames")
    width, height = source.info.width, source.info.height
    thumb_size = video.working_size(width, height, THUMBNAIL_LONG_SIDE)
    sharp_size = video.working_size(width, height, SHARPNESS_LONG_SIDE)
    thumbs, sharp = [], []
    for frame in source.frames():
        thumbs.append(video.to_gray(video.resize(frame.image, thumb_size)))
        sharp.append(sharpness(video.to_gray(video.resize(frame.image, sharp_size))))
    return thumbs, np.array(sharp)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=None, help="names in ../shared/data, or folders")
    parser.add_argument("--windows", nargs="+", default=["0.25:1.2", "0.5:1.2", "0.5:1.0"],
                        help="WINDOW:MARGIN settings (sharpness_window:sharper_by)")
    args = parser.parse_args(argv)
    from flowcam_cli.keyframes import FINER_TARGET_FRACTION, choose_keyframes

    names = args.sequences or (sorted(p.name for p in SHARED.iterdir() if (p / "frames").is_dir()
                                      and not p.name.startswith("euroc")) if SHARED.is_dir() else [])
    if not names:
        print(f"no sequences (looked in {SHARED})", file=sys.stderr)
        return 1
    print("| sequence | setting | keyframes | changed | median sharpness (all frames) | blurry against ±2 |")
    print("|---|---|---|---|---|---|")
    for name in names:
        folder = Path(name) if Path(name).is_dir() else SHARED / name
        thumbs, sharp = measure(folder)
        diagonal = math.hypot(thumbs[0].shape[1], thumbs[0].shape[0])

        def choose(window: float, margin: float) -> list[int]:
            return choose_keyframes(lambda: iter(thumbs), len(thumbs), diagonal, finer_fraction=FINER_TARGET_FRACTION,
                                    sharpness=list(sharp), sharpness_window=window, sharper_by=margin).positions

        alone = choose(0.0, 1.0)
        for setting in ["target alone"] + args.windows:
            chosen = alone if setting == "target alone" else choose(*map(float, setting.split(":")))
            blurry = np.mean([sharp[i] < 0.7 * sharp[max(0, i - 2):i + 3].max() for i in chosen])
            print(f"| {folder.name} | {setting} | {len(chosen)} | {len(set(chosen) - set(alone))} | "
                  f"{np.median(sharp[chosen]):.0f} ({np.median(sharp):.0f}) | {100 * blurry:.0f} % |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
