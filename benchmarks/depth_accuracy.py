"""Depth-map accuracy against ground truth: the dense multi-view depth against the network's.

    python benchmarks/depth_accuracy.py [--sequences orbit forward pan shake 7scenes] [--finetune 0 50]
        [--methods dense network] [--camera-model auto] [--unknown-intrinsics] [--angles 1 0.5]
        [--neighbours 3 4] [--depth-sizes 0 320] [--points] [--colmap] [--input video|frames] [--seed 7] [--work DIR]
        [--json rows.json]

For every sequence — synthetic "room" scenes of the trajectory kinds forward, orbit, pan and shake
(60 frames at 320x240 rendered by flowcam_cli.training.synthetic, seed `--seed`, exact z-depth), and 7scenes'
first 300 frames with its Kinect depth (`../shared/data/7scenes_redkitchen_f0000-0299/depth/`,
uint16 mm; the depth camera is not registered to the colour camera: its depth is looked up
along each colour pixel's ray through the depth camera's intrinsics, the few-cm baseline between
them is left, so read those rows at the 5-10 % level) — it runs `flowcam poses` (on the synthetic
clip's mp4v video, lossy, or with `--input frames` its lossless frames) with the true
intrinsics (or, with `--unknown-intrinsics`, without any) twice, `--depth-method dense` (the
default) and `--depth-method network` (`--methods` picks), with `--camera-model` passed on, and,
for each `--finetune` budget above 0, `flowcam finetune` on both results.

Scores every keyframe's depth map (depth/STEM.npy; pixels where both are valid) against the
ground truth resized to the map's size by nearest neighbour, with
- one global scale: the Sim(3) scale of the trajectory's alignment to the ground truth (the
  scale a user actually gets), and
- per-frame median scaling (the shape alone);
absolute relative error, RMSE (GT units) and the share of pixels within 1.25x (δ < 1.25), the
means over keyframes, and the share of pixels the dense depth measured (the rest is the
network's depth, scaled). `--points` also scores each run's sparse points (sparse/0, at the
pixels they are observed in) the same way, and `--colmap` those of COLMAP's global mapper run on
the same frames (compare_colmap.py's settings; with or without the intrinsics like flowcam):
the reconstruction's own geometry against the ground truth, before any depth map, so that a
scale gap shared by both tools shows as one. Time per keyframe is the depth stage's, from summary.json. The scale
gap is the median over keyframes of the per-frame median scale divided by the global one: 1 where
the depth agrees in scale with the trajectory, above 1 where the reconstruction's depth is
compressed against its own camera path (which no per-frame shape can show). `--angles` computes
each dense run's depth again in this process with other minimum triangulation angles (how the
default was chosen), `--neighbours` with other counts of neighbouring keyframes on each side,
`--depth-sizes` at other map sizes (timed: the dense depth alone), scored
the same way.
"""

from __future__ import annotations

import argparse
import functools
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from flowcam_cli import video
from flowcam_cli.depth import read_confidence
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.summary import Summary

from common import SHARED, Rows, add_input_option, add_output_options, synthetic_input, work_folder

SYNTHETIC = ("orbit", "forward", "pan", "shake")


SEED = 7


def synthetic_sequence(kind: str, work: Path, seed: int = SEED) -> Path:
    from flowcam_cli.training import synthetic

    folder = work / f"seq_{kind}_seed{seed}"
    if not (folder / "gt_poses.txt").exists():
        seq = synthetic.render_sequence(kind, "room", n_frames=60, width=320, height=240, seed=seed, motion_scale=1.0)
        synthetic.write_sequence(seq, folder)
    return folder


@functools.lru_cache(maxsize=4)
def _depth_camera_lookup(sequence: Path, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
    """For a sequence whose depth comes from another camera than its colour frames (7scenes: the
    Kinect's depth camera, intrinsics in original/camera-intrinsics.txt, 585 px, against the
    colour camera's nominal 525 px in intrinsics.txt), the depth-image pixel (map_x, map_y) on
    each colour pixel's ray at `shape` (height, width); None for one camera. The few-centimetre
    baseline between the two cameras is left (see the sequence's SOURCE.md)."""
    depth_camera = sequence / "original" / "camera-intrinsics.txt"
    if not depth_camera.exists():
        return None
    fxd, _, cxd, _, fyd, cyd = np.loadtxt(depth_camera)[:2].ravel()
    fx, fy, cx, cy, width, height = np.loadtxt(sequence / "intrinsics.txt")[:6]
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    u = (cols + 0.5) * width / shape[1] - 0.5  # the colour camera's pixel (full size) of each map pixel
    v = (rows + 0.5) * height / shape[0] - 0.5
    return (cxd + fxd * (u - cx) / fx).astype(np.float32), (cyd + fyd * (v - cy) / fy).astype(np.float32)


def truth_depth(sequence: Path, index: int, shape: tuple[int, int]) -> np.ndarray:
    """The ground-truth z-depth of a frame at `shape` (height, width), by nearest neighbour,
    looked up along the colour camera's rays where the depth has a camera of its own
    (`_depth_camera_lookup`)."""
    import cv2

    truth_file = sequence / "depth" / f"{index:06d}.npy"
    if truth_file.exists():
        truth = np.load(truth_file).astype(np.float32)
    else:
        truth = cv2.imread(str(sequence / "depth" / f"{index:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    lookup = _depth_camera_lookup(sequence, tuple(shape))
    if lookup is None:
        return video.resize_nearest(truth, (shape[1], shape[0]))
    return cv2.remap(truth, *lookup, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


CONFIDENCE_BINS = (0.0, 0.15, 0.25, 0.5, 0.75, 1.01)  # 0.15–0.25 holds the network's fill (0.2)


def score_maps(maps, sequence: Path, sim3_scale: float) -> dict:
    """maps: (frame index, estimated depth[, confidence in [0, 1]]) -> the global/median-scale
    scores and the scale gap; with confidences also "confident": the global-scale scores of the
    pixels at or above `depth.CONFIDENT` and their share of the valid pixels, and
    "by_confidence": the share and global-scale abs-rel of the pixels in each of CONFIDENCE_BINS
    (does a higher confidence mean a smaller error?)."""
    from flowcam_cli.depth import CONFIDENT

    rows = {"global": [], "median": [], "confident": []}
    gaps, shares = [], []
    binned = [[] for _ in CONFIDENCE_BINS[:-1]]  # per confidence bin, per map: (its pixels, their summed
    # abs-rel at the global scale, the map's valid pixels)
    for index, estimate, *confidence in maps:
        truth = truth_depth(sequence, index, estimate.shape)
        ok = (estimate > 0) & (truth > 0)
        if ok.sum() < 100:
            continue
        median_scale = float(np.median(truth[ok] / estimate[ok]))
        gaps.append(median_scale / sim3_scale)
        masks = {"global": ok, "median": ok}
        if confidence:
            masks["confident"] = ok & (confidence[0] >= CONFIDENT)
            shares.append(float(masks["confident"].sum() / ok.sum()))
            error = np.abs(estimate * sim3_scale - truth) / np.maximum(truth, 1e-9)
            for n, (low, high) in enumerate(zip(CONFIDENCE_BINS[:-1], CONFIDENCE_BINS[1:])):
                inside = ok & (confidence[0] >= low) & (confidence[0] < high)
                binned[n].append((int(inside.sum()), float(error[inside].sum()), int(ok.sum())))
        for kind, mask in masks.items():
            if not mask.any():
                continue
            factor = median_scale if kind == "median" else sim3_scale
            e, g = estimate[mask] * factor, truth[mask]
            rows[kind].append((float(np.mean(np.abs(e - g) / g)), float(np.sqrt(np.mean((e - g) ** 2))),
                               float(np.mean(np.maximum(e / g, g / e) < 1.25))))
    result = {kind: dict(zip(("abs_rel", "rmse", "delta_125"), np.mean(r, axis=0).tolist())) for kind, r in rows.items()
              if r}
    if shares:
        none = dict.fromkeys(("abs_rel", "rmse", "delta_125"), float("nan"))  # no confident pixel anywhere
        result["confident"] = {**result.get("confident", none), "share": float(np.mean(shares))}
        result["by_confidence"] = []
        for low, high, per_map in zip(CONFIDENCE_BINS[:-1], CONFIDENCE_BINS[1:], binned):
            pixels, error, valid = (sum(values) for values in zip(*per_map))
            result["by_confidence"].append({"from": low, "below": high, "share": pixels / max(valid, 1),
                                            "abs_rel": error / pixels if pixels else None})
    return {**result, "scale_gap": float(np.median(gaps))}


def point_maps(model_dir: Path, frame_of: dict[str, int] | None = None):
    """A COLMAP model's points as sparse depth maps: per registered image, (frame index, a map at
    its camera's size holding each observed point's z-depth at the pixel it is observed in, 0
    elsewhere); the frame index from `frame_of` (image name → frame) or from the name's digits."""
    import pycolmap

    from flowcam_cli.colmap import frame_index_from_name, observations_by_image

    model = pycolmap.Reconstruction(str(model_dir))
    for image, _, _, xy, local in observations_by_image(model):
        camera, z = model.cameras[image.camera_id], local[:, 2]
        col, row = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)  # COLMAP: pixel centres at +0.5
        inside = (z > 0) & (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
        depth = np.zeros((camera.height, camera.width), np.float32)
        depth[row[inside], col[inside]] = z[inside]
        yield (frame_of[image.name] if frame_of and image.name in frame_of else frame_index_from_name(image.name)), depth


def point_scores(model_dir: Path, sequence: Path, frame_of: dict[str, int] | None = None) -> dict:
    """A model's sparse points scored as depth like `scores` (the pixels they are observed in),
    with its own trajectory's Sim(3) scale: how far the reconstruction's geometry itself, before
    any depth map, agrees with the depth ground truth in the scale a user gets."""
    from flowcam_cli.colmap import read_world_from_cam

    alignment = evaluate_trajectory(read_world_from_cam(model_dir, frame_of), read_trajectory(sequence))
    return {**score_maps(point_maps(model_dir, frame_of), sequence, alignment["sim3_scale"]),
            "ate_pct": alignment["ate_pct_path"]}


def colmap_points(sequence: Path, work: Path, known: bool) -> dict:
    """COLMAP's global mapper (compare_colmap.py's child: SIFT, sequential matching, 640 px) on
    the sequence's frames, its points scored by `point_scores`: the depth the reference SfM's
    geometry gives with its own trajectory's scale."""
    from compare_colmap import frame_files, read_intrinsics, run_colmap

    fx, fy, cx, cy, width, height = read_intrinsics(sequence)
    row = run_colmap({"frames": frame_files(sequence / "frames"), "size": (width, height), "K": (fx, fy, cx, cy),
                      "seq_dir": sequence}, known, 640, work, mapper="global")
    if "error" in row:
        raise SystemExit(f"COLMAP failed on {sequence.name}: {row['error']}")
    return {**point_scores(Path(row["colmap"]["model"]), sequence), "seconds": row.get("wall_s"),
            "keyframes": row["colmap"]["registered"]}


def scores(out: Path, sequence: Path) -> dict:
    summary = Summary.read(out)
    alignment = evaluate_trajectory(read_trajectory(out), read_trajectory(sequence))
    def keyframe(name: str, index: int) -> tuple:
        depth = np.load(out / "depth" / f"{Path(name).stem}.npy")
        return index, depth, read_confidence(out / "depth", name, depth.shape)

    maps = (keyframe(name, index) for name, index in zip(summary.images, summary.indices))
    depth = summary.depth
    return {**score_maps(maps, sequence, alignment["sim3_scale"]),
            "seconds_per_keyframe": depth.get("seconds_per_keyframe"), "measured_share": depth.get("measured_share"),
            "ate_pct": alignment["ate_pct_path"], "keyframes": summary.frames_total}


def variant(out: Path, sequence: Path, *, angle: float | None = None, neighbours: int | None = None,
            long_side: int = 0) -> dict:
    """The dense depth computed again in this process on the run's own stages with another
    minimum triangulation angle (`DepthOptions.min_angle_deg`), count of neighbours
    (`DepthOptions.neighbours`) or map size (`--depth-size`), timed
    (the dense depth alone, no files written, on every core) and scored like `scores`; the run's
    files are left as they are."""
    import time
    from dataclasses import replace

    from threadpoolctl import threadpool_limits

    from flowcam_cli import colmap, depth
    from flowcam_cli.flow import FlowSet
    from flowcam_cli.inference import Inference
    from flowcam_cli.keyframes import KeyframeSet
    from flowcam_cli.reconstruction import Reconstruction
    from flowcam_cli.runtime import available_cores

    work = out / "work"
    keyframes, flows = KeyframeSet.load(work / "keyframes"), FlowSet.load(work / "flow")
    inference, rec = Inference.load(work / "inference"), Reconstruction.load(work / "reconstruction")
    model = rec.model()
    size = keyframes.working_size
    observations = colmap.point_observations(model, len(keyframes.indices))
    factors = [depth.point_scale(d, xy, z, size) for d, (xy, z) in zip(inference.depth, observations)]
    options = depth.DepthOptions(depth_size=long_side)
    if angle is not None:
        options = replace(options, min_angle_deg=angle)
    if neighbours is not None:
        options = replace(options, neighbours=neighbours)
    tick = time.perf_counter()
    with threadpool_limits(1, user_api="blas"):  # as the depth stage runs it
        maps = list(depth.dense_depth(flows, rec.world_from_cam, colmap.read_camera(model), inference.depth, factors,
                                  options, size=size, piece=depth.piece_of_frames(rec.pieces, len(keyframes.indices)),
                                  workers=available_cores(), point_depths=[z for _, z in observations]))
    seconds = (time.perf_counter() - tick) / max(len(maps), 1)
    estimate = {index: rec.world_from_cam[n] for n, index in enumerate(keyframes.indices)}
    alignment = evaluate_trajectory(estimate, read_trajectory(sequence))
    return {**score_maps(((index, filled, confidence) for index, (_, filled, confidence) in zip(keyframes.indices, maps)),
                         sequence, alignment["sim3_scale"]),
            "seconds_per_keyframe": seconds, "measured_share": float(np.mean([(m > 0).mean() for m, *_ in maps])),
            "ate_pct": alignment["ate_pct_path"], "keyframes": len(keyframes.indices)}


def flowcam(*args: str) -> None:
    done = subprocess.run([sys.executable, "-m", "flowcam_cli", *args, "--quiet"], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"flowcam {' '.join(args)} failed:\n{done.stderr[-2000:]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", nargs="+", default=[*SYNTHETIC, "7scenes"])
    parser.add_argument("--finetune", type=int, nargs="+", default=[0])
    parser.add_argument("--methods", nargs="+", choices=("dense", "network"), default=["dense", "network"])
    parser.add_argument("--camera-model", default="auto", help="passed to flowcam poses")
    parser.add_argument("--unknown-intrinsics", action="store_true",
                        help="run flowcam without the sequence's intrinsics (a nominal calibration held as given "
                             "can leave the depth out of scale with the camera path; estimated, it need not)")
    parser.add_argument("--seed", type=int, default=SEED,
                        help=f"the synthetic clips' seed (default {SEED}, the clips the README reports; the depth "
                             "settings were chosen on seed 1, compare_colmap.py's clips)")
    parser.add_argument("--angles", type=float, nargs="*", default=[],
                        help="also compute the dense depth again on each dense run's stages with these minimum "
                             "triangulation angles (degrees), before any fine-tuning")
    parser.add_argument("--neighbours", type=int, nargs="*", default=[],
                        help="also compute the dense depth again on each dense run's stages with these counts of "
                             "neighbouring keyframes on each side, before any fine-tuning")
    parser.add_argument("--depth-sizes", type=int, nargs="*", default=[],
                        help="also compute the dense depth again on each dense run's stages at these --depth-size "
                             "values (long side in pixels; 0: the working size), timed in this process")
    parser.add_argument("--points", action="store_true",
                        help="also score each run's sparse points (sparse/0) as depth, with its trajectory's scale")
    parser.add_argument("--colmap", action="store_true",
                        help="also run COLMAP's global mapper on each sequence's frames (with the intrinsics, or "
                             "without them with --unknown-intrinsics) and score its points the same way")
    add_input_option(parser)
    add_output_options(parser)
    args = parser.parse_args()
    work = work_folder(args.work, "flowcam-depth-")
    rows = Rows(args.json)
    for name in args.sequences:
        if name == "7scenes":
            sequence = SHARED / "7scenes_redkitchen_f0000-0299"
            if not sequence.is_dir():
                print(f"skipping 7scenes: {sequence} is not here")
                continue
            source = sequence / "frames"
        else:
            sequence = synthetic_sequence(name, work, args.seed)
            source = synthetic_input(sequence, args.input)
        k = (sequence / "intrinsics.txt").read_text().split()
        if args.colmap:
            colmap_label = "COLMAP global, points" + (", no intrinsics" if args.unknown_intrinsics else "")
            rows.add({"sequence": name, "depth": colmap_label, "camera_model": "colmap", "finetune_steps": 0,
                      **colmap_points(sequence, work / f"{name}_colmap{'_unknown' if args.unknown_intrinsics else ''}",
                                      known=not args.unknown_intrinsics)})
        for method in args.methods:
            suffix = ("_unknown" if args.unknown_intrinsics else "") + ("_frames" if args.input == "frames" else "")
            out = work / f"{name}_{method}{suffix}"
            shutil.rmtree(out, ignore_errors=True)
            given = [] if args.unknown_intrinsics else ["--intrinsics", ",".join(k[:4])]
            flowcam("poses", str(source), "--out", str(out), *given, "--depth-method", method,
                    "--camera-model", args.camera_model)
            label = f"{method}, no intrinsics" if args.unknown_intrinsics else method
            if args.input == "frames" and name != "7scenes":
                label += ", frames"
            if method == "dense":
                for angle in args.angles:
                    rows.add({"sequence": name, "depth": f"dense, {angle:g}°", "camera_model": args.camera_model,
                              "finetune_steps": 0, **variant(out, sequence, angle=angle)})
                for count in args.neighbours:
                    rows.add({"sequence": name, "depth": f"dense, {count} neighbours", "finetune_steps": 0,
                              "camera_model": args.camera_model, **variant(out, sequence, neighbours=count)})
                for long_side in args.depth_sizes:
                    rows.add({"sequence": name, "depth": f"dense, --depth-size {long_side}", "finetune_steps": 0,
                              "camera_model": args.camera_model, **variant(out, sequence, long_side=long_side)})
            if args.points and method == args.methods[0]:
                run = Summary.read(out)
                rows.add({"sequence": name, "depth": label.replace(method, "points", 1), "camera_model": args.camera_model,
                          "finetune_steps": 0,
                          **point_scores(out / "sparse" / "0", sequence, dict(zip(run.images, run.indices)))})
            for budget in args.finetune:
                if budget:
                    flowcam("finetune", str(out), "--steps", str(budget))
                row = {"sequence": name, "depth": label, "camera_model": args.camera_model, "finetune_steps": budget,
                       **scores(out, sequence)}
                rows.add(row)
    print("\n| sequence | depth | fine-tune steps | abs-rel (global scale) | RMSE | δ<1.25 | abs-rel (median scale) | "
          "δ<1.25 | scale gap | measured pixels | confident pixels: share, abs-rel, δ<1.25 (global scale) | "
          "s per keyframe |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        g, m = r["global"], r["median"]
        measured = f"{100 * r['measured_share']:.0f} %" if r.get("measured_share") is not None else "–"
        seconds = f"{r['seconds_per_keyframe']:.2f}" if r.get("seconds_per_keyframe") is not None else "–"
        c = r.get("confident")
        confident = f"{100 * c['share']:.0f} %, {c['abs_rel']:.3f}, {c['delta_125']:.3f}" if c else "–"
        print(f"| {r['sequence']} | {r['depth']} | {r['finetune_steps']} | {g['abs_rel']:.3f} | {g['rmse']:.3f} | "
              f"{g['delta_125']:.3f} | {m['abs_rel']:.3f} | {m['delta_125']:.3f} | {r['scale_gap']:.3f} | {measured} | "
              f"{confident} | {seconds} |")
    print_confidence_bins(rows)


def print_confidence_bins(rows) -> None:
    """The global-scale abs-rel and share of the pixels in each confidence bin, per row."""
    with_bins = [r for r in rows if r.get("by_confidence")]
    if not with_bins:
        return
    bins = with_bins[0]["by_confidence"]
    print("\n| sequence | depth | " + " | ".join(f"confidence {b['from']:g}–{min(b['below'], 1):g}" for b in bins) + " |")
    print("|---|---|" + "---|" * len(bins))
    for r in with_bins:
        cells = [f"{b['abs_rel']:.3f} ({100 * b['share']:.0f} %)" if b["abs_rel"] is not None else "–"
                 for b in r["by_confidence"]]
        print(f"| {r['sequence']} | {r['depth']} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
