"""How noisy the flow tracks are against the feature tracks, measured under the true cameras.

    python benchmarks/flow_noise.py RUN [RUN ...] [--json F]

RUN: the output folder of a finished `flowcam poses` run on a sequence with ground truth (its
work/ folder kept, as benchmarks/candidates.py leaves them: W/NAME_k_0); the sequence is found by
the folder's name (../shared/data/NAME, or W/sequences/NAME for the synthetic kinds). Every
track — the flow tracks as the reconstruction cuts them, and the verified feature tracks — is
triangulated from the true cameras of the keyframes that saw it and reprojected into each of
them: the residual is what that observation disagrees with the true geometry by (its
localisation error, and for a flow track the drift of the flow it was chained through). Printed
per sequence: tracks, observations, median / 90th percentile residual and the share beyond 2 and
4 px for each kind, both kinds' residual by track length, the flow's by the rotation between the
keyframes (the faster the turn, the more DIS flow breaks), and the information each kind brings
to the adjustment (observations / median residual squared).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from compare_colmap import SHARED


def _truth_folder(run: Path) -> Path:
    name = run.name.split("_k_")[0]
    for folder in (SHARED / name, run.parent / "sequences" / name):
        if (folder / "gt_poses.txt").is_file():
            return folder
    raise SystemExit(f"no ground truth for {run} (looked for {name} in {SHARED} and {run.parent / 'sequences'})")


def _figures(error: np.ndarray) -> dict:
    finite = error[np.isfinite(error)]
    if not len(finite):
        return {"observations": 0}
    return {"observations": int(len(finite)), "median_px": float(np.median(finite)),
            "p90_px": float(np.percentile(finite, 90)), "over_2px": float((finite > 2).mean()),
            "over_4px": float((finite > 4).mean())}


def measure(run: Path) -> dict:
    from flowcam_cli.evaluation import read_trajectory, rotation_angle_deg
    from flowcam_cli.heldout import reprojection_px
    from flowcam_cli.reconstruction import ReconstructionInputs, ReconstructionOptions, prepare_tracks
    from flowcam_cli.summary import Summary

    summary = Summary.read(run)
    truth = read_trajectory(_truth_folder(run))
    inputs = ReconstructionInputs.load(run / "work", intrinsics_known=True)
    prepared = prepare_tracks(inputs, ReconstructionOptions())
    world = np.stack([truth.get(i, np.full((4, 4), np.nan)) for i in summary.indices])
    k = inputs.intrinsics
    flow = prepared.flow_tracks
    flow_error = reprojection_px(world, k, flow)
    result = {"keyframes": len(world), "flow_tracks": int(flow.count), "flow": _figures(flow_error)}
    if inputs.features is not None:
        features = inputs.features.tracks
        feature_error = reprojection_px(world, k, features)
        result.update(feature_tracks=int(features.count), features=_figures(feature_error))
    bins = (("2", 2, 2), ("3-5", 3, 5), ("6-10", 6, 10), ("11+", 11, 10**9))
    lengths = np.bincount(flow.point, minlength=flow.count)[flow.point]
    result["flow_by_length"] = {label: _figures(flow_error[(lengths >= lo) & (lengths <= hi)]) for label, lo, hi in bins}
    if inputs.features is not None:  # a longer track's triangulation fits each view less closely: compare like with like
        lengths = np.bincount(features.point, minlength=features.count)[features.point]
        result["features_by_length"] = {label: _figures(feature_error[(lengths >= lo) & (lengths <= hi)])
                                        for label, lo, hi in bins}
    turn = np.zeros(len(world))  # per keyframe, the larger true rotation to a neighbour
    step = rotation_angle_deg(np.einsum("nji,njk->nik", world[:-1, :3, :3], world[1:, :3, :3]))
    turn[:-1] = np.maximum(turn[:-1], np.nan_to_num(step))
    turn[1:] = np.maximum(turn[1:], np.nan_to_num(step))
    result["flow_by_turn_deg"] = {label: _figures(flow_error[(turn[flow.frame] >= lo) & (turn[flow.frame] < hi)])
                                  for label, lo, hi in (("<2", 0, 2), ("2-5", 2, 5), ("5-10", 5, 10),
                                                        ("10+", 10, 1e9))}
    if inputs.features is not None:
        information = {kind: result[kind]["observations"] / max(result[kind].get("median_px", np.inf), 1e-3) ** 2
                       for kind in ("flow", "features")}
        result["flow_share_of_information"] = information["flow"] / sum(information.values())
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = {}
    print("| sequence | flow tracks / observations | flow median / p90 px, >4 px | feature tracks / observations "
          "| feature median / p90 px, >4 px | flow's share of information |")
    print("|---|---|---|---|---|---|")
    for run in args.runs:
        r = results[run.name] = measure(run)
        f, g = r["flow"], r.get("features", {})
        print(f"| {run.name} | {r['flow_tracks']} / {f['observations']} | {f['median_px']:.2f} / {f['p90_px']:.2f}, "
              f"{100 * f['over_4px']:.1f} % | {r.get('feature_tracks', 0)} / {g.get('observations', 0)} | "
              f"{g.get('median_px', float('nan')):.2f} / {g.get('p90_px', float('nan')):.2f}, "
              f"{100 * g.get('over_4px', float('nan')):.1f} % | {r.get('flow_share_of_information', float('nan')):.2f} |")
        for key in ("flow_by_length", "features_by_length", "flow_by_turn_deg"):
            if key not in r:
                continue
            print("    " + key + ": " + ", ".join(f"{label}: {v.get('median_px', float('nan')):.2f} px "
                                               f"({v['observations']})" for label, v in r[key].items()))
        sys.stdout.flush()
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
