"""`--frames all` against the keyframe run: registered share, ATE over every frame, time.

    python benchmarks/all_frames.py [--sequences NAME ...] [--every N] [--runs 3] [--work DIR] [--json F]

For every sequence (default: kitti06, ingp_fox, 7scenes and the synthetic forward and orbit) it
runs `flowcam poses` twice on the same frames, with the true intrinsics, in this process and one
after the other: at its defaults (keyframes only) and with `--frames all` (or `--every N`). It
prints, per sequence, the frames registered, the Sim(3)-aligned ATE (% of the ground-truth path,
`evaluation.evaluate_trajectory`, which agrees with ../shared/tools/trajeval.py) of the keyframe
run over its keyframes, of the all-frames run over every frame and over its keyframes alone, and
both wall times with their ratio (the libraries and the model loaded first, the order of the two
alternating from run to run); with --runs N the median (and range) of N runs each. Beside it,
the ATE over every frame had the frames between the keyframes been interpolated instead (the
all-frames run's keyframe cameras, rotations slerped and centres linear in the frame number): what
registering them is worth, and the yardstick for the ATE over all frames, which weights the path
by frames, not by motion as the keyframes do. Issue 30's
targets: every frame registered, the ATE over all frames within 10 % of the keyframes' own, the
time at most 1.5x the keyframe run. Last, the keyframe result asked again with `--frames all
--resume` (which reuses its stages): its time, and how far its cameras are from the all-frames
run's (largest centre difference, in units of the path's extent).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common import work_folder
from compare_colmap import prepare_sequence

DEFAULT = ["kitti06_f0000-0050", "ingp_fox", "7scenes_redkitchen_f0000-0299", "synthetic_forward", "synthetic_orbit"]


def run(seq: dict, out: Path, flags: dict) -> dict:
    from flowcam_cli.commands.poses import PosesOptions, run_poses
    from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory

    tick = time.perf_counter()
    summary = run_poses(Path(seq["flowcam_input"]), out, PosesOptions.from_flags(
        intrinsics=tuple(seq["K"]), overwrite=True, **flags))
    seconds = time.perf_counter() - tick
    truth = read_trajectory(seq["seq_dir"])
    estimate = read_trajectory(out)
    keyframes = set(summary.keyframes["indices"])
    frames = summary.frames or {}
    return {"seconds": seconds, "ate_pct": evaluate_trajectory(estimate, truth)["ate_pct_path"], "out": str(out),
            "resumed": summary.resumed_stages,
            "ate_pct_keyframes": evaluate_trajectory({i: m for i, m in estimate.items() if i in keyframes},
                                                     truth)["ate_pct_path"],
            "registered": len(estimate), "keyframes": len(keyframes),
            "requested": len(keyframes) + frames.get("requested", 0), "left_out": frames.get("left_out", []),
            "frames_stage_s": summary.timings_s.get("frames"),
            "ate_pct_interpolated": evaluate_trajectory(interpolated(estimate, sorted(keyframes)), truth)["ate_pct_path"]}


def interpolated(estimate: dict, keyframes: list[int]) -> dict:
    """Every frame of `estimate` with its camera interpolated between the keyframes' (before the
    first and after the last: the nearest keyframe's)."""
    import numpy as np

    def log(rotation):
        angle = np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))
        if angle < 1e-9:
            return np.zeros(3)
        axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
        return axis / (2 * np.sin(angle)) * angle

    def exp(vector):
        angle = np.linalg.norm(vector)
        if angle < 1e-12:
            return np.eye(3)
        k = vector / angle
        cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross

    out = {}
    for frame in estimate:
        before = max([k for k in keyframes if k <= frame], default=keyframes[0])
        after = min([k for k in keyframes if k >= frame], default=keyframes[-1])
        t = 0.0 if after == before else (frame - before) / (after - before)
        a, b = estimate[before], estimate[after]
        matrix = np.eye(4)
        matrix[:3, :3] = a[:3, :3] @ exp(t * log(a[:3, :3].T @ b[:3, :3]))
        matrix[:3, 3] = (1 - t) * a[:3, 3] + t * b[:3, 3]
        out[frame] = matrix
    return out


def camera_gap(a: Path, b: Path) -> float:
    """The largest difference of two results' camera centres, in units of the first's extent
    (inf where they hold other frames)."""
    import numpy as np

    from flowcam_cli.evaluation import read_trajectory

    pa, pb = read_trajectory(Path(a)), read_trajectory(Path(b))
    if pa.keys() != pb.keys():
        return float("inf")
    centres = np.array([pa[i][:3, 3] for i in pa])
    extent = float(np.ptp(centres, axis=0).max()) or 1.0
    return max(float(np.abs(pa[i][:3, 3] - pb[i][:3, 3]).max()) for i in pa) / extent


def warm_up() -> None:
    """The libraries imported and the shipped model loaded before the first timed run (which
    would pay for them alone)."""
    from flowcam_cli.runtime import load_model

    load_model(None, "cpu")


def _median(values: list[float]) -> tuple[float, float, float]:
    ordered = sorted(values)
    return ordered[len(ordered) // 2], ordered[0], ordered[-1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sequences", nargs="+", default=DEFAULT)
    parser.add_argument("--every", type=int, default=1, help="every N-th frame instead of all")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    work = work_folder(args.work, "flowcam-all-frames-")
    wanted = {"frames": "all", "every": args.every}
    print("| sequence | keyframe run: registered, ATE % | all frames: registered of asked, ATE % over all "
          "(over its keyframes) | interpolated instead | time keyframes → all (frames stage) | ratio | "
          "asked again with --resume: time (camera gap) |")
    print("|---|---|---|---|---|---|---|")
    results = {}
    for name in args.sequences:
        seq = prepare_sequence(name, work)
        runs = {"keyframes": [], "all": [], "again": []}
        warm_up()
        for n in range(args.runs):  # the order alternates, so neither side gains from what the other left warm
            for label, flags in (("keyframes", {}), ("all", wanted))[::1 if n % 2 == 0 else -1]:
                runs[label].append(run(seq, work / name / f"{label}{n}", flags))
            runs["again"].append(run(seq, work / name / f"keyframes{n}", {**wanted, "resume": True}))
            runs["again"][-1]["camera_gap"] = camera_gap(runs["all"][n]["out"], runs["again"][-1]["out"])
        key, every = runs["keyframes"], runs["all"]
        ate_k, ate_a = _median([r["ate_pct"] for r in key]), _median([r["ate_pct"] for r in every])
        ate_ak = _median([r["ate_pct_keyframes"] for r in every])
        ate_i = _median([r["ate_pct_interpolated"] for r in every])
        time_k, time_a = _median([r["seconds"] for r in key]), _median([r["seconds"] for r in every])
        stage = _median([r["frames_stage_s"] or 0.0 for r in every])
        again = _median([r["seconds"] for r in runs["again"]])
        gap = max(r["camera_gap"] for r in runs["again"])
        spread = (lambda m: f" ({m[1]:.3f}–{m[2]:.3f})" if args.runs > 1 else "")
        print(f"| {name} | {key[0]['registered']}, {ate_k[0]:.3f}{spread(ate_k)} | {every[0]['registered']} of "
              f"{every[0]['requested']}, {ate_a[0]:.3f}{spread(ate_a)} ({ate_ak[0]:.3f}) | {ate_i[0]:.3f} | {time_k[0]:.1f} s → "
              f"{time_a[0]:.1f} s ({stage[0]:.1f} s) | {time_a[0] / time_k[0]:.2f}x | {again[0]:.1f} s ({gap:.1e}) |",
              flush=True)
        results[name] = runs
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
