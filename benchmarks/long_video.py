"""Memory and time against video length: `flowcam poses` on 1 000 to 36 000 frames of 720p.

    python benchmarks/long_video.py [--frames 1000 5000 36000] [--work DIR] [--max-memory 4G]

The video: a slow synthetic orbit (flowcam_cli.training.synthetic, 240 frames rendered at
640x360, enlarged to 1280x720) played forwards and backwards over and over (ping-pong, so the
motion never jumps) up to the longest length asked for, encoded once as mp4v at 30 fps. Each
run reads the first N frames of it (`--end N`) in its own child process; its wall time and
peak resident memory come from os.wait4, its stage times and keyframe count from summary.json.

Prints a table with frames, keyframes, wall time, time per 1 000 frames, peak memory and the
stage times; the issue's targets are a flat peak (36 000 frames under 4 GB) and a time per 1 000
frames constant within 20 %. And whether the result holds: the models written, the keyframes in
sparse/0, the verdict, and sparse/0's ATE against the orbit's true poses (Sim(3)-aligned), as a
percentage of one sweep's path (the ping-pong revisits the same arc, so the whole path's length
would hide the error). Run it on an idle machine. The 36 000-frame run takes over two
hours on 2 cores and 12 GB of disk; --work keeps the video for the next run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from flowcam_cli import video
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.summary import Summary
from flowcam_cli.training import synthetic

from common import Rows, add_output_options, work_folder

BASE_FRAMES = 240
SCENE = dict(kind="orbit", scene="room", seed=31, motion_scale=0.25)


def ping_pong(frames: int):
    """The base frame shown at each of `frames` video frames."""
    period = list(range(BASE_FRAMES)) + list(range(BASE_FRAMES - 2, 0, -1))
    return (period[i % len(period)] for i in range(frames))


def accuracy(out: Path) -> dict:
    """sparse/0's ATE against the true poses, in % of one sweep's path, and its rotation error."""
    truth = synthetic.make_trajectory(synthetic.make_scene(SCENE["scene"], SCENE["seed"]), SCENE["kind"],
                                      n_frames=BASE_FRAMES, motion_scale=SCENE["motion_scale"], seed=SCENE["seed"])
    sweep = float(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1).sum())
    estimate = read_trajectory(out)
    shown = dict(enumerate(ping_pong(max(estimate) + 1)))
    metrics = evaluate_trajectory(estimate, {i: truth[shown[i]] for i in estimate})
    return {"ate_pct_sweep": round(100 * metrics["ate_rmse"] / sweep, 3),
            "rot_err_deg": round(metrics["rot_err_deg_mean"], 3), "sparse0_keyframes": len(estimate)}


def make_video(path: Path, frames: int) -> None:
    seq = synthetic.render_sequence(SCENE["kind"], SCENE["scene"], n_frames=BASE_FRAMES, width=640, height=360,
                                    seed=SCENE["seed"], motion_scale=SCENE["motion_scale"])
    big = [video.resize(im, (1280, 720)) for im in seq.images]
    tmp = path.with_suffix(".tmp.mp4")
    written = video.write_video(tmp, (big[k] for k in ping_pong(frames)), 30.0)
    assert written == frames
    tmp.rename(path)


def run(args: list[str]) -> tuple[float, float, str]:
    tick = time.perf_counter()
    process = subprocess.Popen([sys.executable, "-m", "flowcam_cli", *args], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(process.pid, 0)
    stderr = process.stderr.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"flowcam {' '.join(args)} failed:\n{stderr[-3000:]}")
    return time.perf_counter() - tick, usage.ru_maxrss / 1024, stderr


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[1000, 5000, 36000])
    parser.add_argument("--max-memory", default=None, help="pass --max-memory to every run")
    add_output_options(parser)
    parser.add_argument("--_make", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._make:  # in a child, so that this process stays small: a child's peak memory counts its parent's
        make_video(Path(args._make[0]), int(args._make[1]))
        return
    work = work_folder(args.work, "flowcam-long-")
    longest = max(args.frames)
    clip = work / f"orbit_{longest}.mp4"
    if not clip.exists():
        tick = time.perf_counter()
        subprocess.run([sys.executable, __file__, "--_make", str(clip), str(longest)], check=True)
        print(f"wrote {clip} ({longest} frames, 1280x720) in {time.perf_counter() - tick:.0f} s", flush=True)
    rows = Rows(args.json)
    for frames in sorted(args.frames):
        out = work / f"run_{frames}"
        shutil.rmtree(out, ignore_errors=True)
        extra = ["--max-memory", args.max_memory] if args.max_memory else []
        seconds, peak, _ = run(["poses", str(clip), "--out", str(out), "--end", str(frames), "--quiet", *extra])
        summary = Summary.read(out)
        row = {"frames": frames, "keyframes": summary.frames_total, "seconds": round(seconds, 1),
               "seconds_per_1000_frames": round(1000 * seconds / frames, 1), "peak_mb": round(peak),
               "observations": summary.refinement.details["observations"],
               "observations_before_cap": summary.refinement.details.get("observations_before_cap"),
               "stages_s": summary.timings_s, "output_mb": round(sum(p.stat().st_size for p in out.rglob("*")
                                                                    if p.is_file()) / 2**20),
               "models": len(summary.models), "verdict": summary.overall, **accuracy(out)}
        shutil.rmtree(out / "work", ignore_errors=True)  # keep the exports, free the disk
        rows.add(row)
    print("\n| frames | keyframes | wall time | per 1 000 frames | peak memory | adjusted observations | "
          "decode+keyframes / flow / network / BA / depth+export (s) | models | sparse/0 keyframes | verdict | "
          "ATE % of a sweep | rotation error ° |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        s = r["stages_s"]
        stages = " / ".join(f"{v:.0f}" for v in (s["keyframes"], s["flow"], s["inference"], s["reconstruction"],
                                                 s["depth"] + s["export"]))
        capped = f"{r['observations']}" + (f" of {r['observations_before_cap']}"
                                           if r["observations_before_cap"] != r["observations"] else "")
        print(f"| {r['frames']} | {r['keyframes']} | {r['seconds']:.0f} s | {r['seconds_per_1000_frames']:.1f} s | "
              f"{r['peak_mb'] / 1024:.2f} GB | {capped} | {stages} | {r['models']} | {r['sparse0_keyframes']} | "
              f"{r['verdict']} | {r['ate_pct_sweep']:.3f} | {r['rot_err_deg']:.3f} |")
    per = np.array([r["seconds_per_1000_frames"] for r in rows])
    print(f"\ntime per 1 000 frames: {per.min():.1f}-{per.max():.1f} s (spread {100 * (per.max() / per.min() - 1):.0f} %); "
          f"peak memory {min(r['peak_mb'] for r in rows) / 1024:.2f}-{max(r['peak_mb'] for r in rows) / 1024:.2f} GB")


if __name__ == "__main__":
    main()
