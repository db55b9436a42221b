"""Batch throughput: short videos processed with `flowcam batch` by 1 worker, 2 workers and Ray.

    python benchmarks/batch_throughput.py [--videos 8] [--frames 30] [--work DIR] [--no-ray]

Renders `--videos` short synthetic clips (320x240, `--frames` frames, orbit and forward kinds,
different scenes) with flowcam_cli.training.synthetic, then runs, each from a fresh batch folder
and in its own child process (so interpreter start-up and model loading count):

- `flowcam batch --jobs 1` (one process, all cores for each video),
- `flowcam batch --jobs 2` (two worker processes, the cores shared out: one thread each on 2 cores),
- `flowcam batch --jobs 2 --engine ray` (a local Ray on 127.0.0.1, when ray is installed).

Prints wall time, videos per minute, the speed-up over --jobs 1 and the cores kept busy (CPU
time of the command and the workers it waited for, over the wall time), and the speed-up each
local configuration would reach with every core busy on its own CPU time (single-threaded jobs
waste less CPU in thread synchronisation than one multi-threaded job, so their CPU time is
smaller: the ceiling is not N / busy cores of --jobs 1), and checks that every run
gives the same keyframes and (to 1e-6 of the scene size) the same cameras as --jobs 1. The
memory column is the largest process the command waited for (`common.run_child`): Ray's workers are
children of its own daemons, so for Ray it is the driver alone.
Run it on an idle machine: the numbers are wall-clock times.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from flowcam_cli import video
from flowcam_cli.evaluation import read_trajectory
from flowcam_cli.training import synthetic

from common import run_child


def render_clips(folder: Path, count: int, frames: int) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(count):
        path = folder / f"clip{k:02d}.mp4"
        if not path.exists():
            seq = synthetic.render_sequence(("orbit", "forward")[k % 2], synthetic.SCENE_KINDS[k % 2], n_frames=frames,
                                            width=320, height=240, seed=100 + k, motion_scale=1.5)
            video.write_video(path, list(seq.images), 15.0)
        paths.append(path)
    return paths


def run(args: list[str]) -> tuple[float, float, float]:
    """Wall time, peak memory (MB, the largest child) and CPU seconds of one batch command."""
    done = run_child([sys.executable, "-m", "flowcam_cli", *args], stdout=subprocess.DEVNULL,
                     stderr=subprocess.PIPE, text=True)
    if done["rc"] != 0:
        raise SystemExit(f"flowcam {' '.join(args)} failed:\n{done['stderr'][-2000:]}")
    return done["wall_s"], done["peak_mb"], done["cpu_s"]


def same(a: Path, b: Path) -> bool:
    pa, pb = read_trajectory(a), read_trajectory(b)
    if pa.keys() != pb.keys():
        return False
    ca = np.stack([pa[k][:3, 3] for k in sorted(pa)])
    cb = np.stack([pb[k][:3, 3] for k in sorted(pb)])
    return bool(np.abs(ca - cb).max() <= 1e-6 * max(np.abs(ca).max(), 1e-9))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--videos", type=int, default=8)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--work", type=Path, default=None, help="keep the clips and results here")
    parser.add_argument("--no-ray", action="store_true")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="flowcam-batch-bench-"))
    clips = render_clips(work / "clips", args.videos, args.frames)
    configs = [("--jobs 1", ["--jobs", "1"]), ("--jobs 2", ["--jobs", "2"])]
    try:
        import ray  # noqa: F401

        if not args.no_ray:
            configs.append(("--jobs 2 --engine ray", ["--jobs", "2", "--engine", "ray"]))
    except ImportError:
        print("(ray is not installed: pip install 'flowcam-cli[ray]' to time the Ray engine)")
    rows = []
    for label, extra in configs:
        root = work / ("root_" + label.replace("--", "").replace(" ", "_"))
        shutil.rmtree(root, ignore_errors=True)
        seconds, peak, cpu = run(["batch", *map(str, clips), "--out", str(root), "--quiet", *extra])
        report = json.loads((root / "batch.json").read_text())
        rows.append((label, root, seconds, peak, cpu, report))
    base = rows[0]
    print(f"\n{len(clips)} videos of {args.frames} frames at 320x240, {os.cpu_count()} CPU cores\n")
    print("| engine | wall time | videos / min | speed-up | cores busy | largest process | same results as --jobs 1 |")
    print("|---|---|---|---|---|---|---|")
    for label, root, seconds, peak, cpu, report in rows:
        agree = all(same(base[1] / f"clip{k:02d}", root / f"clip{k:02d}") for k in range(len(clips)))
        busy = "–" if "ray" in label else f"{cpu / seconds:.2f}"  # Ray's workers are not the driver's children
        print(f"| {label} | {seconds:.1f} s | {60 * len(clips) / seconds:.1f} | {base[2] / seconds:.2f}x | {busy} | "
              f"{peak:.0f} MB | {'yes' if agree else 'NO'} |")
    print()
    for label, root, seconds, peak, cpu, report in rows:
        if "ray" not in label:
            print(f"{label}: {cpu:.0f} CPU s; with all {os.cpu_count()} cores busy it would take "
                  f"{cpu / os.cpu_count():.1f} s, {base[2] * os.cpu_count() / cpu:.2f}x over --jobs 1")
    print("per-video times (--jobs 1):", ", ".join(f"{r['seconds']:.1f}" for r in base[5]["videos"]), "s")


if __name__ == "__main__":
    main()
