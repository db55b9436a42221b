"""What the network contributes: the final poses with its start and contributions against
network-free starts, with and without known intrinsics, and what fine-tuning changes.

    python benchmarks/ablation.py [--sequences NAME ...] [--runs 1] [--finetune 50 200]
        [--input video|frames] [--work DIR] [--json rows.json]

For every sequence (default: the shared sequences in ../shared/data but the static one, and the
synthetic kinds forward, orbit, pan and shake: 60 frames at 320x240 of flowcam_cli.training.synthetic,
read from their mp4v video or, with `--input frames`, their lossless frames),
with the true intrinsics and without, `flowcam poses` runs with each start of its bundle
adjustment (`--init`):

- `network`: FlowCam's feed-forward poses, chained over windows (re-localised across breaks);
- `global`: COLMAP's global mapper over the flow and feature matches (network-free, but for the
  focal length's starting value, which the view-graph calibration does not trust);
- `auto`, the default: the global mapper, and the network's start too where that fails or
  leaves doubts;
- `essential` and `constant-velocity`: network-free odometry starts (essential matrices of
  consecutive flow tracks; no rotation and a constant step);
- `network`, flow only (`--no-feature-matches`): the sequential pipeline, as before feature
  matching existed;

and reports the ATE (% of the GT path, Sim(3)), the mean rotation error after alignment, the
focal-length error (unknown intrinsics) and the wall time, the median and spread over `--runs`
runs (flowcam is deterministic: a fixed seed everywhere, so the spread is 0 and one run is the
default). For each `--finetune` budget, `flowcam finetune --steps B` on the `network` result with
the true intrinsics, with the ATE after it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from common import SHARED, TRAJEVAL, add_input_option, parse_with_output, synthetic_input

CONFIGS = [("auto", []), ("global", ["--init", "global"]), ("network", ["--init", "network"]),
           ("network, flow only", ["--init", "network", "--no-feature-matches"]),
           ("essential", ["--init", "essential"]), ("constant-velocity", ["--init", "constant-velocity"])]


def sequence(name: str, work: Path, source: str = "video") -> tuple[Path, Path]:
    """(input for flowcam, sequence folder with gt_poses.txt and intrinsics.txt). A synthetic
    kind is read from its mp4v video (`source` "video", lossy) or its lossless frames."""
    if (SHARED / name).is_dir():
        return SHARED / name / "frames", SHARED / name
    from flowcam_cli.training import synthetic

    folder = work / f"synthetic_{name}"
    if not (folder / "video.mp4").exists():
        seq = synthetic.render_sequence(name, "room", n_frames=60, width=320, height=240, seed=1)
        synthetic.write_sequence(seq, folder, overwrite=True)
    return synthetic_input(folder, source), folder


def default_sequences() -> list[str]:
    """The shared sequences with a moving camera, then the synthetic kinds."""
    shared = [p.name for p in sorted(SHARED.iterdir()) if (p / "gt_poses.txt").exists() and "static" not in p.name] \
        if SHARED.is_dir() else []
    return shared + ["forward", "orbit", "pan", "shake"]


def intrinsics_option(folder: Path) -> str:
    """--intrinsics fx,fy,cx,cy from a sequence's intrinsics.txt."""
    return ",".join((folder / "intrinsics.txt").read_text().split()[:4])


def score(out: Path, folder: Path) -> dict:
    from flowcam_cli.summary import Summary

    done = subprocess.run([sys.executable, str(TRAJEVAL), str(folder), str(out / "sparse" / "0")],
                          capture_output=True, text=True)
    metrics = json.loads([line for line in done.stdout.splitlines() if line.startswith("{")][-1])
    summary = Summary.read(out)
    fx = float((folder / "intrinsics.txt").read_text().split()[0])
    return {"ate_pct": metrics["ate_pct_path"], "rot_deg": metrics["rot_err_deg_mean"],
            "focal_error_pct": 100 * (summary.intrinsics_written["fx"] / fx - 1),
            "start": summary.refinement.start, "verdict": summary.overall}


def flowcam(args: list[str]) -> tuple[float, str]:
    tick = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "flowcam_cli", *args, "--quiet"], capture_output=True, text=True)
    return time.perf_counter() - tick, ("" if done.returncode == 0 else done.stderr.strip().splitlines()[-1][:120])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", nargs="+", default=default_sequences())
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--finetune", type=int, nargs="*", default=[50, 200])
    add_input_option(parser)
    args, work, rows = parse_with_output(parser, "flowcam-ablation-")
    for name in args.sequences:
        source, folder = sequence(name, work, args.input)
        for known in (True, False):
            for label, extra in CONFIGS:
                runs = []
                for run in range(args.runs):
                    out = work / f"{name}_{'K' if known else 'noK'}_{label.replace(' ', '_').replace(',', '')}_{run}"
                    shutil.rmtree(out, ignore_errors=True)
                    cmd = ["poses", str(source), "--out", str(out), *extra]
                    if known:
                        cmd += ["--intrinsics", intrinsics_option(folder)]
                    seconds, error = flowcam(cmd)
                    runs.append({"seconds": seconds, "error": error, **({} if error else score(out, folder))})
                good = [r for r in runs if not r["error"]]
                row = {"sequence": name, "intrinsics": "known" if known else "unknown", "start": label,
                       "runs": runs}
                if good:
                    for key in ("ate_pct", "rot_deg", "focal_error_pct", "seconds"):
                        values = [r[key] for r in good]
                        row[key] = float(np.median(values))
                        row[key + "_spread"] = [float(min(values)), float(max(values))]
                    row["chosen"] = good[0]["start"]
                    row["verdict"] = good[0]["verdict"]
                rows.add(row, {k2: v for k2, v in row.items() if k2 != "runs"})
        base = work / f"{name}_K_network_0"
        for budget in args.finetune:
            if not (base / "summary.json").exists():
                break
            target = work / f"{name}_K_network_ft{budget}"
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(base, target)
            seconds, error = flowcam(["finetune", str(target), "--steps", str(budget)])
            row = {"sequence": name, "intrinsics": "known", "start": f"network + finetune {budget}",
                   "seconds": seconds, "error": error, **({} if error else score(target, folder))}
            rows.add(row)
    print("\n| sequence | intrinsics | start | ATE % | rotation error ° | focal error | time | chosen / verdict |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r.get("error") or "ate_pct" not in r:
            print(f"| {r['sequence']} | {r['intrinsics']} | {r['start']} | failed: {r.get('error') or r['runs'][0]['error']} |||||")
            continue
        focal = f"{r['focal_error_pct']:+.1f} %" if r["intrinsics"] == "unknown" else "–"
        print(f"| {r['sequence']} | {r['intrinsics']} | {r['start']} | {r['ate_pct']:.3f} | {r['rot_deg']:.3f} | {focal} | "
              f"{r['seconds']:.0f} s | {r.get('chosen') or r.get('start')} / {r.get('verdict')} |")


if __name__ == "__main__":
    main()
