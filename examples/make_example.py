"""Generate the bundled example video `examples/orbit_room.mp4` (synthetic, exact ground truth).

The committed file was generated from the repository root with

    python examples/make_example.py

i.e. with the defaults: kind "orbit", scene "room", seed 3, 75 frames at 15 fps (5 s), 320x240,
60 degrees horizontal field of view, 2x2 supersampling, written with OpenCV's `mp4v` fourcc
(`flowcam_cli.synthetic.render_sequence` + `write_sequence`). Rendering is deterministic, so the
same command gives the same frames (the mp4 encoder may differ between OpenCV builds).

To get the ground truth for it (frames/, depth/, gt_poses.txt, intrinsics.txt, frame_map.txt,
in the layout of the shared test sequences), add `--with-gt DIR`:

    python examples/make_example.py --with-gt /tmp/orbit_room_gt
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

from flowcam_cli.training import synthetic

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE / "orbit_room.mp4", help="the mp4 to write")
    parser.add_argument("--with-gt", type=Path, default=None, metavar="DIR",
                        help="also write the full ground-truth layout (frames, depth, poses) to DIR")
    parser.add_argument("--kind", default="orbit", choices=synthetic.TRAJECTORY_KINDS)
    parser.add_argument("--scene", default="room", choices=synthetic.SCENE_KINDS)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--frames", type=int, default=75)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--fov", type=float, default=60.0, help="horizontal field of view, degrees")
    parser.add_argument("--fps", type=float, default=15.0)
    parser.add_argument("--supersample", type=int, default=2, help="s x s colour samples per pixel")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    seq = synthetic.render_sequence(
        args.kind, args.scene, n_frames=args.frames, width=args.width, height=args.height, fov_deg=args.fov,
        seed=args.seed, fps=args.fps, supersample=args.supersample,
    )
    print(f"rendered {args.frames} frames {args.width}x{args.height} ({args.kind}/{args.scene}, seed {args.seed}) "
          f"in {time.perf_counter() - start:.1f} s")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        synthetic.write_sequence(seq, tmp, video=True, video_name="video.mp4")
        shutil.move(str(Path(tmp) / "video.mp4"), args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB, {args.frames} frames at {args.fps:g} fps, mp4v)")

    if args.with_gt is not None:
        synthetic.write_sequence(seq, args.with_gt, video=True, video_name=args.out.name)
        print(f"wrote ground truth to {args.with_gt}: frames/, depth/, gt_poses.txt, intrinsics.txt, "
              f"frame_map.txt, SOURCE.md, {args.out.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
