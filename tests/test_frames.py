"""`--frames all` / `--every N`: the frames between the keyframes, registered against the keyframe
model (frames.py), and what the export writes of them."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pycolmap
import pytest

from flowcam_cli import frames, video
from flowcam_cli.commands.poses import PosesOptions
from flowcam_cli.depth import depth_names
from flowcam_cli.errors import ConfigError
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.flow import consistency_mask, consistent_at

from conftest import QUICK, poses, same_cameras


def test_a_frame_is_registered_against_a_keyframe_on_each_side_or_the_two_nearest():
    indices = [0, 4, 9, 15]
    assert frames.neighbours(6, indices, [0, 1, 2, 3]) == [1, 2]
    assert frames.neighbours(17, indices, [0, 1, 2, 3]) == [3, 2]  # past the last keyframe
    assert frames.neighbours(2, indices, [1, 2, 3]) == [1, 2]  # keyframe 0 is in another model
    assert frames.distance_to_segment(np.array([0.5, 1.0, 0]), np.zeros(3), np.array([1.0, 0, 0])) == 1.0
    assert frames.distance_to_segment(np.array([3.0, 0, 0]), np.zeros(3), np.array([1.0, 0, 0])) == 2.0


def test_the_consistency_at_some_pixels_is_the_masks_there():
    rng = np.random.default_rng(0)
    ab = (np.array([2.3, -1.2]) + rng.normal(size=(40, 50, 2)) * 0.3).astype(np.float32)
    ba = (-ab + rng.normal(size=ab.shape) * 0.5).astype(np.float32)
    pixels = np.c_[rng.integers(0, 50, 800), rng.integers(0, 40, 800)]
    mask = consistency_mask(ab, ba)
    assert 0.1 < mask.mean() < 0.9  # both kinds of pixel are there
    assert np.array_equal(consistent_at(ab, ba, pixels), mask[pixels[:, 1], pixels[:, 0]])


def test_the_carried_depth_is_the_keyframes_points_seen_from_the_frame():
    """The frame's depth map: the keyframe's point (its depth lifted where the frame's flow leads)
    as the frame's camera sees it, and the keyframe's confidence there; none where the flow does
    not come back, leaves the image or the keyframe has no depth."""
    import threading

    import cv2

    from flowcam_cli import colmap

    w, h = 16, 12
    k = np.array([[20.0, 0, 8], [0, 18, 6], [0, 0, 1]])
    rng = np.random.default_rng(3)
    depth = rng.uniform(1, 3, (h, w)).astype(np.float32)
    depth[0, :4] = 0  # no depth there
    confidence = rng.uniform(0, 1, (h, w)).astype(np.float32)
    world_kf = np.eye(4)
    world_kf[:3, :3], world_kf[:3, 3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0], [0.3, -0.1, 0.2]
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3], cam_from_world[:3, 3] = cv2.Rodrigues(np.array([-0.05, 0.1, 0.2]))[0], [0.1, 0.2, -0.3]
    to_keyframe = np.broadcast_to(np.array([1.3, -0.6], np.float32), (h, w, 2)).copy()
    to_frame = -to_keyframe
    to_frame[5, 7] += 4.0  # this one does not come back
    context = frames._Context.__new__(frames._Context)
    context.working, context.camera = (w, h), colmap.make_camera("pinhole", (w, h), k)
    context.world, context.k_inv = world_kf[None], np.linalg.inv(k)
    context._centres, context._lock = {}, threading.Lock()
    context.keyframe = lambda kf: (None, depth, confidence)
    context.unrolled_at_keyframe = lambda xy, kf: xy  # a global shutter
    carried, carried_confidence = frames._carried_depth((0, to_frame, to_keyframe), cam_from_world, context)

    rows, cols = np.mgrid[0:h, 0:w]
    target = np.c_[cols.ravel() + 0.5, rows.ravel() + 0.5] + to_keyframe.reshape(-1, 2)
    xyz, has = frames.lift(depth, target, target, world_kf, np.linalg.inv(k), (w, h))
    z = xyz @ cam_from_world[2, :3] + cam_from_world[2, 3]
    good = consistency_mask(to_keyframe, to_frame).ravel() & has & (z > 0)
    assert 0.5 < good.mean() < 1 and not good.reshape(h, w)[6, 6]  # its flow leads next to (5, 7)
    assert np.allclose(carried.ravel(), np.where(good, z, 0), rtol=1e-6)
    assert np.array_equal(carried_confidence.ravel() > 0, good & (frames._sample(confidence, target, (w, h)) > 0))


def test_a_distorted_keyframes_depth_is_read_at_its_own_pixels():
    """The depth stage indexes a map by the camera's own (distorted) pixel and lifts it along that
    pixel's undistorted ray: the points and the carried depth read it there too (pycolmap's own
    unprojection is the reference). With the pinhole pixel read instead, corners move a few pixels
    to another depth and this fails."""
    import threading

    from flowcam_cli import colmap

    w, h = 64, 48
    k = np.array([[40.0, 0, 32], [0, 40, 24], [0, 0, 1]])
    camera = colmap.make_camera("simple_radial", (w, h), k, (0.15,))
    rng = np.random.default_rng(4)
    depth = rng.uniform(1, 3, (h, w)).astype(np.float32)
    confidence = np.ones((h, w), np.float32)
    world_kf = np.eye(4)
    cam_from_world = np.eye(4)
    cam_from_world[:3, 3] = [0.05, -0.02, 0.1]
    to_keyframe = np.broadcast_to(np.array([1.0, -1.0], np.float32), (h, w, 2)).copy()  # onto pixel centres
    context = frames._Context.__new__(frames._Context)
    context.working, context.camera = (w, h), camera
    context.world, context.k_inv = world_kf[None], np.linalg.inv(k)
    context._centres, context._offsets, context._lock = {}, None, threading.Lock()
    context.keyframe = lambda kf: (None, depth, confidence)
    context.unrolled_at_keyframe = lambda xy, kf: xy  # a global shutter
    carried, _ = frames._carried_depth((0, -to_keyframe, to_keyframe), cam_from_world, context)

    rows, cols = np.mgrid[0:h, 0:w]
    target = np.c_[cols.ravel() + 0.5, rows.ravel() + 0.5] + to_keyframe.reshape(-1, 2)
    inside = (target[:, 0] < w) & (target[:, 1] > 0)
    z_there = depth[(target[inside, 1] - 0.5).astype(int), (target[inside, 0] - 0.5).astype(int)]
    points = np.c_[camera.cam_from_img(target[inside]), np.ones(inside.sum())] * z_there[:, None]
    xyz, has = frames.lift(depth, target[inside], colmap.pinhole_pixels(camera, target[inside]), world_kf,
                           np.linalg.inv(k), (w, h))
    assert has.all() and np.allclose(xyz, points, rtol=1e-6, atol=1e-9)
    expected = points @ cam_from_world[2, :3] + cam_from_world[2, 3]
    assert np.allclose(carried.ravel()[inside], expected, rtol=1e-5)
    assert (carried.ravel()[~inside] == 0).all()
    anywhere = rng.uniform([0, 0], [w, h], (5000, 2))  # the undistortion from its map, between the centres too
    off = np.abs(context.pinhole_at(anywhere) - colmap.pinhole_pixels(camera, anywhere)).max(1)
    assert off.max() < 0.2 and np.median(off) < 0.01  # a strong lens on a small image: about 0.1 and 0.002 px


def test_lucas_kanade_refines_a_flows_estimate_to_the_true_match():
    """`refine_matches` takes correspondences a flow got within a pixel to where the texture truly
    moved (a known sub-pixel shift), in the project's pixel convention, and drops those it cannot
    follow or that would move beyond the bound from their estimate."""
    import cv2

    rng = np.random.default_rng(2)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 1.5)
    image_a = np.repeat(np.clip(texture, 0, 255).astype(np.uint8)[..., None], 3, 2)
    shift = np.array([2.3, -1.6])
    image_b = cv2.warpAffine(image_a, np.array([[1, 0, shift[0]], [0, 1, shift[1]]]), (160, 120),
                             flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    start = rng.uniform([20, 20], [140, 100], (200, 2))
    guess = start + shift + rng.uniform(-0.7, 0.7, (200, 2))
    refined, kept = frames.refine_matches(image_a, image_b, start, guess)
    assert kept.mean() > 0.95
    assert np.median(np.abs(refined[kept] - (start[kept] + shift))) < 0.05  # the estimates were 0.35 px off
    assert np.abs(guess - start - shift).mean() > 0.3
    wrong = start + shift + 3.0  # estimates 4.2 px off: nearly all dropped, none kept beyond the bound
    moved, kept = frames.refine_matches(image_a, image_b, start, wrong, max_move_px=2.0)
    assert kept.mean() < 0.1 and (np.linalg.norm(moved[kept] - wrong[kept], axis=1) < 2.0).all()
    assert not frames.refine_matches(image_a, image_b, start, guess, max_move_px=0.01)[1].all()


def test_a_frames_pose_is_refined_as_colmap_refines_it():
    """`refine_pose` minimises COLMAP's loss of an absolute pose: from a camera 1° and 2 % of the
    depth off it ends where pycolmap's own refinement ends (within 1e-5 of the depth) and nearer
    the truth than the start, with a few gross errors among the pixels."""
    import cv2

    from flowcam_cli import colmap

    rng = np.random.default_rng(5)
    k = np.array([[300.0, 0, 160], [0, 310, 120], [0, 0, 1]])
    truth = np.eye(4)
    truth[:3, :3], truth[:3, 3] = cv2.Rodrigues(np.array([0.05, -0.3, 0.1]))[0], [0.2, -0.1, 0.4]
    world = rng.uniform([-2, -1.5, 3], [2, 1.5, 7], (800, 3))
    local = world @ truth[:3, :3].T + truth[:3, 3]
    pixels = local[:, :2] / local[:, 2:] * [300, 310] + [160, 120] + rng.normal(0, 0.5, (800, 2))
    pixels[:40] += rng.uniform(-8, 8, (40, 2))
    start = truth.copy()
    start[:3, :3] = cv2.Rodrigues(np.radians([1.0, 0, 0]))[0] @ truth[:3, :3]
    start[:3, 3] += [0.1, 0, 0]
    refined = frames.refine_pose(start, pixels, world, k)
    camera = colmap.make_camera("pinhole", (320, 240), k)
    theirs = pycolmap.refine_absolute_pose(pycolmap.Rigid3d(pycolmap.Rotation3d(start[:3, :3]), start[:3, 3]), pixels,
                                           world, np.ones(len(world), bool), camera)["cam_from_world"].matrix()

    def centre(pose):
        return -pose[:3, :3].T @ pose[:3, 3]

    assert np.linalg.norm(centre(refined) - centre(theirs)) < 1e-5 * 5
    assert np.abs(refined[:3, :3] - theirs[:3, :3]).max() < 1e-5
    assert np.linalg.norm(centre(refined) - centre(truth)) < 0.1 * np.linalg.norm(centre(start) - centre(truth))
    one_point = frames.refine_pose(start, pixels[:1].repeat(50, 0), world[:1].repeat(50, 0), k)  # no camera from it
    assert np.isfinite(one_point).all()


def test_bilinear_samples_of_many_points_are_exact():
    """remap takes under 32 767 rows: 100 000 samples (a whole depth map's pixels) still come back in order."""
    field = np.arange(300 * 400, dtype=np.float32).reshape(300, 400, 1)
    rows, cols = np.divmod(np.arange(100_000), 400)
    samples = video.sample_bilinear(field, np.c_[cols + 0.5, rows + 0.5])
    assert samples.shape == (100_000, 1)
    assert np.array_equal(samples[:, 0], np.arange(100_000, dtype=np.float32))


def test_frames_options_are_checked():
    with pytest.raises(ConfigError, match="--frames"):
        PosesOptions.from_flags(frames="some").check()
    assert PosesOptions.from_flags(every=3).frames.wanted and not PosesOptions().frames.wanted
    with pytest.raises(ConfigError, match="refine_window"):
        frames.FramesOptions(refine_window=2).check()
    frames.FramesOptions(refine_window=0).check()  # off


@pytest.fixture(scope="module")
def all_frames(small_clip, tmp_path_factory):
    out = tmp_path_factory.mktemp("all_frames") / "out"
    return out, poses(small_clip, out, **QUICK, frames="all", dense_depth=True)


def test_every_frame_gets_a_pose_an_image_and_a_depth_map(all_frames, small_clip, small_result):
    out, summary = all_frames
    folder = small_clip.parent
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert model.num_reg_images() == 24 and summary["frames"]["registered"] == 24 - len(summary["keyframes"]["indices"])
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"frame_{i:06d}.png" for i in range(24)]
    assert len(list((out / "images_2").iterdir())) == 24
    assert len(json.loads((out / "transforms.json").read_text())["frames"]) == 24
    assert len(list((out / "depth").glob("*.npy"))) == 24
    truth = read_trajectory(folder)
    everything = evaluate_trajectory(read_trajectory(out), truth)
    keyframes_only = evaluate_trajectory(read_trajectory(small_result), truth)
    assert len(everything["matched_frames"]) == 24
    assert everything["ate_pct_path"] <= 1.25 * keyframes_only["ate_pct_path"] + 0.05  # the frames between are as good
    # the keyframes' own cameras are those of the keyframe run: the frames are added, nothing moved
    same = {i: read_trajectory(out)[i] for i in summary["keyframes"]["indices"]}
    before = read_trajectory(small_result)
    assert max(np.abs(same[i][:3, 3] - before[i][:3, 3]).max() for i in same) < 1e-6


def test_a_keyframe_result_asked_again_for_every_frame_reuses_its_stages(all_frames, small_clip, small_result,
                                                                         tmp_path):
    """`--frames all --resume` on a keyframe result computes only what the flag changes (the
    frames and the export; the keyframes' depth maps are reused) and writes what a whole run with
    it writes."""
    out = tmp_path / "out"
    shutil.copytree(small_result, out, symlinks=True)
    summary = poses(small_clip, out, **QUICK, frames="all", dense_depth=True, resume=True)
    assert {"keyframes", "flow", "inference", "tracks", "reconstruction", "depth"} <= set(summary["resumed_stages"])
    assert "frames" not in summary["resumed_stages"]
    whole, _ = all_frames
    assert same_cameras(whole, out, tolerance=1e-9)
    for name in ("depth", "images"):
        assert sorted(p.name for p in (out / name).iterdir()) == sorted(p.name for p in (whole / name).iterdir())
    for depth in (whole / "depth").glob("*.npy"):
        assert np.array_equal(np.load(depth), np.load(out / "depth" / depth.name)), depth.name
    # asked again with another export flag: the export alone, the frames' depth maps carried too
    again = poses(small_clip, out, **QUICK, frames="all", dense_depth=True, downscales=0, resume=True)
    assert {"depth", "frames"} <= set(again["resumed_stages"]) and not (out / "images_2").exists()
    assert sorted(p.name for p in (out / "depth").iterdir()) == sorted(p.name for p in (whole / "depth").iterdir())
    for depth in (whole / "depth").glob("*.npy"):
        assert np.array_equal(np.load(depth), np.load(out / "depth" / depth.name)), depth.name


def test_the_dense_workspace_holds_every_frame_with_its_depth(all_frames):
    """--dense-depth with --frames all: COLMAP's dense workspace has every registered frame beside
    the keyframes, each with its image and its own depth map (the one in depth/, at the
    workspace's size), and fuses."""
    out, summary = all_frames
    dense = out / "dense"
    names = sorted(p.name for p in (out / "images").iterdir())
    assert sorted(image.name for image in pycolmap.Reconstruction(str(dense / "sparse")).images.values()) == names
    assert sorted(p.name for p in (dense / "images").iterdir()) == names
    camera = pycolmap.Reconstruction(str(dense / "sparse")).cameras[1]
    frame = next(n for n in names if int(n[6:12]) not in summary["keyframes"]["indices"])
    depth = pycolmap.DepthMap()
    depth.read(str(dense / "stereo" / "depth_maps" / f"{frame}.geometric.bin"))
    ours = video.resize_nearest(np.load(out / "depth" / depth_names(frame)[0]),
                                (camera.width, camera.height))
    theirs = depth.to_array()
    valid = (ours > 0) & (theirs > 0)
    assert valid.mean() > 0.5 and np.allclose(theirs[valid], ours[valid], rtol=1e-5)
    assert summary["dense_workspace"]["fused_points"] > 100


def test_a_registered_frames_depth_is_as_good_as_the_keyframes(all_frames, small_clip):
    """Against the exact depth (one scale per map): the frames' depth, carried from their
    neighbours, is as close as the keyframes' own and covers as much."""
    out, summary = all_frames

    def error(index: int) -> tuple[float, float]:
        estimate = np.load(out / "depth" / f"frame_{index:06d}.npy")
        truth = video.resize_nearest(np.load(small_clip.parent / "depth" / f"{index:06d}.npy").astype(np.float32),
                                     estimate.shape[::-1])
        valid = (estimate > 0) & (truth > 0)
        scaled = estimate[valid] / np.median(estimate[valid] / truth[valid])
        return float(np.median(np.abs(scaled - truth[valid]) / truth[valid])), float(valid.mean())

    keyframes = np.array([error(i) for i in summary["keyframes"]["indices"]])
    between = np.array([error(i) for i in summary["frames"]["indices"]])
    assert np.median(between[:, 0]) <= 1.2 * np.median(keyframes[:, 0]) + 0.01
    assert np.median(between[:, 1]) >= 0.9 * np.median(keyframes[:, 1])


def test_the_flow_back_to_the_keyframe_is_its_own_estimators(all_frames, small_clip):
    """A frame is registered with the flow from each neighbour to it (`estimator`) and the flow
    from it back to the nearer neighbour only (`back_estimator`, the check and the carried
    depth); one thread's copies keep one object where one estimator serves both."""
    from flowcam_cli.depth import DepthMaps
    from flowcam_cli.flow import DISFlow
    from flowcam_cli.keyframes import KeyframeSet
    from flowcam_cli.reconstruction import Reconstruction

    out, summary = all_frames
    keyframes = KeyframeSet.load(out / "work" / "keyframes")
    context = frames._Context(keyframes, Reconstruction.load(out / "work" / "reconstruction"),
                              DepthMaps.load(out / "work" / "depth"), out / "depth")
    frame = next(f for f in video.FrameSource(small_clip).frames(video.FrameRange())
                 if f.index == summary["frames"]["indices"][0])
    calls = {"to": [], "back": []}

    def recording(kind, preset):
        flow = DISFlow(preset)
        return lambda a, b: calls[kind].append((a, b)) or flow(a, b)

    result = context.register(frame, recording("to", "medium"), recording("back", "fast"))
    assert result[0] is None and result[3].shape == result[4].shape
    image = video.resize(frame.image, context.working)
    nearer = min(range(len(keyframes)), key=lambda k: abs(keyframes.indices[k] - frame.index))
    assert len(calls["back"]) == 1 and np.array_equal(calls["back"][0][0], image)
    assert np.array_equal(calls["back"][0][1], keyframes.images[nearer])
    assert len(calls["to"]) == 2 and all(np.array_equal(b, image) for _, b in calls["to"])
    assert np.array_equal(calls["to"][0][0], keyframes.images[nearer])
    assert not np.array_equal(calls["to"][1][0], keyframes.images[nearer])
    one, other = DISFlow("medium"), DISFlow("fast")
    copies = frames.thread_estimators((one, other), workers=2)
    assert copies[0].preset == "medium" and copies[1].preset == "fast" and copies[0] is not one
    shared = frames.thread_estimators((one, one), workers=2)
    assert shared[0] is shared[1] and shared[0] is not one
    assert frames.thread_estimators((one, other), workers=1) == (one, other)


def test_two_threads_give_the_results_of_one(small_clip, tmp_path):
    """The whole run, `--frames all`, on one thread and on two (what a user's default is on a
    multi-core machine; the suite's parallel workers run on one core each): the keyframes, flow
    and matches the same bit for bit, the cameras and depth maps the same up to the order of
    multi-threaded sums."""
    one = poses(small_clip, tmp_path / "one", **QUICK, frames="all", threads=1)
    two = poses(small_clip, tmp_path / "two", **QUICK, frames="all", threads=2)
    assert one["settings"]["threads"] == 1 and two["settings"]["threads"] == 2
    assert one["keyframes"]["indices"] == two["keyframes"]["indices"]
    for stage, name in (("keyframes", "images.npy"), ("flow", "forward_px.npy"), ("flow", "backward_valid.npy")):
        a, b = (np.load(tmp_path / run / "work" / stage / name) for run in ("one", "two"))
        assert np.array_equal(a, b), (stage, name)
    a, b = (np.load(tmp_path / run / "work" / "matches" / "verified.npz") for run in ("one", "two"))
    assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
    assert one["frames"]["registered"] == two["frames"]["registered"] == 24 - len(one["keyframes"]["indices"])
    cameras = [read_trajectory(tmp_path / run) for run in ("one", "two")]
    assert sorted(cameras[0]) == sorted(cameras[1]) == list(range(24))
    centres = [np.stack([c[k][:3, 3] for k in range(24)]) for c in cameras]
    extent = np.ptp(centres[0], axis=0).max()
    assert np.abs(centres[0] - centres[1]).max() < 1e-4 * extent
    for name in sorted(p.name for p in (tmp_path / "one" / "depth").glob("*.npy")):
        a, b = (np.load(tmp_path / run / "depth" / name) for run in ("one", "two"))
        both = (a > 0) & (b > 0)
        assert both.sum() >= 0.99 * max((a > 0).sum(), (b > 0).sum()) > 0, name
        assert np.median(np.abs(a - b)[both] / b[both]) < 1e-3, name


def test_every_nth_frame(small_clip, tmp_path):
    summary = poses(small_clip, tmp_path / "out", **QUICK, every=3)
    extra = summary["frames"]["indices"]
    assert extra and all(i % 3 == 0 for i in extra)
    assert not set(extra) & set(summary["keyframes"]["indices"])
    model = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0"))
    assert model.num_reg_images() == len(extra) + len(summary["keyframes"]["indices"])


def test_finetune_of_an_all_frames_result_registers_the_frames_again(all_frames, tmp_path):
    """Fine-tuning moves the keyframe cameras, so the frames are registered again against them,
    from the input video: the same frames, in the model and transforms.json, each with its depth."""
    import shutil

    from flowcam_cli.commands.finetune import FinetuneCommand, run_finetune
    from flowcam_cli.summary import read_result

    out, _ = all_frames
    summary = read_result(out)
    copy = tmp_path / "copy"
    shutil.copytree(out, copy, symlinks=True)
    result = run_finetune(copy, FinetuneCommand(steps=1, checkpoint_every=1))
    after = read_result(copy)
    assert result.summary.frames and after.frames["indices"] == summary.frames["indices"]
    assert not any("--frames all" in w for w in after.warnings)
    model = pycolmap.Reconstruction(str(copy / "sparse" / "0"))
    written = {image.name for image in model.images.values()}
    assert written == set(after.images) | set(after.frames["images"])
    transforms = json.loads((copy / "transforms.json").read_text())
    assert len(transforms["frames"]) == len(written)
    for name in after.frames["images"]:
        stem = name.rsplit(".", 1)[0]
        assert (copy / "depth" / f"{stem}.npy").is_file() and (copy / "images" / name).is_file()


def test_finetune_knows_when_the_video_of_an_all_frames_result_is_not_the_one_it_was(all_frames, small_clip,
                                                                                     tmp_path):
    """Its frames are registered again only from the very file the keyframes came from: a moved
    or rewritten video is named, and fine-tuning then exports the keyframes alone (and says so)."""
    import os
    import shutil

    from flowcam_cli.commands.finetune import input_changed, result_options
    from flowcam_cli.summary import read_result

    out, _ = all_frames
    summary = read_result(out)
    options = result_options(summary)
    key = json.loads((out / "work" / "keyframes" / "stage.json").read_text())["key"]
    assert input_changed(summary, options, key) is None
    copy = tmp_path / "clip.mp4"
    shutil.copy2(small_clip, copy)
    summary.input = {**summary.input, "path": str(tmp_path / "moved.mp4")}
    assert "moved.mp4 is not there" in input_changed(summary, options, key)
    os.utime(copy, ns=(0, 0))  # the same bytes, another file
    summary.input = {**summary.input, "path": str(copy)}
    assert "has changed" in input_changed(summary, options, key)
