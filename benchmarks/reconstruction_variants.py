"""The reconstruction stage's variants on the same stages: which flow-track steps to cut before
the bundle adjustment, and which camera model to fit beside known intrinsics.

    python benchmarks/reconstruction_variants.py [--sequences NAME ...] [--shares 0.1 0.25] [--seeds 3]
        [--spans 8 4 3] [--camera-models pinhole simple_radial opencv] [--repeat N] [--work DIR] [--json rows.json]
    python benchmarks/reconstruction_variants.py --unknown-intrinsics [--sequences NAME ...] [--loss-scales 2 1]
    python benchmarks/reconstruction_variants.py --sequences shake --input frames --stride 1 --truth-start --shares --spans

For every sequence (default: the shared sequences in ../shared/data but the static one, and the
synthetic kinds forward, orbit, pan and shake of benchmarks/ablation.py), `flowcam poses` runs
once with the true intrinsics; then the reconstruction stage runs again in this process on
that run's stages (keyframes, flow tracks, feature matches, the network's poses and confidence)
with each variant, and the final ATE (% of the GT path, Sim(3)) and rotation error are scored.
Variants, each against "no cut" (the default stage):
- the flow tracks cut at each keyframe pair's least trusted steps (`--flow-confidence SHARE`:
  does the network's flow confidence help?), and the same share of steps cut at random (drawn
  uniformly per grid cell, `--seeds` times: median and spread; a gain counts only where the
  network's cut beats no cut and every random draw);
- the flow tracks cut into pieces of at most N keyframes (`--track-span N`: do long
  chained-flow tracks carry drift?);
- the scale of the adjustments' Cauchy loss (`--loss-scales`: how much should the residuals
  beyond a pixel count?);
- `--camera-model M` with the intrinsics held: radial distortion refined beside them
  (`simple_radial`: k1; `opencv`: k1, k2, p1, p2), for intrinsics that are nominal rather than
  calibrated for the lens, or none (`pinhole`: the default before k1 was tested beside known
  intrinsics, see "Lens distortion" in benchmarks/README.md); and, for a sequence with a distortion.txt (ingp_fox), its known
  distortion held beside the intrinsics (`--distortion`), which the other variants leave out;
- `--truth-start`: the adjustment started from the ground-truth poses (scaled to the network's
  path length, so that its depth still fits) instead of the global mapper's: where it ends at
  the default's error, the error is in the observations, not in the start.
`--input` picks a synthetic sequence's video or frames, `--stride` is passed to `flowcam poses`.
`--repeat N` runs the variants N times in turn, so that the stage's time (the last column) is
compared alternating on a machine whose speed drifts.

With `--unknown-intrinsics` the run is made without intrinsics and the variants are the focal
length's sources: set by the feature tracks alone, then held (the default; k1 only where those
tracks determine it), the same with k1 always estimated (`--camera-model simple_radial`), and
refined by all tracks (`--focal-from all`); the focal column is the error against the truth.

The structure column checks the depth against the camera path: every sampled point's track is
triangulated again with the ground-truth poses (and the variant's camera), and the median of
that depth over the variant's own (Sim(3)-scaled) depth is printed: 1 where the points agree in
scale with the trajectory, above 1 where the reconstruction's depth is compressed against its own
camera path (a global-scale depth error that the ATE does not show).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time

import numpy as np
from ablation import default_sequences, intrinsics_option, sequence

from common import add_input_option, parse_with_output


class _Quiet:
    """A reporter that ignores progress and warnings."""

    import contextlib

    @contextlib.contextmanager
    def stage(self, name, total=None):
        yield lambda n=1: None

    def warn(self, message):
        pass


FOCAL_FROM_ALL = "focal from all tracks"
TRUTH_START = "truth start"


def variants(shares: list[float], seeds: int, spans: list[int], camera_models: list[str], unknown: bool = False,
             loss_scales: list[float] = (), truth_start: bool = False):
    """(label, confidence share, random seed or None, track span, camera model, loss scale px)."""
    if truth_start and not unknown:
        yield TRUTH_START, 0.0, None, 0, "auto", None
    for scale in loss_scales:
        yield f"loss scale {scale:g} px", 0.0, None, 0, "auto", scale
    if unknown:
        yield "focal from features (default)", 0.0, None, 0, "auto", None
        yield "features, k1 always", 0.0, None, 0, "simple_radial", None
        yield FOCAL_FROM_ALL, 0.0, None, 0, "auto", None
        return
    yield "no cut", 0.0, None, 0, "auto", None
    for share in shares:
        yield f"network {share:g}", share, None, 0, "auto", None
        for seed in range(seeds):
            yield f"random {share:g}", share, seed, 0, "auto", None
    for span in spans:
        yield f"span {span}", 0.0, None, span, "auto", None
    for model in camera_models:
        yield f"camera {model}", 0.0, None, 0, model, None
    yield "distortion.txt", 0.0, None, 0, "auto", None


def truth_start(truth: dict, indices: list[int], network: np.ndarray) -> np.ndarray:
    """The keyframes' ground-truth world_from_cam, scaled to the network's path length (the
    adjustment's first points come from the network's depth, in the network's scale)."""
    poses = np.stack([truth[i] for i in indices]).astype(np.float64)
    length = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    own = np.linalg.norm(np.diff(network[:, :3, 3], axis=0), axis=1).sum()
    poses[:, :3, 3] *= own / max(length, 1e-12)
    return poses


def structure_scale(model, names: list[str], indices: list[int], truth: dict, sim3_scale: float,
                    points: int = 2000) -> float:
    """Median over sampled points of (depth triangulated with the GT poses) / (own depth × Sim(3) scale)."""
    frame_of = dict(zip(names, indices))
    camera = next(iter(model.cameras.values()))
    ids = list(model.points3D)
    ids = [ids[i] for i in np.random.default_rng(0).choice(len(ids), min(points, len(ids)), replace=False)]
    ratios = []
    for point_id in ids:
        point = model.points3D[point_id]
        elements = list(point.track.elements)
        if len(elements) < 3 or any(frame_of[model.images[e.image_id].name] not in truth for e in elements):
            continue
        rows = []
        for e in elements:
            image = model.images[e.image_id]
            x, y = camera.cam_from_img(image.points2D[e.point2D_idx].xy)
            cam_from_world = np.linalg.inv(truth[frame_of[image.name]])[:3]
            rows += [x * cam_from_world[2] - cam_from_world[0], y * cam_from_world[2] - cam_from_world[1]]
        homogeneous = np.linalg.svd(np.array(rows))[2][-1]
        first = model.images[elements[0].image_id]
        z_truth = (np.linalg.inv(truth[frame_of[first.name]]) @ (homogeneous / homogeneous[3]))[2]
        z_own = (first.cam_from_world() * point.xyz)[2] * sim3_scale
        if z_truth > 0 and z_own > 0:
            ratios.append(z_truth / z_own)
    return float(np.median(ratios)) if ratios else float("nan")


def main() -> None:
    from dataclasses import replace

    from flowcam_cli import reconstruction
    from flowcam_cli.evaluation import evaluate_trajectory, read_tum
    from flowcam_cli.summary import Summary

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", nargs="+", default=default_sequences())
    parser.add_argument("--shares", type=float, nargs="*", default=[0.1, 0.25])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--spans", type=int, nargs="*", default=[8, 4, 3])
    parser.add_argument("--camera-models", nargs="*", default=[], choices=("pinhole", "simple_radial", "opencv"))
    parser.add_argument("--loss-scales", type=float, nargs="*", default=[],
                        help="also adjust with these scales (px) of the Cauchy loss, the default's being "
                             "ReconstructionOptions.loss_scale_px")
    parser.add_argument("--unknown-intrinsics", action="store_true",
                        help="run without intrinsics; compare the focal length's sources (see above)")
    parser.add_argument("--truth-start", action="store_true",
                        help="also adjust from the ground-truth poses (is the error the start's or the observations'?)")
    parser.add_argument("--stride", type=int, default=None, help="passed to flowcam poses (default: its keyframes)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="run the variants this many times in turn (medians; the stage's time compared "
                             "alternating, since this machine's speed drifts)")
    add_input_option(parser)
    args, work, rows = parse_with_output(parser, "flowcam-variants-")
    for name in args.sequences:
        source, folder = sequence(name, work, args.input)
        unknown = args.unknown_intrinsics
        out = work / (f"{name}_{'unknown_' if unknown else ''}run" + (f"_stride{args.stride}" if args.stride else "")
                      + ("_frames" if args.input == "frames" else ""))
        if not (out / "summary.json").exists():
            shutil.rmtree(out, ignore_errors=True)
            given = [] if unknown else ["--intrinsics", intrinsics_option(folder)]
            stride = ["--stride", str(args.stride)] if args.stride else []
            subprocess.run([sys.executable, "-m", "flowcam_cli", "poses", str(source), "--out", str(out), *given,
                            *stride, "--quiet"], check=True)
        given_k = (folder / "intrinsics.txt").read_text().split()  # fx fy cx cy width height
        true_focal, true_width = float(given_k[0]), float(given_k[4])
        names = [f"frame_{i:06d}.png" for i in Summary.read(out).indices]
        inputs = reconstruction.ReconstructionInputs.load(out / "work", names, intrinsics_known=not unknown)
        truth = read_tum(folder / "gt_poses.txt")
        results: dict[str, list] = {}
        known = folder / "distortion.txt"
        for label, share, seed, span, camera_model, loss_scale in [
                v for _ in range(args.repeat) for v in variants(args.shares, args.seeds, args.spans, args.camera_models,
                                                                unknown, args.loss_scales, args.truth_start)]:
            if label == "distortion.txt" and not known.exists():
                continue
            distortion = None
            if label == "distortion.txt":  # its first line is a comment
                distortion = tuple(float(v) for line in known.read_text().splitlines()
                                   if not line.startswith("#") for v in line.split())
            variant_inputs = inputs
            if seed is not None:
                confidence = np.random.default_rng(seed).random(inputs.flow_confidence.shape).astype(np.float16)
                variant_inputs = replace(variant_inputs, flow_confidence=confidence)
            scratch = work / f"{name}_variant"
            shutil.rmtree(scratch, ignore_errors=True)
            scratch.mkdir()
            options = reconstruction.ReconstructionOptions(
                init="network" if label == TRUTH_START else "auto", camera_model=camera_model, distortion=distortion,
                flow_confidence=share, track_span=span, focal_from="all" if label == FOCAL_FROM_ALL else "features")
            if loss_scale is not None:
                options = replace(options, loss_scale_px=loss_scale)
            if label == TRUTH_START:
                variant_inputs = replace(variant_inputs, world_from_cam=truth_start(truth, inputs.indices,
                                                                                     inputs.world_from_cam))
            tick = time.perf_counter()
            try:
                rec = reconstruction.reconstruct(variant_inputs, options, scratch, _Quiet())
            except Exception as exc:  # a variant that fails is a result too
                results.setdefault(label, []).append({"error": str(exc)[:120]})
                continue
            seconds = time.perf_counter() - tick
            estimate = {i: rec.world_from_cam[n] for n, i in enumerate(inputs.indices)}
            metrics = evaluate_trajectory(estimate, truth)
            camera, stats = rec.stats.camera, rec.stats
            results.setdefault(label, []).append({
                "ate_pct": metrics["ate_pct_path"], "seconds": seconds, "rot_deg": metrics["rot_err_deg_mean"],
                "structure": structure_scale(rec.model(), names, inputs.indices, truth, metrics["sim3_scale"]),
                "k1": camera.get("k1", 0.0), "rms_px": stats.rms_px,
                "focal_pct": 100 * (camera["fx"] * true_width / inputs.size[0] / true_focal - 1),
                "focal_std_pct": stats.focal_std_pct if stats.focal_std_pct is not None else float("nan"),
                "focal_source": stats.focal_source or "given",
                "verdict": stats.verdict.overall, "steps_cut": stats.details["flow_steps_cut_by_confidence"]})
        for label, runs in results.items():
            good = [r for r in runs if "error" not in r]
            row = {"sequence": name, "variant": label, "runs": len(runs), "failed": len(runs) - len(good)}
            if good:
                for key in ("ate_pct", "rot_deg", "structure", "seconds"):
                    values = [r[key] for r in good]
                    row[key] = float(np.median(values))
                    row[key + "_spread"] = [float(min(values)), float(max(values))]
                for key in ("steps_cut", "k1", "rms_px", "verdict", "focal_pct", "focal_std_pct", "focal_source"):
                    row[key] = good[0][key]
            rows.add(row)
    print("\n| sequence | variant | ATE % (median, spread) | rotation error ° | structure | focal error % | "
          "focal σ % | k1 | RMS px | steps cut | verdict | stage s (median, spread) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "ate_pct" not in r:
            print(f"| {r['sequence']} | {r['variant']} | failed |||||||||")
            continue
        spread = f" ({r['ate_pct_spread'][0]:.3f}–{r['ate_pct_spread'][1]:.3f})" if r["runs"] > 1 else ""
        print(f"| {r['sequence']} | {r['variant']} | {r['ate_pct']:.3f}{spread} | {r['rot_deg']:.3f} | "
              f"{r['structure']:.3f} | {r['focal_pct']:+.2f} | {r.get('focal_std_pct', float('nan')):.2f} | {r['k1']:+.4f} | {r['rms_px']:.3f} | {r['steps_cut']} | "
              f"{r['verdict']} | {r['seconds']:.1f} ({r['seconds_spread'][0]:.1f}–{r['seconds_spread'][1]:.1f}) |")


if __name__ == "__main__":
    main()
