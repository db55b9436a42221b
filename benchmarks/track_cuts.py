"""Which flow-track steps to cut before the bundle adjustment: the same reconstruction stage with
the flow tracks cut at each keyframe pair's least trusted steps (`--flow-confidence SHARE`: does
the network's flow confidence help?), at the same share of steps chosen at random, and into
pieces of at most N keyframes (`--track-span N`: do long chained-flow tracks carry drift?),
against no cut.

    python benchmarks/track_cuts.py [--sequences NAME ...] [--shares 0.1 0.25] [--seeds 3]
        [--spans 8 4 3] [--work DIR] [--json rows.json]

For every sequence (default: the shared sequences in ../shared/data but the static one, and the
synthetic kinds forward, orbit, pan and shake of benchmarks/ablation.py), `flowcam poses` runs
once with the true intrinsics; then the reconstruction stage runs again in this process on
that run's stages (keyframes, flow tracks, feature matches, the network's poses and confidence)
with each variant, and the final ATE (% of the GT path, Sim(3)) and rotation error are scored.
The random control draws its confidence uniformly per grid cell, `--seeds` times (median and
spread). A gain counts only where the network's cut beats no cut and every random draw.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from ablation import default_sequences, intrinsics_option, sequence
from common import parse_with_output


class _Quiet:
    """A reporter that ignores progress and warnings."""

    import contextlib

    @contextlib.contextmanager
    def stage(self, name, total=None):
        yield lambda n=1: None

    def warn(self, message):
        pass


def variants(shares: list[float], seeds: int, spans: list[int]):
    """(label, confidence share, random seed or None, track span)."""
    yield "no cut", 0.0, None, 0
    for share in shares:
        yield f"network {share:g}", share, None, 0
        for seed in range(seeds):
            yield f"random {share:g}", share, seed, 0
    for span in spans:
        yield f"span {span}", 0.0, None, span


def main() -> None:
    from flowcam_cli import reconstruction
    from flowcam_cli.evaluation import evaluate_trajectory, read_tum
    from flowcam_cli.flow import FlowSet
    from flowcam_cli.inference import Inference
    from flowcam_cli.keyframes import KeyframeSet
    from flowcam_cli.matching import FeatureMatches
    from flowcam_cli.tracks import broken_pairs, load_tracks

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", nargs="+", default=default_sequences())
    parser.add_argument("--shares", type=float, nargs="*", default=[0.1, 0.25])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--spans", type=int, nargs="*", default=[8, 4, 3])
    args, work, rows = parse_with_output(parser, "flowcam-track-cuts-")
    for name in args.sequences:
        source, folder = sequence(name, work)
        out = work / f"{name}_run"
        if not (out / "summary.json").exists():
            shutil.rmtree(out, ignore_errors=True)
            subprocess.run([sys.executable, "-m", "flowcam_cli", "poses", str(source), "--out", str(out),
                            "--intrinsics", intrinsics_option(folder), "--quiet"], check=True)
        stages = out / "work"
        keyframes = KeyframeSet.load(stages / "keyframes")
        inference = Inference.load(stages / "inference")
        tracks = load_tracks(stages / "tracks")
        features = FeatureMatches.load(stages / "matches") if (stages / "matches").is_dir() else None
        broken = broken_pairs(FlowSet.load(stages / "flow"))
        names = [f"frame_{i:06d}.png" for i in keyframes.indices]
        truth = read_tum(folder / "gt_poses.txt")
        results: dict[str, list] = {}
        for label, share, seed, span in variants(args.shares, args.seeds, args.spans):
            confidence = inference.flow_confidence
            if seed is not None:
                confidence = np.random.default_rng(seed).random(confidence.shape).astype(np.float16)
            scratch = work / f"{name}_variant"
            shutil.rmtree(scratch, ignore_errors=True)
            scratch.mkdir()
            try:
                rec = reconstruction.reconstruct(
                    inference.world_from_cam, inference.intrinsics, inference.depth, keyframes.images, tracks, broken,
                    features, names, keyframes.indices, inference.pose_source, adjust=True, refine_focal=False,
                    static=False, folder=scratch, reporter=_Quiet(), flow_confidence=confidence,
                    flow_confidence_share=share, track_span=span)
            except Exception as exc:  # a variant that fails is a result too
                results.setdefault(label, []).append({"error": str(exc)[:120]})
                continue
            estimate = {i: rec.world_from_cam[n] for n, i in enumerate(keyframes.indices)}
            metrics = evaluate_trajectory(estimate, truth)
            results.setdefault(label, []).append({
                "ate_pct": metrics["ate_pct_path"], "rot_deg": metrics["rot_err_deg_mean"],
                "verdict": rec.stats["verdict"]["overall"], "steps_cut": rec.stats["flow_steps_cut_by_confidence"]})
        for label, runs in results.items():
            good = [r for r in runs if "error" not in r]
            row = {"sequence": name, "variant": label, "runs": len(runs), "failed": len(runs) - len(good)}
            if good:
                for key in ("ate_pct", "rot_deg"):
                    values = [r[key] for r in good]
                    row[key] = float(np.median(values))
                    row[key + "_spread"] = [float(min(values)), float(max(values))]
                row["steps_cut"] = good[0]["steps_cut"]
                row["verdict"] = good[0]["verdict"]
            rows.add(row)
    print("\n| sequence | variant | ATE % (median, spread) | rotation error ° | steps cut | verdict |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if "ate_pct" not in r:
            print(f"| {r['sequence']} | {r['variant']} | failed |||")
            continue
        spread = f" ({r['ate_pct_spread'][0]:.3f}–{r['ate_pct_spread'][1]:.3f})" if r["runs"] > 1 else ""
        print(f"| {r['sequence']} | {r['variant']} | {r['ate_pct']:.3f}{spread} | {r['rot_deg']:.3f} | "
              f"{r['steps_cut']} | {r['verdict']} |")


if __name__ == "__main__":
    main()
