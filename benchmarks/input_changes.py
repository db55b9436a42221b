"""What a video's own changes do to the poses: exposure that drifts or jumps, bars around the picture, a cut.

    python benchmarks/input_changes.py [--sequences NAME ...] [--changes clean exposure-drift ...] [--work W]

For every sequence (default: kitti06 and ingp_fox from ../shared/data; any folder with frames/,
gt_poses.txt and intrinsics.txt also works) it writes its frames changed in each way into the
scratch folder, runs `flowcam poses` on them with the true intrinsics (shifted by the bars), and
prints per change the keyframes, where the keyframe choice found the picture, the ATE in % of the
ground-truth path (Sim(3)-aligned, as ../shared/tools/trajeval.py does), the verdict and the time:

- clean: the frames as they are;
- exposure-drift: a gain of 1 + 0.35 sin(2 pi t / T) in linear light (auto-exposure that follows the scene);
- exposure-step: a gain of 0.6 in linear light from the middle frame on (an exposure jump);
- letterbox: black bars of 16 % of the height above and below;
- pillarbox: black bars left and right to a 16:9 frame (a portrait or 4:3 picture; a wider picture
  gets bars of 1/8 of its width each side);
- cut: the frames, then a cut to another shot (the first frames of CUT_TO, or of CUT_TO_ELSE for
  CUT_TO itself, as many, resized to the same size and numbered from CUT_NUMBER on), run without
  intrinsics (the two shots' cameras differ); it also prints the models the result came apart
  into and the starts the reconstruction ran, and scores the model holding most of the
  sequence's own frames.

One run each: bundle adjustment varies from run to run by a few per cent of the ATE on these
sequences, so compare a change with the clean run beside it (benchmarks/README.md "A video's own changes").
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from common import SHARED, Rows, run_child, work_folder
from compare_colmap import read_intrinsics

CHANGES = ("clean", "exposure-drift", "exposure-step", "letterbox", "pillarbox", "cut")
CUT_TO, CUT_TO_ELSE = "7scenes_redkitchen_f0000-0299", "kitti06_f0000-0050"  # the second shot of `cut`
CUT_NUMBER = 1_000_000  # its frames' numbers start here (none in the first shot's ground truth)
LETTERBOX_SHARE = 0.16  # of the height, each bar
DRIFT_GAIN, STEP_GAIN = 0.35, 0.6


def gain(change: str, index: int, count: int) -> float:
    if change == "exposure-drift":
        return 1 + DRIFT_GAIN * float(np.sin(2 * np.pi * index / count))
    if change == "exposure-step":
        return 1.0 if index < count // 2 else STEP_GAIN
    return 1.0


def bars(change: str, width: int, height: int) -> tuple[int, int]:
    """(left and right, top and bottom) bar widths in pixels."""
    if change == "letterbox":
        return 0, round(LETTERBOX_SHARE * height)
    if change == "pillarbox":
        wide = round(16 * height / 9)
        return ((wide - width) // 2 if wide > width else round(width / 8)), 0
    return 0, 0


def changed_sequence(seq_dir: Path, change: str, folder: Path) -> tuple[Path, tuple[float, float, float, float]]:
    """The frames of `seq_dir` changed, in folder/frames (written once), and the intrinsics for them."""
    import cv2

    fx, fy, cx, cy, width, height = read_intrinsics(seq_dir)
    side, top = bars(change, width, height)
    frames = folder / "frames"
    files = sorted(p for p in (seq_dir / "frames").iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not (folder / "done").exists():
        frames.mkdir(parents=True, exist_ok=True)
        for i, path in enumerate(files):
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            g = gain(change, i, len(files))
            if g != 1.0:  # in linear light (sRGB about gamma 2.2)
                image = np.clip(255 * ((image / 255.0) ** 2.2 * g) ** (1 / 2.2) + 0.5, 0, 255).astype(np.uint8)
            pad = ((top, top), (side, side)) + ((0, 0),) * (image.ndim - 2)
            cv2.imwrite(str(frames / f"{path.stem}.png"), np.pad(image, pad))
        if change == "cut":
            other = SHARED / (CUT_TO if seq_dir.name != CUT_TO else CUT_TO_ELSE)
            shot = sorted(p for p in (other / "frames").iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
            for k, path in enumerate(shot[:len(files)]):
                image = cv2.resize(cv2.imread(str(path)), (width, height), interpolation=cv2.INTER_AREA)
                cv2.imwrite(str(frames / f"{CUT_NUMBER + k}.png"), image)
        (folder / "done").touch()
    return frames, (fx, fy, cx + side, cy + top)


def measure(seq_dir: Path, change: str, work: Path) -> dict:
    from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory

    frames, k = changed_sequence(seq_dir, change, work / "inputs" / seq_dir.name / change)
    out = work / "runs" / seq_dir.name / change
    cmd = [sys.executable, "-m", "flowcam_cli", "poses", str(frames), "--out", str(out), "--overwrite", "--quiet"]
    if change != "cut":
        cmd += ["--intrinsics", ",".join(f"{v:.6f}" for v in k)]
    child = run_child(cmd, stderr=subprocess.PIPE, text=True)
    if child["rc"] != 0:
        return {"sequence": seq_dir.name, "change": change, "error": child["stderr"][-500:]}
    summary = json.loads((out / "summary.json").read_text())
    truth = read_trajectory(seq_dir)
    row = {"sequence": seq_dir.name, "change": change, "keyframes": len(summary["keyframes"]["indices"]),
           "picture": summary["keyframes"].get("picture"), "verdict": summary["verdict"]["overall"],
           "seconds": round(child["wall_s"], 1), "reconstruction_s": summary["timings_s"]["reconstruction"]}
    estimate = read_trajectory(out)
    if change == "cut":  # the model holding most of the first shot's frames
        from flowcam_cli.colmap import read_world_from_cam
        from flowcam_cli.evaluation import result_frame_numbers

        models = [read_world_from_cam(out / m["folder"], result_frame_numbers(out)) for m in summary["models"]]
        estimate = max(models, key=lambda m: len(set(m) & set(truth)))
        row |= {"models": [len(m) for m in models], "starts": list(summary["refinement"]["starts"])}
    return row | {"ate_pct": evaluate_trajectory(estimate, truth)["ate_pct_path"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=["kitti06_f0000-0050", "ingp_fox"],
                        help="names in ../shared/data, or folders with frames/, gt_poses.txt and intrinsics.txt")
    parser.add_argument("--changes", nargs="+", default=list(CHANGES), choices=CHANGES)
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (kept); default a temporary one")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args(argv)
    work, rows = work_folder(args.work, "flowcam-input-changes-"), Rows(args.json)
    folders = [Path(n) if Path(n).is_dir() else SHARED / n for n in args.sequences]
    missing = [str(f) for f in folders if not (f / "frames").is_dir()]
    if missing:
        print(f"no frames/ in {', '.join(missing)}", file=sys.stderr)
        return 1
    for folder in folders:
        for change in args.changes:
            rows.add(measure(folder, change, work))
    print("\n| sequence | change | keyframes | picture (x0, y0, x1, y1) | ATE % of path | verdict | s (reconstruction) "
          "| models, starts (cut) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['sequence']} | {r['change']} | error: {r['error'].splitlines()[-1] if r['error'] else ''} |")
            continue
        cut = f"{r['models']}, {' '.join(r['starts'])}" if "models" in r else "–"
        print(f"| {r['sequence']} | {r['change']} | {r['keyframes']} | {r['picture'] or '–'} | {r['ate_pct']:.4f} "
              f"| {r['verdict']} | {r['seconds']} ({r['reconstruction_s']}) | {cut} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
