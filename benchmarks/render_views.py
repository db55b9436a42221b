"""Novel views of keyframes the renderer never saw: PSNR, SSIM, unfilmed share, seconds a view.

    python benchmarks/render_views.py [--sequences NAME ...] [--every 4] [--renderers ibr nerf points]
        [--reuse] [--work DIR] [--json F]

For each sequence (default: the synthetic forward, orbit, pan and shake, kitti06, 7scenes and
ingp_fox) it runs `flowcam poses` with the true intrinsics (or, with --reuse, takes the result
already in --work), then withholds every n-th keyframe of sparse/0 (--every; never the first or
the last) from every renderer's sources and re-renders it at its own estimated camera:

- `ibr` (the default renderer) at the working size, from the nearest other keyframes;
- `nerf`, the radiance field at its 128 px, from the 3 nearest other keyframes as context;
- `points`, the other keyframes' depth maps splatted, at the working size.

Each view is scored against the withheld keyframe's own image at the view's size: PSNR (over
every pixel, unfilmed ones included), SSIM (grey, Gaussian window) and, for ibr, PSNR after
shrinking both to nerf's 128 px (the same size as the radiance field's score). "unseen" is the
share of the view no source's surface reached (ibr; depth 0 for points). Seconds a view: the
renderer alone, on this machine, with nothing else running (run it on an idle machine).

Issue 31's targets: ibr at least 3 dB over the 128-px radiance field on every sequence; >= 25 dB
on the synthetic orbit; >= 20 dB on kitti06 and 7scenes; >= 2 views a second at 640x480.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from common import parse_with_output, psnr, ssim
from compare_colmap import prepare_sequence

DEFAULT = ["synthetic_forward", "synthetic_orbit", "synthetic_pan", "synthetic_shake", "kitti06_f0000-0050",
           "7scenes_redkitchen_f0000-0299", "ingp_fox"]
RENDERERS = ("ibr", "nerf", "points")


def held_out(piece: list[int], every: int) -> tuple[list[int], list[int]]:
    """(withheld, sources): every n-th keyframe position of `piece` withheld, never the first or last."""
    withheld = [k for i, k in enumerate(piece) if i % every == every // 2 and 0 < i < len(piece) - 1]
    return withheld, [k for k in piece if k not in withheld]


def score(views, truths, sizes=None) -> dict:
    """PSNR, SSIM and (if `sizes`) PSNR at nerf's size of rendered views against their truths."""
    from flowcam_cli import video

    rows = [(psnr(v, t), ssim(v, t)) for v, t in zip(views, truths)]
    out = {"psnr": float(np.mean([r[0] for r in rows])), "ssim": float(np.mean([r[1] for r in rows]))}
    if sizes:
        out["psnr_128"] = float(np.mean([psnr(video.resize(v, s), video.resize(t, s))
                                         for v, t, s in zip(views, truths, sizes)]))
    return out


def run_sequence(scene, every: int, renderers: list[str]) -> list[dict]:
    from flowcam_cli import render, video
    from flowcam_cli.commands.render import NERF_LONG_SIDE, render_intrinsics, scaled_size

    withheld, sources = held_out(scene.piece, every)
    world = scene.world[sources]
    truths = [scene.keyframes.images[k] for k in withheld]
    size, k = scene.size, scene.intrinsics
    small = scaled_size(size, str(NERF_LONG_SIDE))
    rows = []
    for renderer in renderers:
        tick = time.perf_counter()
        if renderer == "ibr":
            views = list(render.render_blended(scene.source_loader(sources), world, scene.world[withheld], k, size))
            seconds = time.perf_counter() - tick
            row = score([v.rgb for v in views], truths, [small] * len(views))
            row["unseen"] = float(np.mean([v.unseen_share for v in views]))
        elif renderer == "points":
            views = list(render.render_points(
                (scene.keyframes.images[s] for s in sources), (np.load(scene.depth_file(s)) for s in sources),
                world, k, scene.world[withheld], k, size, stride=render.point_stride(len(sources), size)))
            seconds = time.perf_counter() - tick
            row = score([v[0] for v in views], truths)
            row["unseen"] = float(np.mean([(v[1] <= 0).mean() for v in views]))
        else:
            views, seconds = nerf_views(scene, sources, withheld, render_intrinsics(k, size, small), small)
            row = score(views, [video.resize(t, small) for t in truths])
        rows.append({"renderer": renderer, "views": len(withheld), "size": list(small if renderer == "nerf" else size),
                     "s_per_view": seconds / max(len(withheld), 1), **row})
    return rows


def nerf_views(scene, sources: list[int], withheld: list[int], render_k: np.ndarray, size: tuple[int, int]):
    """The radiance field's views of the withheld keyframes, each from its 3 nearest sources."""
    from flowcam_cli import ibr, render
    from flowcam_cli.flow import FlowSet
    from flowcam_cli.model import load_checkpoint
    from flowcam_cli.network import NetworkClips
    from flowcam_cli.runtime import model_path

    checkpoint = load_checkpoint(model_path(scene.summary.settings.get("model")), device="cpu")
    clips = NetworkClips(scene.keyframes.images, FlowSet.load(scene.folder / "work" / "flow"), checkpoint, "cpu")
    world = scene.world[sources]
    spacing = ibr.source_spacing(world)
    views, seconds = [], 0.0
    for k in withheld:
        contexts = sorted(sources[i] for i in ibr.nearest_sources(world, scene.world[k], 3, spacing))
        tick = time.perf_counter()
        rgb, _ = next(render.render_radiance_field(checkpoint.model, clips, contexts, scene.world, scene.intrinsics,
                                                   scene.world[k][None], render_k, size,
                                                   scene.summary.network_to_scene or 1.0))
        seconds += time.perf_counter() - tick
        views.append(rgb)
    return views, seconds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=DEFAULT)
    parser.add_argument("--every", type=int, default=4, help="withhold every n-th keyframe (default 4)")
    parser.add_argument("--renderers", nargs="+", choices=RENDERERS, default=list(RENDERERS))
    parser.add_argument("--reuse", action="store_true", help="take the poses result already in --work/NAME")
    args, work, rows = parse_with_output(parser, "flowcam_render_")
    from flowcam_cli.commands.poses import PosesOptions, run_poses
    from flowcam_cli.commands.render import load_scene

    if args.every < 2:
        parser.error("--every must be at least 2")
    table = []
    for name in args.sequences:
        seq = prepare_sequence(name, work)
        out = work / seq["name"]
        tick = time.perf_counter()
        if not (args.reuse and (out / "summary.json").is_file()):
            run_poses(Path(seq["flowcam_input"]), out, PosesOptions.from_flags(intrinsics=tuple(seq["K"]),
                                                                                overwrite=True))
        poses_s = time.perf_counter() - tick
        scene = load_scene(out)
        for row in run_sequence(scene, args.every, args.renderers):
            row = {"sequence": seq["name"], "keyframes": len(scene.piece), "poses_s": round(poses_s, 1), **row}
            rows.add(row)
            table.append(row)
    print()
    print(f"{'sequence':<32} {'renderer':<8} {'views':>5} {'size':>9} {'PSNR':>6} {'@128':>6} {'SSIM':>6} "
          f"{'unseen':>7} {'s/view':>7}")
    for r in table:
        at128 = f"{r['psnr_128']:.2f}" if "psnr_128" in r else "-"
        unseen = f"{r['unseen'] * 100:.1f}%" if "unseen" in r else "-"
        print(f"{r['sequence']:<32} {r['renderer']:<8} {r['views']:>5} {r['size'][0]:>4}x{r['size'][1]:<4} "
              f"{r['psnr']:>6.2f} {at128:>6} {r['ssim']:>6.3f} {unseen:>7} {r['s_per_view']:>7.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
