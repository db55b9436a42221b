"""How far chained optical flow lands from the verified SIFT matches, 1 to 4 keyframes on.

    python benchmarks/flow_vs_features.py [--sequences NAME ...] [--work DIR] [--json rows.json]
    python benchmarks/flow_vs_features.py --runs OUT [OUT ...]

Issue 29 asks why the flow tracks pull real hand-held solutions off while they help on the
rendered clips. Both kinds of correspondence are in every finished `flowcam poses` run: the
flow between consecutive keyframes (work/flow) and the feature matches that passed the
essential-matrix check (work/matches). For every verified pair of keyframes a, b at most
MAX_STEP apart, each matched keypoint of a is carried to b along the flow, step by step as the
flow tracks are chained, and its distance to the keypoint it matched in b is measured (only
where every step's flow passed its forward-backward check). The median, at the working size, is
printed per step count: where flow and features agree to their own localisation error it is
small everywhere; a larger value, growing with the steps, is error the flow tracks carry into
the adjustment (SIFT's own error is in every row, so compare rows, not zero).

Without --runs, `flowcam poses` runs once on each sequence (default: the real ones in
../shared/data but the static clip, and the synthetic kinds of compare_colmap.py, from their
frames) with the true intrinsics, into WORK.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from common import work_folder

MAX_STEP = 4  # keyframes apart


def chained_distances(run: Path, max_step: int = MAX_STEP) -> dict[int, np.ndarray]:
    """{steps: distances in px} between flow-carried keypoints and their verified matches, for a
    finished run's folder."""
    from flowcam_cli.depth import OneWayCache
    from flowcam_cli.flow import FlowSet
    from flowcam_cli.matching import FeatureMatches
    from flowcam_cli.video import sample_bilinear

    flows = OneWayCache(FlowSet.load(run / "work" / "flow"), 2 * max_step)  # the pairs come in keyframe order
    features = FeatureMatches.load(run / "work" / "matches")
    out: dict[int, list[np.ndarray]] = {}
    for (a, b), matches in zip(features.pairs, features.matches):
        if b - a > max_step:
            continue
        xy = features.keypoints[a][matches[:, 0]].astype(np.float32)
        target = features.keypoints[b][matches[:, 1]].astype(np.float32)
        consistent = np.ones(len(xy), bool)
        for i in range(a, b):
            flow, valid = flows.one_way(i)
            height, width = valid.shape
            rows = np.clip(xy[:, 1].astype(int), 0, height - 1)  # the pixel holding the point (centres at +0.5)
            cols = np.clip(xy[:, 0].astype(int), 0, width - 1)
            consistent &= valid[rows, cols] & (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
            xy = xy + sample_bilinear(flow, xy)
        out.setdefault(b - a, []).append(np.hypot(*(xy - target).T)[consistent])
    return {k: np.concatenate(v) for k, v in sorted(out.items())}


def row(name: str, run: Path) -> dict:
    summary = json.loads((run / "summary.json").read_text())
    distances = chained_distances(run)
    tracks = summary.get("refinement", {})
    return {"sequence": name, "working_size": summary.get("working_size"),
            "median_px": {k: float(np.median(v)) for k, v in distances.items()},
            "p90_px": {k: float(np.percentile(v, 90)) for k, v in distances.items()},
            "matches": {k: int(len(v)) for k, v in distances.items()},
            "observations": tracks.get("observations"), "feature_tracks": tracks.get("feature_tracks")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=None, help="names in ../shared/data or synthetic kinds")
    parser.add_argument("--runs", nargs="+", type=Path, default=None, help="finished `flowcam poses` outputs instead")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (kept)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    runs: list[tuple[str, Path]] = [(p.name, p) for p in args.runs or []]
    if not runs:
        from candidates import default_sequences

        from flowcam_cli.commands.poses import PosesOptions, run_poses

        from compare_colmap import prepare_sequence

        work = work_folder(args.work, "flowcam-flow-vs-features-")
        for name in args.sequences or default_sequences():
            seq = prepare_sequence(name, work)
            out = work / f"{seq['name']}_k"
            if not (out / "summary.json").is_file():
                run_poses(Path(seq["flowcam_input"]), out, PosesOptions.from_flags(intrinsics=tuple(seq["K"])))
            runs.append((seq["name"], out))
    steps = range(1, MAX_STEP + 1)
    print("| sequence | " + " | ".join(f"{k} keyframe{'s' if k > 1 else ''} on, median px (90th)" for k in steps) + " |")
    print("|---|" + "---|" * MAX_STEP)
    rows = []
    for name, run in runs:
        result = row(name, run)
        rows.append(result)
        cells = [f"{result['median_px'][k]:.2f} ({result['p90_px'][k]:.2f})" if k in result["median_px"] else "-"
                 for k in steps]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
