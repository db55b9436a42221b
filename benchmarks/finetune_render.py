"""What test-time fine-tuning buys, and how well the scene re-renders.

    python benchmarks/finetune_render.py [--budgets 0 50 200] [--sequences orbit forward kitti06_f0000-0050]
        [--work DIR] [--resolution 128]

For each sequence (synthetic kinds rendered at 320x240 with exact depth; shared sequences from
../shared/data with their true intrinsics) it runs `flowcam poses` twice (--refine ba and
--refine none), then `flowcam finetune --steps B` from the shipped model for every budget B,
and reports after each budget:

- ATE (% of the GT path, Sim(3)) of the bundle-adjusted and of the feed-forward poses;
- depth error (synthetic only): mean absolute relative error of the written depth maps against
  the renderer's z-depth after one global median scale (the monocular scale is arbitrary);
- novel-view quality: PSNR and SSIM of the held-out keyframes — the last quarter of the keyframes,
  which fine-tuning never sees (`flowcam finetune --hold-out`) and which are not render contexts
  (the first, middle and last of the other keyframes are) — re-rendered by the radiance field at
  their estimated poses at --resolution, against the keyframes; and seconds per rendered frame
  for the radiance field and for the point renderer;
- the fine-tuning wall time.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from flowcam_cli import video
from flowcam_cli.commands.finetune import FinetuneCommand, run_finetune
from flowcam_cli.commands.poses import PosesOptions, run_poses
from flowcam_cli.commands.render import RenderCommand, run_render
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.summary import read_result
from flowcam_cli.training import synthetic

from common import psnr, ssim

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def prepare(name: str, work: Path) -> tuple[Path, Path, str | None]:
    """(video, ground-truth folder, intrinsics argument) for a sequence name."""
    if name in synthetic.TRAJECTORY_KINDS:
        folder = work / f"synthetic_{name}"
        if not (folder / "video.mp4").is_file():
            seq = synthetic.render_sequence(name, "room", n_frames=60, width=320, height=240, seed=77)
            synthetic.write_sequence(seq, folder, overwrite=True)
        return folder / "video.mp4", folder, None
    folder = SHARED / name
    if not folder.is_dir():
        raise SystemExit(f"no sequence {name} in {SHARED}")
    path = work / f"{name}.mp4"
    if not path.is_file():
        fps = {"kitti06_f0000-0050": 10, "7scenes_redkitchen_f0000-0299": 30}.get(name, 10)
        frames = folder / "frames_undistorted" if (folder / "frames_undistorted").is_dir() else folder / "frames"
        video.write_video(path, (f.image for f in video.FrameSource(frames).frames()), fps)
    fx, fy, cx, cy = (folder / "intrinsics.txt").read_text().split()[:4]
    return path, folder, f"{fx},{fy},{cx},{cy}"


def depth_error(out: Path, gt_folder: Path) -> float | None:
    if not (gt_folder / "depth").is_dir():
        return None
    summary = read_result(out)
    ratios, pairs = [], []
    for name, index in zip(summary.images, summary.indices):
        estimate = np.load(out / "depth" / f"{Path(name).stem}.npy")
        truth = np.load(gt_folder / "depth" / f"{index:06d}.npy")
        truth = video.resize_nearest(truth, estimate.shape[::-1])
        valid = (estimate > 0) & (truth > 0)
        pairs.append((estimate[valid], truth[valid]))
        ratios.append(truth[valid] / estimate[valid])
    scale = float(np.median(np.concatenate(ratios)))
    errors = np.concatenate([np.abs(scale * e - t) / t for e, t in pairs])
    return float(errors.mean())


def held_out(count: int) -> int:
    """How many of the last keyframes are held out: a quarter, at least 2."""
    return max(2, count // 4)


def render_quality(out: Path, resolution: int) -> tuple[float, float, float, float]:
    summary = read_result(out)
    indices = summary.indices
    train = len(indices) - held_out(len(indices))
    contexts = sorted({0, train // 2, train - 1})
    timings = {}
    for renderer in ("nerf", "points"):
        record = run_render(out, RenderCommand(
            trajectory="input", renderer=renderer, resolution=resolution, out=out / "render" / f"bench_{renderer}",
            overwrite=True, context=",".join(str(indices[c]) for c in contexts)))
        timings[renderer] = record["seconds_per_frame"]
        size = tuple(record["size"])
    scores = []
    for i, (name, index) in enumerate(zip(summary.images, indices)):
        if i < train:
            continue
        truth = video.resize(video.read_image(out / "images" / name), size)
        rendered = video.read_image(out / "render" / "bench_nerf" / "frames" / f"{i:06d}.png")
        scores.append((psnr(rendered, truth), ssim(rendered, truth)))
    mean = np.mean(np.array(scores), axis=0) if scores else (float("nan"), float("nan"))
    return float(mean[0]), float(mean[1]), timings["nerf"], timings["points"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budgets", type=int, nargs="+", default=[0, 50, 200])
    parser.add_argument("--sequences", nargs="+", default=["orbit", "forward", "kitti06_f0000-0050"])
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--resolution", type=int, default=128, help="long side of the re-rendered keyframes")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="flowcam_ft_"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    header = (f"{'sequence':<26} {'steps':>5} {'ft s':>6} {'ATE% ba':>8} {'ATE% ff':>8} {'depth rel':>9} "
              f"{'PSNR':>6} {'SSIM':>6} {'s/f nerf':>8} {'s/f pts':>8}")
    print(header)
    print("-" * len(header))
    for name in args.sequences:
        video_path, gt_folder, intrinsics = prepare(name, work)
        gt = read_trajectory(gt_folder)
        base = {}
        for refine in ("ba", "none"):
            out = work / f"{name}_{refine}"
            flags = {"refine": refine, "overwrite": True}
            if intrinsics:
                flags["intrinsics"] = tuple(float(v) for v in intrinsics.split(","))
            run_poses(video_path, out, PosesOptions.from_flags(**flags))
            base[refine] = out
        for budget in args.budgets:
            current = {}
            seconds = 0.0
            for refine, out in base.items():
                target = work / f"{name}_{refine}_ft{budget}"
                if target.exists():
                    shutil.rmtree(target)
                shutil.copytree(out, target)
                if budget > 0:
                    tick = time.perf_counter()
                    keyframes = len(read_result(target).indices)
                    run_finetune(target, FinetuneCommand(
                        steps=budget, checkpoint_every=max(budget, 1), hold_out=held_out(keyframes)))
                    seconds = time.perf_counter() - tick if refine == "ba" else seconds
                current[refine] = target
            ate = {r: evaluate_trajectory(read_trajectory(p), gt)["ate_pct_path"] for r, p in current.items()}
            rel = depth_error(current["ba"], gt_folder)
            p, s, t_nerf, t_points = render_quality(current["ba"], args.resolution)
            row = dict(sequence=name, steps=budget, finetune_s=seconds, ate_ba=ate["ba"], ate_ff=ate["none"],
                       depth_abs_rel=rel, psnr=p, ssim=s, s_per_frame_nerf=t_nerf, s_per_frame_points=t_points)
            rows.append(row)
            print(f"{name:<26} {budget:>5} {seconds:>6.0f} {ate['ba']:>8.3f} {ate['none']:>8.2f} "
                  f"{'-' if rel is None else f'{rel:.3f}':>9} {p:>6.2f} {s:>6.3f} {t_nerf:>8.3f} {t_points:>8.3f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
