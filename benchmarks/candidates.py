"""What each start of the reconstruction is worth, and whether the held-out signal can tell.

    python benchmarks/candidates.py [--sequences NAME ...] [--no-intrinsics] [--runs 3] [--held-out-share 0.2]
        [--configs all default before no-sequential rotation rotation2 stride3 rootsift medium-flow ...] [--colmap-runs 3] [--work DIR] [--json F]

For every sequence (default: the real ones in ../shared/data but the static EuRoC clip, and the
synthetic kinds of compare_colmap.py) it runs `flowcam poses
--init all` on the frames (with the true intrinsics unless --no-intrinsics; a share of the
feature tracks held out, `ReconstructionOptions.held_out_share`) and scores every start the
reconstruction tried, from the cameras it keeps in work/reconstruction/candidates.npz: the
Sim(3)-aligned ATE (% of the ground-truth path) against the held-out score it was chosen by
(the share of held-out verified matches within 2 px of its epipolar geometry, and their median
distance), beside the observations it kept (the rule before the held-out signal). The last
columns mark the start each rule picks; a table row per start, and per sequence whether the
held-out rule picked the start with the lowest ATE.

The starts: `global` (COLMAP's global mapper over flow and feature correspondences, then our
bundle adjustment of all tracks), `features` (COLMAP's global mapper over the verified feature
matches alone, run as COLMAP runs it: its own answer on our keyframes), `features+tracks` (that
start, then our adjustment of all tracks), `network` (our adjustment from the network's
chained poses, where `auto` tries it).

With --colmap-runs N, COLMAP 4 on the same frames beside it (SIFT at 640 px, sequential
matching, the same intrinsics; `compare_colmap.run_colmap`): its global mapper on all frames and
on the keyframes of flowcam's first run, N times each (it varies from run to run), and its
incremental mapper once on all frames; per sequence the median (and range) of each, and every
flowcam configuration's median ATE as a ratio to the better of the two mappers (the issue's
yardstick: `good` only within 2x of it). COLMAP's runs are kept in WORK/colmap and reused.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from common import work_folder
from compare_colmap import SHARED, SYNTHETIC_KINDS, prepare_sequence


def default_sequences() -> list[str]:
    shared = sorted(p.name for p in SHARED.iterdir() if (p / "gt_poses.txt").is_file() and (p / "frames").is_dir()
                    and not p.name.startswith("euroc")) if SHARED.is_dir() else []
    return shared + [f"synthetic_{k}" for k in SYNTHETIC_KINDS]


CONFIGS = {  # the reconstruction's options of each way of choosing a start
    "all": lambda share: {"init": "all", "held_out_share": share},  # every start, to measure each
    "default": lambda share: {"held_out_share": share},  # init auto: COLMAP's own answer first, by the held-out score
    "before": lambda share: {"anchor": False, "held_out_share": 0.0, "choose": "observations"},  # auto before
    # issue 29: the global mapper over flow and features first, the start that keeps the most observations
    "no-sequential": lambda share: {"held_out_share": share, "sequential": 0},  # default, neighbours not SIFT-matched
    "rotation": lambda share: {"held_out_share": share, "rotation_compensated": True},  # keyframes by parallax
    "rotation2": lambda share: {"held_out_share": share, "rotation_compensated": True, "max_flow_times": 2.0},
    # every third frame a keyframe (the neighbours of fast rotation, farther apart), with and without their matches
    "stride3": lambda share: {"held_out_share": share, "stride": 3},
    "stride3-no-sequential": lambda share: {"held_out_share": share, "stride": 3, "sequential": 0},
    # RootSIFT, a descriptor per orientation (`MatchingOptions.every_orientation`, off by default)
    "rootsift": lambda share: {"held_out_share": share, "every_orientation": True},
    # the keyframes' flow at DIS medium instead of fine (`--flow-preset medium`: a quarter of the flow stage)
    "medium-flow": lambda share: {"held_out_share": share, "flow_preset": "medium"},
    # the given intrinsics held, k1 refined beside them (`--camera-model simple_radial`)
    "radial": lambda share: {"held_out_share": share, "camera_model": "simple_radial"},
    # the keyframes at a fixed flow target: 3 % of the diagonal (the default before 2 % where it keeps at most
    # half the frames), and 2 % everywhere
    "target3": lambda share: {"held_out_share": share, "flow_target": 0.03},
    "target2": lambda share: {"held_out_share": share, "flow_target": 0.02},
    # the sharpest frame within 1 +- 0.5 targets a keyframe, where 1.2 times as sharp as the target's own pick
    "sharp": lambda share: {"held_out_share": share, "sharpness_window": 0.5},
    # more SIFT keypoints a keyframe (`MatchingOptions.max_features`; COLMAP extracts up to 8192)
    "features4096": lambda share: {"held_out_share": share, "max_features": 4096},
    # every pair of keyframes up to 5 apart SIFT-matched (2 by default; COLMAP's sequential matching: 10)
    "sequential5": lambda share: {"held_out_share": share, "sequential": 5},
}


def run(seq: dict, out: Path, known: bool, held_out_share: float, config: str = "all", model: Path | None = None) -> dict:
    """One `flowcam poses` run with the reconstruction options of `config` (in this process: some
    are no flags; `model`: another checkpoint than the shipped one) and every start's row."""
    from flowcam_cli.commands.poses import PosesOptions, run_poses
    from flowcam_cli.errors import FlowcamError
    from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory, result_frame_numbers
    from flowcam_cli.summary import Summary

    flags = {**CONFIGS[config](held_out_share), "overwrite": True, **({"model": model} if model else {})}
    if known:
        flags["intrinsics"] = tuple(seq["K"])
    tick = time.perf_counter()
    try:
        run_poses(Path(seq["flowcam_input"]), out, PosesOptions.from_flags(**flags))
    except FlowcamError as exc:
        return {"error": [str(exc)], "seconds": time.perf_counter() - tick}
    seconds = time.perf_counter() - tick
    summary = Summary.read(out)
    truth = read_trajectory(seq["seq_dir"])
    details = summary.refinement.details
    number = result_frame_numbers(out)  # as the referee numbers the images (not always their positions)
    indices = [number[name] for name in summary.images]
    rows = []
    with np.load(out / "work" / "reconstruction" / "candidates.npz") as cameras:
        for key in cameras.files:
            name = key.replace("_plus_", "+")
            world = cameras[key]
            start = details["starts"].get(name, {})
            held = start.get("held_out") or {}
            estimate = {i: m for i, m in zip(indices, world) if np.isfinite(m).all()}
            metrics = evaluate_trajectory(estimate, truth)
            rows.append({"start": name, "ate_pct": metrics["ate_pct_path"],
                         "held_out_share": held.get("within_px_share"), "held_out_median_px": held.get("median_px"),
                         "observations_kept": start.get("observations_kept")})
    final = evaluate_trajectory(read_trajectory(out), truth)["ate_pct_path"]
    return {"rows": rows, "final_ate_pct": final, "chosen": summary.refinement.start, "choice": details.get("choice"),
            "keyframes": summary.frames_total, "indices": indices, "seconds": seconds,
            "verdict": summary.overall,
            "depth_verdict": summary.depth_verdict.overall if summary.depth_verdict else None,
            "timings_s": summary.timings_s}


def _median(values: list[float]) -> float:
    return sorted(values)[len(values) // 2] if values else float("nan")


def colmap_side(seq: dict, work: Path, known: bool, runs: int, keyframes: list[int] | None) -> dict:
    """COLMAP on the frames flowcam read: {label: {"ate": [...], "seconds": [...], "registered":
    [...], "frames": n}} for the global mapper on all frames and on `keyframes` (`runs` times
    each), the incremental mapper once on all frames. Runs already in WORK/colmap are reused."""
    import hashlib
    import re

    from compare_colmap import run_colmap

    sets = {"global, all frames": (seq["frames"], "global", runs),
            "incremental, all frames": (seq["frames"], "incremental", 1)}
    if keyframes:
        wanted = set(keyframes)
        sets["global, flowcam's keyframes"] = (
            [f for f in seq["frames"] if int(re.findall(r"\d+", Path(f).stem)[-1]) in wanted], "global", runs)
    out = {}
    for label, (frames, mapper, count) in sets.items():
        tag = hashlib.sha1(" ".join(Path(f).name for f in frames).encode()).hexdigest()[:8]
        rows = out[label] = {"frames": len(frames), "ate": [], "seconds": [], "registered": []}
        for k in range(count):
            folder = work / "colmap" / f"{seq['name']}_{'k' if known else 'nok'}_{mapper}_{tag}_{k}"
            cached = folder / "row.json"
            if cached.is_file():
                row = json.loads(cached.read_text())
            else:
                row = run_colmap({**seq, "frames": frames}, known, 640, folder, mapper=mapper)
                cached.write_text(json.dumps(row, default=str))
            ate = (row.get("eval") or {}).get("ate_pct_path")
            rows["ate"].append(float("inf") if ate is None else ate)
            rows["seconds"].append(row.get("wall_s"))
            rows["registered"].append(row.get("est_registered", 0))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=None,
                        help="names in ../shared/data (NAME@N: its every N-th frame) or synthetic kinds")
    parser.add_argument("--no-intrinsics", action="store_true", help="run without the true intrinsics")
    parser.add_argument("--runs", type=int, default=1, help="runs per sequence (the adjustment varies between runs)")
    parser.add_argument("--held-out-share", type=float, default=0.2, help="of the feature tracks, held out to score by")
    parser.add_argument("--configs", nargs="+", default=["all"], choices=tuple(CONFIGS),
                        help="ways of choosing the start to run: 'all' (every start, each scored), 'default' "
                             "(COLMAP's own answer first, by the held-out score), 'before' (auto before issue 29)")
    parser.add_argument("--colmap-runs", type=int, default=0, help="COLMAP's global mapper this many times on all "
                        "frames and on flowcam's keyframes, its incremental mapper once (0: no COLMAP)")
    parser.add_argument("--model", type=Path, default=None, help="a checkpoint instead of the shipped model (e.g. an "
                        "untrained one, to see what the verdicts say with a damaged network)")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (kept)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()
    work = work_folder(args.work, "flowcam-candidates-")
    results = []
    print("| sequence | run | start | ATE % | held-out within 2 px | median px | observations kept | "
          "picked by held-out | picked by observations |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.sequences or default_sequences():
        seq = prepare_sequence(name, work)
        medians, indices = {}, None
        for config in args.configs:
            finals = []
            for k in range(args.runs):
                tag = f"_{args.model.stem}" if args.model else ""
                result = run(seq, work / f"{seq['name']}_{'nok' if args.no_intrinsics else 'k'}{tag}_{config}_{k}",
                             not args.no_intrinsics, args.held_out_share, config, args.model)
                result.update(sequence=seq["name"], run=k, config=config)
                results.append(result)
                if "error" in result:
                    print(f"| {seq['name']} | {config} {k} | failed: {result['error'][0][:80]} ||||||")
                    continue
                finals.append((result["final_ate_pct"], result["seconds"], result["chosen"]))
                indices = indices or result["indices"]
                if config != "all":
                    continue
                choice = result["choice"] or {}
                for row in result["rows"]:
                    share = "-" if row["held_out_share"] is None else f"{row['held_out_share']:.4f}"
                    median = "-" if row["held_out_median_px"] is None else f"{row['held_out_median_px']:.3f}"
                    print(f"| {seq['name']} | {k} | {row['start']} | {row['ate_pct']:.3f} | {share} | {median} | "
                          f"{row['observations_kept']} | {'yes' if choice.get('by_held_out') == row['start'] else ''} | "
                          f"{'yes' if choice.get('by_observations') == row['start'] else ''} |", flush=True)
                best = min(result["rows"], key=lambda r: r["ate_pct"])["start"]
                result["held_out_picked_the_best"] = choice.get("by_held_out") == best
                print(f"| {seq['name']} | {k} | final: {result['chosen']} ({result['verdict']}, {result['keyframes']} "
                      f"keyframes, {result['seconds']:.0f} s) | {result['final_ate_pct']:.3f} | best: {best} ||||",
                      flush=True)
            if finals:
                medians[config] = (_median([f[0] for f in finals]), _median([f[1] for f in finals]),
                                   result.get("verdict"), result.get("depth_verdict"))
            if config != "all" and finals:
                ates, seconds = sorted(f[0] for f in finals), sorted(f[1] for f in finals)
                print(f"| {seq['name']} | {config} | median of {len(finals)}: ATE {ates[len(ates) // 2]:.3f} % "
                      f"({ates[0]:.3f}–{ates[-1]:.3f}), {seconds[len(seconds) // 2]:.0f} s "
                      f"({seconds[0]:.0f}–{seconds[-1]:.0f}); starts {', '.join(f[2] for f in finals)} ||||||",
                      flush=True)
            if args.json:
                args.json.write_text(json.dumps(results, indent=1, default=str))
        if args.colmap_runs:
            side = colmap_side(seq, work, not args.no_intrinsics, args.colmap_runs, indices)
            for label, rows in side.items():
                print(f"| {seq['name']} | COLMAP | {label} ({rows['frames']} frames): median of {len(rows['ate'])}: "
                      f"ATE {_median(rows['ate']):.3f} % ({min(rows['ate']):.3f}–{max(rows['ate']):.3f}), "
                      f"{_median(rows['seconds']):.0f} s, registered {rows['registered']} ||||||", flush=True)
            better = min(_median(side["global, all frames"]["ate"]), _median(side["incremental, all frames"]["ate"]))
            for config, (ate, seconds, verdict, depth) in medians.items():
                print(f"| {seq['name']} | {config} | ATE {ate:.3f} % = {ate / better:.2f}x the better COLMAP mapper's "
                      f"({better:.3f} %); verdict poses {verdict} / depth {depth}; {seconds:.0f} s ||||||", flush=True)
            results.append({"sequence": seq["name"], "colmap": side, "better_colmap_ate_pct": better,
                            "flowcam": {c: {"ate_pct": m[0], "seconds": m[1], "ratio": m[0] / better, "verdict": m[2],
                                            "depth_verdict": m[3]} for c, m in medians.items()}})
            if args.json:
                args.json.write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
