"""Feed-forward pose error of a FlowCam checkpoint (no bundle adjustment), with the paper's
ablation (no confidence weights), and forward-pass time per frame on this CPU.

    python benchmarks/model_eval.py [--model CKPT ...] [--seeds 2] [--no-shared] [--sequences NAME ...]

Held-out synthetic sequences (seeds far from any used in training) of every moving trajectory
kind in both scene types, and the shared real sequences (../shared/data, known intrinsics) go
through the same stages as `flowcam poses --refine none`: dynamic keyframes, DIS flow, the
network at its training resolution in Sim(3)-chained windows. Reported per sequence: keyframes,
Sim(3) ATE (% of the GT path), mean relative rotation error (degrees) with and without the
confidence weights, and seconds per keyframe of the network (encoder, pose solve, 64-px depth).
Several --model checkpoints are scored on the same sequences, one table each and a last table of
the means side by side; `--sequences` keeps the sequences whose name starts with one of the
given words (e.g. `kitti06 7scenes`, or `synthetic` for all synthetic ones).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from flowcam_cli import video
from flowcam_cli.evaluation import evaluate_trajectory, read_tum
from flowcam_cli.keyframes import select_keyframes
from flowcam_cli.model import load_checkpoint
from flowcam_cli.training import synthetic

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def sequences(seeds: int, shared: bool, keep=lambda name: True):
    """(name, images, frame indices, K, ground truth) of each sequence whose name `keep` accepts."""
    for kind in ("forward", "orbit", "pan", "shake"):
        for scene in synthetic.SCENE_KINDS:
            for s in range(seeds):
                if not keep(f"synthetic {kind}/{scene}/{s}"):
                    continue
                seq = synthetic.render_sequence(kind, scene, n_frames=60, width=320, height=240, seed=90_000 + s)
                gt = {i: m for i, m in enumerate(seq.world_from_cam)}
                yield f"synthetic {kind}/{scene}/{s}", list(seq.images), list(range(60)), seq.intrinsics, gt
    if shared and SHARED.is_dir():
        for folder in sorted(p for p in SHARED.iterdir() if (p / "gt_poses.txt").is_file() and keep(p.name)):
            frames_dir = folder / "frames_undistorted" if (folder / "frames_undistorted").is_dir() else folder / "frames"
            frames = list(video.FrameSource(frames_dir).frames())
            fx, fy, cx, cy, w, h = map(float, (folder / "intrinsics.txt").read_text().split()[:6])
            k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
            yield folder.name, [f.image for f in frames], [f.index for f in frames], k, read_tum(folder / "gt_poses.txt")


def run(model, checkpoint, images, indices, intrinsics, gt, use_confidence):
    """The stages of `flowcam poses --refine none` up to the network, in a scratch folder."""
    import tempfile

    from flowcam_cli import network
    from flowcam_cli.arrays import DiskArray
    from flowcam_cli.flow import compute_flow_set, make_flow_estimator
    from flowcam_cli.keyframes import working_size_for

    size = working_size_for(images[0].shape[1], images[0].shape[0], None)
    thumbs = [video.to_gray(video.resize(im, video.working_size(size[0], size[1], 160))) for im in images]
    choice = select_keyframes(thumbs)
    with tempfile.TemporaryDirectory(prefix="model-eval-") as tmp:
        tmp = Path(tmp)
        stack = DiskArray.create(tmp / "images.npy", (len(choice.positions), size[1], size[0], 3), np.uint8)
        for k, p in enumerate(choice.positions):
            stack.write(k, video.resize(images[p], size))
        flows = compute_flow_set(stack, make_flow_estimator("dis", preset="fine"), tmp)
        k_working = video.scale_intrinsics(intrinsics, (images[0].shape[1], images[0].shape[0]), size)
        clips = network.NetworkClips(stack, flows, checkpoint, "cpu")
        tick = time.perf_counter()
        world, _, _, _, _ = network.infer_windows(model, clips, k_working, window=15, overlap=3, depth_size=64,
                                                  use_confidence=use_confidence)
        seconds = (time.perf_counter() - tick) / len(choice.positions)
    estimate = {indices[p]: m for p, m in zip(choice.positions, world)}
    metrics = evaluate_trajectory(estimate, gt)
    return len(choice.positions), metrics["ate_pct_path"], metrics["rpe_rot_deg_mean"], seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, nargs="+", default=[None],
                        help="checkpoint(s) (default: the shipped model)")
    parser.add_argument("--seeds", type=int, default=2, help="synthetic sequences per kind and scene")
    parser.add_argument("--no-shared", action="store_true", help="skip ../shared/data")
    parser.add_argument("--sequences", nargs="+", default=None, help="only sequences whose name starts so")
    args = parser.parse_args()
    torch.set_grad_enabled(False)
    chosen = list(sequences(args.seeds, not args.no_shared,
                            lambda name: args.sequences is None or any(name.startswith(w) for w in args.sequences)))
    means = {}
    for path in args.model:
        checkpoint = load_checkpoint(path)
        model = checkpoint.model
        label = f"{path or 'shipped default'} (step {checkpoint.step})"
        print(f"model: {label}; feed-forward only, no bundle adjustment")
        header = f"{'sequence':<34} {'kf':>4} {'ATE %':>8} {'RPE deg':>8} {'ATE % -conf':>12} {'RPE -conf':>10} {'s/kf':>6}"
        print(header)
        print("-" * len(header))
        rows = {}
        for name, images, indices, intrinsics, gt in chosen:
            n, ate, rpe, sec = run(model, checkpoint, images, indices, intrinsics, gt, True)
            _, ate_nc, rpe_nc, _ = run(model, checkpoint, images, indices, intrinsics, gt, False)
            kind = name.split("/")[0] if name.startswith("synthetic") else name
            rows.setdefault(kind, []).append((ate, rpe, ate_nc, rpe_nc, sec))
            print(f"{name:<34} {n:>4} {ate:>8.2f} {rpe:>8.3f} {ate_nc:>12.2f} {rpe_nc:>10.3f} {sec:>6.3f}", flush=True)
        print("-" * len(header))
        for kind, values in rows.items():
            mean = np.mean(np.array(values), axis=0)
            means.setdefault(kind, []).append(mean)
            print(f"{'mean ' + kind:<34} {'':>4} {mean[0]:>8.2f} {mean[1]:>8.3f} {mean[2]:>12.2f} {mean[3]:>10.3f} {mean[4]:>6.3f}")
        print()
    if len(args.model) > 1:
        print("ATE % / RPE deg (with the confidence weights), one column per --model in order")
        for kind, values in means.items():
            print(f"{kind:<34} " + "  ".join(f"{m[0]:>6.2f} / {m[1]:.3f}" for m in values))


if __name__ == "__main__":
    main()
