"""What the benchmark scripts share: where the shared data and the referee are, the scratch
folder and JSON options, result rows printed as they come and kept as JSON, a child
process's own time and peak memory, and image scores (PSNR, SSIM)."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
TRAJEVAL = SHARED.parent / "tools" / "trajeval.py"


def add_output_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (kept); default a temporary one")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")


def add_input_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", choices=("video", "frames"), default="video",
                        help="what flowcam reads of a synthetic sequence: its mp4v video (default, lossy) or its "
                             "frames (a shared sequence is always read from its frames)")


def synthetic_input(folder: Path, source: str) -> Path:
    """What flowcam reads of a synthetic sequence written by `write_sequence`: its video.mp4
    (`source` "video") or its frames folder."""
    return folder / ("video.mp4" if source == "video" else "frames")


def work_folder(path: Path | None, prefix: str) -> Path:
    work = path or Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    return work


class Rows(list):
    """Result rows: each printed as a JSON line when added, and all rewritten to `path` (if any),
    so that a benchmark stopped half-way keeps what it measured."""

    def __init__(self, path: Path | None):
        super().__init__()
        self.path = path

    def add(self, row: dict, shown: dict | None = None) -> None:
        self.append(row)
        print(json.dumps(row if shown is None else shown), flush=True)
        if self.path:
            self.path.write_text(json.dumps(self, indent=1))


def parse_with_output(parser: argparse.ArgumentParser, prefix: str):
    """The output options added and the arguments parsed: (args, scratch folder, rows)."""
    add_output_options(parser)
    args = parser.parse_args()
    return args, work_folder(args.work, prefix), Rows(args.json)


# waits for the command and writes its exit code, peak resident size (KiB on Linux, bytes on
# macOS) and CPU seconds, with those of the descendants it waited for
_LAUNCHER = ("import json, os, subprocess, sys; child = subprocess.Popen(sys.argv[2:]); "
             "_, status, usage = os.wait4(child.pid, 0); open(sys.argv[1], 'w').write(json.dumps("
             "[os.waitstatus_to_exitcode(status), usage.ru_maxrss, usage.ru_utime + usage.ru_stime]))")


def run_child(cmd: list[str], **popen) -> dict:
    """Run `cmd` to the end (`popen`: stdout, stderr, env, text as for subprocess.Popen) and return
    its exit code, wall time, peak memory (MB: the largest of it and the descendants it waited
    for) and CPU seconds, with "stdout"/"stderr" where piped. It runs under a small launcher:
    os.wait4 on a direct child would not do for the memory, since a child that subprocess starts
    (by vfork) carries its parent's peak resident size through exec, and this script's own peak
    would be a floor under every number; the launcher's (about 10 MB) is the floor instead."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "usage.json"
        tick = time.perf_counter()
        process = subprocess.Popen([sys.executable, "-c", _LAUNCHER, str(report), *cmd], **popen)
        stdout, stderr = process.communicate()
        wall = time.perf_counter() - tick
        code, rss, cpu = json.loads(report.read_text()) if report.exists() else (process.returncode, 0, 0.0)
    peak_mb = rss / 2**20 if sys.platform == "darwin" else rss / 1024
    return {"rc": code, "wall_s": wall, "peak_mb": peak_mb, "cpu_s": cpu, "stdout": stdout, "stderr": stderr}


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 10 * math.log10(255.0**2 / max(mse, 1e-12))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM over the grey images (Gaussian window, sigma 1.5; Wang et al. 2004 constants)."""
    import cv2

    from flowcam_cli import video

    x = video.to_gray(a).astype(np.float64)
    y = video.to_gray(b).astype(np.float64)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    blur = lambda z: cv2.GaussianBlur(z, (11, 11), 1.5)  # noqa: E731
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    num = (2 * mx * my + c1) * (2 * sxy + c2)
    den = (mx**2 + my**2 + c1) * (sxx + syy + c2)
    return float((num / den).mean())
