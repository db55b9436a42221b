"""What each start of the reconstruction is worth, and whether the held-out signal can tell.

    python benchmarks/candidates.py [--sequences NAME ...] [--no-intrinsics] [--runs 3] [--held-out-share 0.2]
        [--work DIR] [--json F]

For every sequence (default: the real ones in ../shared/data but the static EuRoC clip, and the
synthetic kinds forward, orbit, pan and shake of compare_colmap.py) it runs `flowcam poses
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
    "default": lambda share: {},  # today's: init auto, by observations kept
    "answer": lambda share: {"auto_features": True, "held_out_share": share, "choose": "held_out"},  # auto and
    # COLMAP's own answer, chosen by the held-out score
}


def run(seq: dict, out: Path, known: bool, held_out_share: float, config: str = "all") -> dict:
    """One `flowcam poses` run with the reconstruction options of `config` (in this process: some
    are no flags) and every start's row."""
    from flowcam_cli.commands.poses import PosesOptions, run_poses
    from flowcam_cli.errors import FlowcamError
    from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
    from flowcam_cli.summary import Summary

    flags = {**CONFIGS[config](held_out_share), "overwrite": True}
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
    rows = []
    with np.load(out / "work" / "reconstruction" / "candidates.npz") as cameras:
        for key in cameras.files:
            name = key.replace("_plus_", "+")
            world = cameras[key]
            start = details["starts"].get(name, {})
            held = start.get("held_out") or {}
            estimate = {i: m for i, m in zip(summary.indices, world) if np.isfinite(m).all()}
            metrics = evaluate_trajectory(estimate, truth)
            rows.append({"start": name, "ate_pct": metrics["ate_pct_path"],
                         "held_out_share": held.get("within_px_share"), "held_out_median_px": held.get("median_px"),
                         "observations_kept": start.get("observations_kept")})
    final = evaluate_trajectory(read_trajectory(out), truth)["ate_pct_path"]
    return {"rows": rows, "final_ate_pct": final, "chosen": summary.refinement.start, "choice": details.get("choice"),
            "keyframes": summary.frames_total, "seconds": seconds, "verdict": summary.overall,
            "timings_s": summary.timings_s}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=None, help="names in ../shared/data or synthetic kinds")
    parser.add_argument("--no-intrinsics", action="store_true", help="run without the true intrinsics")
    parser.add_argument("--runs", type=int, default=1, help="runs per sequence (the adjustment varies between runs)")
    parser.add_argument("--held-out-share", type=float, default=0.2, help="of the feature tracks, held out to score by")
    parser.add_argument("--configs", nargs="+", default=["all"], choices=tuple(CONFIGS),
                        help="ways of choosing the start to run: 'all' (every start, each scored), 'default' "
                             "(today's auto), 'answer' (auto and COLMAP's own answer, by the held-out score)")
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
        for config in args.configs:
            finals = []
            for k in range(args.runs):
                result = run(seq, work / f"{seq['name']}_{'nok' if args.no_intrinsics else 'k'}_{config}_{k}",
                             not args.no_intrinsics, args.held_out_share, config)
                result.update(sequence=seq["name"], run=k, config=config)
                results.append(result)
                if "error" in result:
                    print(f"| {seq['name']} | {config} {k} | failed: {result['error'][0][:80]} ||||||")
                    continue
                finals.append((result["final_ate_pct"], result["seconds"], result["chosen"]))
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
            if config != "all" and finals:
                ates, seconds = sorted(f[0] for f in finals), sorted(f[1] for f in finals)
                print(f"| {seq['name']} | {config} | median of {len(finals)}: ATE {ates[len(ates) // 2]:.3f} % "
                      f"({ates[0]:.3f}–{ates[-1]:.3f}), {seconds[len(seconds) // 2]:.0f} s "
                      f"({seconds[0]:.0f}–{seconds[-1]:.0f}); starts {', '.join(f[2] for f in finals)} ||||||",
                      flush=True)
            if args.json:
                args.json.write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
