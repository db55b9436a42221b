"""Poses that hold on hard video: a cut, a full orbit that must close, a lens with radial
distortion, square pixels, and a verdict that never calls a broken run good."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pycolmap
import pytest

from conftest import write_video
from flowcam_cli import colmap, pipeline, reconstruction
from flowcam_cli.errors import GeometryError
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.model import FlowCamModel, ModelConfig, save_checkpoint
from flowcam_cli.tracks import Tracks, connected_pieces, split_at_pairs, split_by_span, split_unconfident
from flowcam_cli.training import synthetic


def _known(seq) -> tuple:
    k = seq.intrinsics
    return (k[0, 0], k[1, 1], k[0, 2], k[1, 2])


def _gt(seq, indices=None) -> dict:
    indices = range(len(seq.world_from_cam)) if indices is None else indices
    return {i: seq.world_from_cam[n] for n, i in enumerate(indices)}


def test_a_cut_is_reconnected_in_one_model(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=60, width=192, height=144, seed=12, motion_scale=1.5)
    kept = [i for i in range(60) if not 24 <= i < 36]  # twelve frames cut out: a jump the flow cannot follow
    path = write_video(tmp_path / "cut.mp4", [seq.images[i] for i in kept], fps=15.0)
    out = tmp_path / "out"
    summary = pipeline.run_poses(path, out, pipeline.PosesOptions(intrinsics=_known(seq)))
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == summary["frames_total"]
    assert not (out / "sparse" / "1").exists()
    truth = {n: seq.world_from_cam[i] for n, i in enumerate(kept)}
    metrics = evaluate_trajectory(read_trajectory(out), truth)
    assert metrics["ate_pct_path"] < 1.0, metrics["ate_pct_path"]  # measured: ~0.1 %
    assert summary["verdict"]["overall"] in ("good", "weak")


def test_two_unrelated_shots_become_two_models(tmp_path):
    """An orbit in one scene, then a cut to a forward walk in another: nothing joins them, so
    they are written as sparse/0 and sparse/1, each right in its own frame, and the run says so
    (weak, never good). Before, the few flow pixels that passed the consistency test across the
    cut glued the two into one model called good."""
    a = synthetic.render_sequence("orbit", "room", n_frames=30, width=192, height=144, seed=12, motion_scale=1.5)
    b = synthetic.render_sequence("forward", "ground", n_frames=30, width=192, height=144, seed=3)
    path = write_video(tmp_path / "two.mp4", list(a.images) + list(b.images), fps=15.0)
    out = tmp_path / "out"
    summary = pipeline.run_poses(path, out, pipeline.PosesOptions(intrinsics=_known(a)))
    assert summary["verdict"]["overall"] == "weak"
    assert any("came apart into 2 pieces" in w for w in summary["warnings"])
    models = summary["models"]
    assert [m["folder"] for m in models] == ["sparse/0", "sparse/1"] and not (out / "sparse" / "2").exists()
    truth = {i: (a.world_from_cam[i] if i < 30 else b.world_from_cam[i - 30]) for i in range(60)}
    for n, model in enumerate(models):
        frames = model["frames"]
        assert all(f < 30 for f in frames) or all(f >= 30 for f in frames), frames  # one shot each
        cameras = colmap.read_world_from_cam(out / "sparse" / str(n))
        assert sorted(cameras) == frames
        metrics = evaluate_trajectory(cameras, {f: truth[f] for f in frames})
        assert metrics["ate_pct_path"] < 2.0, (n, metrics["ate_pct_path"])  # measured: 0.04 % and 0.36 %
        rec = pycolmap.Reconstruction(str(out / "sparse" / str(n)))
        assert rec.num_points3D() > 100 and rec.compute_mean_reprojection_error() < 1.5
    assert summary["frames_registered"] == models[0]["keyframes"] < summary["frames_total"]
    transforms = json.loads((out / "transforms.json").read_text())
    assert len(transforms["frames"]) == models[0]["keyframes"]  # nerfstudio gets sparse/0, one frame
    assert sorted(read_trajectory(out)) == models[0]["frames"]
    _, piece = pipeline.scene_cameras(out, summary)  # render's camera path follows sparse/0
    assert [summary["keyframes"]["indices"][k] for k in piece] == models[0]["frames"]


def test_pieces_and_unregistered_keyframes_are_written_as_separate_models(tmp_path):
    """Keyframes 0-1 share points, 2-3 share others, 4 shares none: sparse/0 and sparse/1 hold
    two images each, keyframe 4 is in neither, and transforms.json and the trajectory hold
    sparse/0's; with one piece and keyframe 4 left out, sparse/0 still leaves it out."""
    from flowcam_cli import export

    rng = np.random.default_rng(1)
    k = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    world = np.repeat(np.eye(4)[None], 5, 0)
    world[:, 0, 3] = np.arange(5) * 0.2
    points = rng.uniform([-1, -1, 4], [1, 1, 6], (60, 3))
    observed = [(p, f) for p in range(30) for f in (0, 1)] + [(p, f) for p in range(30, 60) for f in (2, 3)]
    point_of, frame_of = np.array(observed).T
    centres = points[point_of] - world[frame_of, :3, 3]
    xy = (centres @ k.T)[:, :2] / centres[:, 2:] + 0.0
    camera = colmap.make_camera("pinhole", (160, 120), k)
    model = colmap.build_reconstruction(world, [f"frame_{i:06d}.png" for i in range(5)], camera,
                                        (point_of, frame_of, xy), points, np.zeros((60, 3), np.uint8))
    names = [f"frame_{i:06d}.png" for i in range(5)]
    for pieces, expected in (([[0, 1], [2, 3]], [[0, 1], [2, 3]]), ([[0, 1, 2, 3]], [[0, 1, 2, 3]])):
        out = tmp_path / str(len(pieces))
        export.write_scene(out, names=names, indices=list(range(5)), times=([0.0, 1, 2, 3, 4], "t"),
                           model_working=model, size_out=(160, 120), world_from_cam=world,
                           depth_files=[f"{n}.png" for n in names], pieces=pieces)
        for n, frames in enumerate(expected):
            rec = pycolmap.Reconstruction(str(out / "sparse" / str(n)))
            assert sorted(image.name for image in rec.images.values()) == [names[i] for i in frames]
        assert not (out / "sparse" / str(len(expected))).exists()
        transforms = json.loads((out / "transforms.json").read_text())
        assert [f["file_path"] for f in transforms["frames"]] == [f"images/{names[i]}" for i in expected[0]]
        assert sorted(read_trajectory(out)) == expected[0]


def test_tracks_are_cut_at_broken_pairs_and_keyframes_group_into_pieces():
    # track 0 over keyframes 0-3, track 1 over 2-4; the pair 1→2 is broken
    tracks = Tracks(np.repeat([0, 1], [4, 3]), np.r_[np.arange(4), np.arange(2, 5)], np.zeros((7, 2)), 2)
    cut = split_at_pairs(tracks, [1])
    assert sorted(tuple(cut.frame[cut.point == p]) for p in range(cut.count)) == [(0, 1), (2, 3), (2, 3, 4)]
    assert split_at_pairs(tracks, []).count == 2
    # keyframes 0-1 share 3 points, 2-4 share 3 points each, 1-2 only one: two pieces, 5 alone
    point = np.r_[np.repeat([0, 1, 2], 2), np.repeat([3, 4, 5], 3), [6, 6]]
    frame = np.r_[np.tile([0, 1], 3), np.tile([2, 3, 4], 3), [1, 2]]
    assert connected_pieces(point, frame, 6, min_shared=3) == [[2, 3, 4], [0, 1], [5]]
    assert connected_pieces(point, frame, 6, min_shared=1) == [[0, 1, 2, 3, 4], [5]]


def _full_orbit(frames: int = 72, width: int = 160, height: int = 120):
    """A camera circling the room's centre once, looking in: the last frame meets the first."""
    scene = synthetic.make_scene("room", seed=5)
    intrinsics = synthetic.intrinsics_from_fov(width, height, 60.0)
    centre, radius = np.array([0.0, -1.0, 0.0]), 2.2
    cameras = []
    for t in np.linspace(0, 2 * math.pi, frames, endpoint=False):
        eye = centre + radius * np.array([math.sin(t), 0.0, math.cos(t)])
        forward = -np.array([math.sin(t), 0.0, math.cos(t)])  # looking in, at the objects in the middle
        x = np.cross([0.0, -1.0, 0.0], forward)
        x /= np.linalg.norm(x)
        y = np.cross(forward, x)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, forward, eye
        cameras.append(m)
    world = np.stack(cameras)
    images, _ = synthetic.render_views(scene, world, intrinsics, width, height)
    return images, world, intrinsics


def test_a_full_orbit_closes_its_loop(tmp_path):
    images, world, intrinsics = _full_orbit()
    path = write_video(tmp_path / "orbit360.mp4", list(images), fps=15.0)
    truth = dict(enumerate(world))
    k = (intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2])
    closed = pipeline.run_poses(path, tmp_path / "closed", pipeline.PosesOptions(intrinsics=k, stride=3))
    assert closed["matches"]["verified_far_pairs"] > 0  # end-to-start pairs were found and verified
    chained = pipeline.run_poses(path, tmp_path / "chained", pipeline.PosesOptions(
        intrinsics=k, stride=3, init="network", feature_matches=False))
    end_closed = _end_error(tmp_path / "closed", truth)
    end_chained = _end_error(tmp_path / "chained", truth)
    assert end_closed * 5 <= end_chained, (end_closed, end_chained)


def _end_error(out, truth) -> float:
    """Error of the last camera relative to the first, after aligning the estimate to the truth
    on the first few cameras only (what drift leaves at the end of the loop), over the path."""
    estimate = read_trajectory(out)
    keys = sorted(estimate)
    head = {k: estimate[k] for k in keys[:6]}
    from flowcam_cli.evaluation import _umeyama

    src = np.stack([head[k][:3, 3] for k in head])
    dst = np.stack([truth[k][:3, 3] for k in head])
    s, r, t = _umeyama(src, dst)
    last = s * r @ estimate[keys[-1]][:3, 3] + t
    path = sum(np.linalg.norm(truth[b][:3, 3] - truth[a][:3, 3]) for a, b in zip(keys[:-1], keys[1:]))
    return float(np.linalg.norm(last - truth[keys[-1]][:3, 3]) / path)


def _distort(images: np.ndarray, intrinsics: np.ndarray, k1: float) -> list[np.ndarray]:
    """Images as a SIMPLE_RADIAL lens with coefficient k1 would see them."""
    height, width = images.shape[1:3]
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=width, height=height,
                             params=[intrinsics[0, 0], intrinsics[0, 2], intrinsics[1, 2], k1])
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
    normalized = camera.cam_from_img(pixels)  # where each distorted pixel looks
    source = normalized * intrinsics[0, 0] + intrinsics[:2, 2]  # the pinhole pixel showing that
    map_x = (source[:, 0] - 0.5).reshape(height, width).astype(np.float32)
    map_y = (source[:, 1] - 0.5).reshape(height, width).astype(np.float32)
    return [cv2.remap(im, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT) for im in images]


@pytest.mark.parametrize("known", [False, True], ids=["intrinsics unknown", "nominal intrinsics"])
def test_radial_distortion_is_recovered(tmp_path, known):
    seq = synthetic.render_sequence("orbit", "room", n_frames=48, width=256, height=192, seed=14, motion_scale=1.5)
    k1 = -0.12
    path = write_video(tmp_path / "lens.mp4", _distort(seq.images, seq.intrinsics, k1), fps=15.0)
    k = seq.intrinsics
    options = pipeline.PosesOptions(intrinsics=(k[0, 0], k[1, 1], k[0, 2], k[1, 2]), camera_model="simple_radial") \
        if known else pipeline.PosesOptions()
    summary = pipeline.run_poses(path, tmp_path / "out", options)
    camera = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0")).cameras[1]
    assert camera.model.name == "SIMPLE_RADIAL"
    assert camera.params[3] == pytest.approx(k1, abs=0.03)  # measured: within 0.01
    if known:  # the given intrinsics are held, only the distortion is refined beside them
        assert camera.params[:3] == pytest.approx([k[0, 0], k[0, 2], k[1, 2]], rel=1e-9)
    else:  # the feature tracks' adjustment found the distortion significant and kept it
        assert camera.params[0] == pytest.approx(seq.intrinsics[0, 0], rel=0.05)
        assert summary["refinement"]["calibration"]["distortion_test"]["kept"]
    transforms = json.loads((tmp_path / "out" / "transforms.json").read_text())
    assert transforms["k1"] == pytest.approx(camera.params[3])


def test_square_pixels_keep_fx_equal_fy(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=30, width=256, height=144, seed=15, motion_scale=1.5)
    path = write_video(tmp_path / "wide.mp4", list(seq.images), fps=15.0)
    summary = pipeline.run_poses(path, tmp_path / "out", pipeline.PosesOptions(resolution=200))  # 200x113: not exact 16:9
    camera = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0")).cameras[1]
    fx, fy = camera.focal_length_x, camera.focal_length_y
    assert fx == pytest.approx(fy, rel=1e-9)
    assert summary["intrinsics_written"]["fx"] == pytest.approx(summary["intrinsics_written"]["fy"], rel=1e-9)


def test_an_untrained_network_is_never_called_good(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=30, width=160, height=120, seed=16, motion_scale=1.5)
    path = write_video(tmp_path / "clip.mp4", list(seq.images), fps=15.0)
    checkpoint = tmp_path / "untrained.pt"
    save_checkpoint(checkpoint, FlowCamModel(ModelConfig()), metadata={"train_config": {"width": 128, "height": 96}})
    try:
        summary = pipeline.run_poses(path, tmp_path / "out", pipeline.PosesOptions(model=checkpoint))
    except GeometryError as exc:
        assert "failed" in str(exc)
        return
    assert summary["verdict"]["overall"] in ("weak", "failed"), summary["verdict"]


def test_a_broken_focal_is_never_called_good(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=30, width=160, height=120, seed=17, motion_scale=1.5)
    path = write_video(tmp_path / "clip.mp4", list(seq.images), fps=15.0)
    try:
        summary = pipeline.run_poses(path, tmp_path / "out", pipeline.PosesOptions(focal=12.0))  # ~163°: no such lens
    except GeometryError as exc:
        assert "failed" in str(exc)
        return
    assert summary["verdict"]["overall"] in ("weak", "failed"), summary["verdict"]


def _noisy_scene(rng, noise_px: float, frames: int = 8, points: int = 400, sideways: float = 0.25,
                 turn_deg: float = 3.0):
    """A sideways-moving, turning camera over random points, observations with Gaussian noise;
    the model starts at the truth (focal 200 px at 320x240). sideways=turn_deg=0: straight ahead."""
    k = np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]])
    xyz = rng.uniform([-3, -2, 4], [3, 2, 9], size=(points, 3))
    world = np.stack([np.eye(4)] * frames)
    for f in range(frames):
        world[f, :3, :3] = cv2.Rodrigues(np.array([0.0, math.radians(turn_deg * f), 0.0]))[0]
        world[f, :3, 3] = [sideways * f, 0.0, 0.05 * f]
    pix = []
    for f in range(frames):
        cam = (np.linalg.inv(world[f]) @ np.c_[xyz, np.ones(points)].T)[:3].T
        pix.append(cam[:, :2] / cam[:, 2:] * 200 + [160, 120] + rng.normal(0, noise_px, (points, 2)))
    pix = np.stack(pix)  # (frame, point, 2)
    seen = ((pix > 0) & (pix < [320, 240])).all(axis=(0, 2))  # by every camera
    xyz, pix, points = xyz[seen], pix[:, seen], int(seen.sum())
    observations = (np.tile(np.arange(points), frames), np.repeat(np.arange(frames), points),
                    pix.reshape(-1, 2) + 0.5)
    camera = colmap.make_camera("simple_pinhole", (320, 240), k)
    rec = colmap.build_reconstruction(world, [f"{f}.png" for f in range(frames)], camera, observations, xyz,
                                      np.zeros((points, 3), np.uint8))
    return rec


def test_the_focal_uncertainty_matches_the_spread_of_repeated_adjustments():
    """The reported 1-sigma focal uncertainty (bundle-adjustment covariance) agrees with the
    spread of the focal length over repeated adjustments with fresh noise, and grows with it."""
    rng = np.random.default_rng(3)
    focals, predicted = [], []
    for _ in range(12):
        rec = _noisy_scene(rng, 1.0)
        colmap.bundle_adjust(rec, refine_focal=True, loss_scale_px=10.0, max_iterations=50)
        focals.append(rec.cameras[1].params[0])
        predicted.append(colmap.focal_uncertainty(rec, refine_extra=False)["focal_std_px"])
    spread, sigma = float(np.std(focals, ddof=1)), float(np.median(predicted))
    assert 0.5 * spread < sigma < 2.0 * spread, (spread, sigma)
    louder = _noisy_scene(np.random.default_rng(4), 3.0)
    colmap.bundle_adjust(louder, refine_focal=True, loss_scale_px=10.0, max_iterations=50)
    assert colmap.focal_uncertainty(louder, refine_extra=False)["focal_std_px"] > 2 * sigma


def test_a_focal_length_the_motion_does_not_determine_is_called_weak():
    """Straight-ahead motion hardly constrains the focal length (its covariance says so): the
    verdict is weak and says why; a sideways, turning camera with the same noise is not; with
    known intrinsics (no focal estimated) the check does not apply."""
    reasons = {}
    for name, motion in {"sideways": {}, "ahead": {"sideways": 0.0, "turn_deg": 0.0}}.items():
        rec = _noisy_scene(np.random.default_rng(5), 0.2, **motion)
        colmap.bundle_adjust(rec, refine_focal=True, loss_scale_px=10.0, max_iterations=50)
        world, k, _, _ = colmap.read_model(rec, 8)
        for prior in (k[0, 0], None):
            stats = {"mode": "ba", "rms_px": 0.2, "focal_uncertainty": colmap.focal_uncertainty(rec, refine_extra=False)}
            verdict = reconstruction.assess(stats, rec, world, k, world, (320, 240), focal_prior=prior,
                                            indices=list(range(8)), weak=[], static=False)
            reasons[name, prior is None] = [c["reason"] for c in verdict["checks"]]
    undetermined = "determines the focal length only"
    assert any(undetermined in r for r in reasons["ahead", False]), reasons
    assert not any(undetermined in r for r in reasons["sideways", False] + reasons["ahead", True]), reasons


def test_flow_tracks_are_cut_where_the_network_trusts_the_flow_least():
    """Two tracks over frames 0-3 on a 2x2 confidence grid over a 100x100 image: the right half
    of frame 2 is distrusted in the pair 1→2, so the track on the right is cut there."""
    left, right = [25.0, 50.0], [75.0, 50.0]
    tracks = Tracks(np.repeat([0, 1], 4), np.tile(np.arange(4), 2), np.array([left] * 4 + [right] * 4), 2)
    confidence = np.full((3, 2, 2), 0.5, np.float16)
    confidence[1, :, 1] = 0.01  # pair 1 (keyframe 2 back to 1), right column
    cut, steps = split_unconfident(tracks, confidence, (100, 100), 0.25)
    assert steps == 1
    assert cut.count == 3  # the left track whole, the right one in two pieces (0-1 and 2-3)
    pieces = sorted(tuple(cut.frame[cut.point == p]) for p in range(cut.count))
    assert pieces == [(0, 1), (0, 1, 2, 3), (2, 3)]
    none, steps = split_unconfident(tracks, confidence, (100, 100), 0.0)
    assert steps == 0 and none.count == 2  # a share of 0 cuts nothing


def test_flow_tracks_are_cut_into_pieces_of_at_most_the_span():
    """A track over keyframes 0-6 and one over 2-4, span 3: pieces 0-2, 3-5 (6 alone is dropped)
    and 2-4 whole."""
    tracks = Tracks(np.repeat([0, 1], [7, 3]), np.r_[np.arange(7), np.arange(2, 5)], np.zeros((10, 2)), 2)
    pieces = split_by_span(tracks, 3)
    assert sorted(tuple(pieces.frame[pieces.point == p]) for p in range(pieces.count)) == [(0, 1, 2), (2, 3, 4), (3, 4, 5)]



def _rotation(vector) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(vector, np.float64))[0]


def _moved(world: np.ndarray, scale: float, rotation: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Cameras (n, 4, 4) in another frame: centres s R c + t, orientations R."""
    out = world.copy()
    out[:, :3, :3] = rotation @ world[:, :3, :3]
    out[:, :3, 3] = scale * world[:, :3, 3] @ rotation.T + shift
    return out


def _curved_path(frames: int) -> np.ndarray:
    world = np.repeat(np.eye(4)[None], frames, 0)
    for i in range(frames):
        world[i, :3, :3] = _rotation([0.0, 0.05 * i, 0.01 * i])
        world[i, :3, 3] = [math.cos(i / 10), 0.1 * math.sin(i / 7), math.sin(i / 10)]
    return world


def test_window_models_are_chained_by_their_shared_keyframes():
    """Overlapping windows, each in a frame of its own (scale, rotation, shift), become one path
    equal to the truth up to one Sim(3); a model that shares nothing starts a path of its own, one
    whose shared keyframes do not fit is not glued on, and one that overlaps two paths joins them."""

    truth = _curved_path(100)
    rng = np.random.default_rng(0)

    def model(start, end, cams=None):
        cams = truth[start:end] if cams is None else cams
        moved = _moved(cams, rng.uniform(0.5, 2.0), _rotation(rng.normal(size=3)), rng.normal(size=3))
        return {start + k: m for k, m in enumerate(moved)}

    spans = reconstruction.windows(100, size=40, overlap=10)
    assert spans[0][0] == 0 and spans[-1][1] == 100 and all(b - a == 40 for a, b in spans)
    assert all(a2 <= b1 - 10 for (_, b1), (a2, _) in zip(spans, spans[1:]))
    world, path, report = reconstruction.chain_models(100, [model(a, b) for a, b in spans])
    assert (path == 0).all()
    metrics = evaluate_trajectory(dict(enumerate(world)), dict(enumerate(truth)))
    assert metrics["ate_pct_path"] < 1e-6 and metrics["rot_err_deg_mean"] < 1e-6
    assert all(j["shared"] >= 10 for entry in report[1:] for j in entry["joins"])

    # 0-39 and 60-99 share nothing: two paths; a wrong model over 30-69 (its path mirrored, which
    # no Sim(3) undoes) is glued to neither and starts a third; a right one joins the two into one
    wrong = truth[30:70].copy()
    wrong[:, :3, 3] *= np.array([1.0, 1.0, -1.0])
    world, path, report = reconstruction.chain_models(100, [model(0, 40), model(60, 100), model(30, 70, wrong)])
    assert (path[:40] == 0).all() and (path[60:] == 1).all() and (path[40:60] == 2).all()
    assert report[2]["path"] == 2 and len(report[2]["joins"]) == 2  # both tried, both refused
    world, path, report = reconstruction.chain_models(100, [model(0, 40), model(60, 100), model(30, 70)])
    assert (path == 0).all()
    assert evaluate_trajectory(dict(enumerate(world)), dict(enumerate(truth)))["ate_pct_path"] < 1e-6


def test_keyframes_no_window_placed_start_from_the_networks_motion():

    truth = _curved_path(30)
    world = _moved(truth, 3.0, _rotation([0.3, -0.2, 0.1]), np.array([1.0, 2.0, 3.0]))
    path = np.zeros(30, int)
    path[10:14] = -1
    world[10:14] = np.nan
    network = _moved(truth, 0.2, _rotation([-0.5, 0.1, 0.0]), np.zeros(3))  # right motion, another scale
    filled = reconstruction.fill_from_network(world, path, network)
    assert filled == [10, 11, 12, 13] and (path == 0).all()
    expected = _moved(truth, 3.0, _rotation([0.3, -0.2, 0.1]), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(world, expected, atol=1e-9)


def test_a_long_video_runs_the_global_mapper_on_chained_windows(tmp_path, monkeypatch):
    """Past MAX_GLOBAL_KEYFRAMES (set low here) the global mapper runs on overlapping windows
    whose models are chained into one start: one model, every keyframe registered, close to the
    truth. Before, such videos started from the network's chained poses alone."""

    monkeypatch.setattr(reconstruction, "MAX_GLOBAL_KEYFRAMES", 12)
    monkeypatch.setattr(reconstruction, "GLOBAL_WINDOW", 14)
    monkeypatch.setattr(reconstruction, "GLOBAL_WINDOW_OVERLAP", 8)
    seq = synthetic.render_sequence("orbit", "room", n_frames=60, width=192, height=144, seed=12, motion_scale=1.5)
    path = write_video(tmp_path / "long.mp4", list(seq.images), fps=15.0)
    summary = pipeline.run_poses(path, tmp_path / "out", pipeline.PosesOptions(intrinsics=_known(seq), init="global"))
    mapper = summary["refinement"]["global_mapper"]
    assert summary["frames_total"] > 12 and len(mapper["windows"]) >= 2
    assert mapper["paths"] == 1 and mapper["placed"] == summary["frames_total"]
    assert summary["refinement"]["start"] == "global"
    assert len(summary["models"]) == 1 and summary["frames_registered"] == summary["frames_total"]
    metrics = evaluate_trajectory(read_trajectory(tmp_path / "out"), _gt(seq))
    assert metrics["ate_pct_path"] < 0.5, metrics["ate_pct_path"]  # measured: 0.07 %


def test_the_focal_length_comes_from_the_feature_tracks_and_is_held(tmp_path, monkeypatch):
    """Unknown intrinsics, by default: chained flow pulls the focal length short, so the feature
    tracks alone set it and the adjustment of all tracks holds it; a lens without distortion
    keeps k1 at 0 (the data do not support it); where the feature tracks cannot set it, all
    tracks refine it, and summary.json says which."""

    seq = synthetic.render_sequence("orbit", "room", n_frames=30, width=192, height=144, seed=21, motion_scale=1.5)
    path = write_video(tmp_path / "orbit.mp4", list(seq.images), fps=15.0)
    summary = pipeline.run_poses(path, tmp_path / "out", pipeline.PosesOptions())
    ref = summary["refinement"]
    assert ref["focal_source"].startswith("feature tracks")
    assert ref["camera"]["fx"] == pytest.approx(ref["calibration"]["camera"]["fx"], rel=1e-12)  # held
    assert ref["focal_uncertainty"] == ref["calibration"]["focal_uncertainty"]
    test = ref["calibration"]["distortion_test"]
    assert not test["kept"] and (test["k1_std"] is None or abs(test["k1"]) < 3 * test["k1_std"])
    assert ref["camera"]["k1"] == 0.0 and summary["intrinsics_written"]["k1"] == 0.0  # held at 0, not refined
    error = summary["intrinsics_written"]["fx"] / seq.intrinsics[0, 0] - 1
    assert abs(error) < 0.03  # measured: -0.7 %

    # where the feature tracks cannot set it (here: made to ask for more points than there are),
    # all tracks refine it: the reconstruction stage again on the same stages
    from flowcam_cli.flow import FlowSet
    from flowcam_cli.inference import Inference
    from flowcam_cli.keyframes import KeyframeSet
    from flowcam_cli.matching import FeatureMatches
    from flowcam_cli.tracks import broken_pairs, load_tracks

    monkeypatch.setattr(reconstruction, "MIN_CALIBRATION_POINTS", 10**9)
    work = tmp_path / "out" / "work"
    keyframes, inference = KeyframeSet.load(work / "keyframes"), Inference.load(work / "inference")
    (tmp_path / "again").mkdir()
    again = reconstruction.reconstruct(
        inference.world_from_cam, inference.intrinsics, inference.depth, keyframes.images, load_tracks(work / "tracks"),
        broken_pairs(FlowSet.load(work / "flow")), FeatureMatches.load(work / "matches"),
        [f"{i}.png" for i in keyframes.indices], keyframes.indices, inference.pose_source, adjust=True,
        refine_focal=True, static=False, folder=tmp_path / "again", reporter=pipeline.Reporter(), focal_from="features")
    assert again.stats["focal_source"].startswith("all tracks (the feature tracks alone gave no usable adjustment")
    assert again.stats["camera"]["fx"] != pytest.approx(again.stats["calibration"]["camera"]["fx"], rel=1e-6)
    assert again.stats["focal_uncertainty"]["focal_std_pct"] > 0


def test_points_seen_under_a_small_triangulation_angle_are_left_out_of_the_written_model():
    """Two cameras 0.2 apart: a point at depth z is seen under about 0.2 / z rad. Those under
    1.5° (z above 7.6) are left out; when most are that far, every point is kept."""
    k = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    world = np.repeat(np.eye(4)[None], 2, 0)
    world[1, 0, 3] = 0.2
    camera = colmap.make_camera("pinhole", (160, 120), k)

    def model(depths):
        points = np.c_[np.zeros((len(depths), 2)) + [0.1, 0.0], depths]
        point_of, frame_of = np.repeat(np.arange(len(depths)), 2), np.tile([0, 1], len(depths))
        centres = points[point_of] - world[frame_of, :3, 3]
        xy = (centres @ k.T)[:, :2] / centres[:, 2:] + 0.5
        return colmap.build_reconstruction(world, ["a.png", "b.png"], camera, (point_of, frame_of, xy), points,
                                           np.zeros((len(depths), 3), np.uint8))

    near_and_far = model(np.array([2.0, 4.0, 6.0, 7.0, 9.0, 20.0]))
    kept, left_out = colmap.without_low_angle_points(near_and_far, 1.5, 0.5)
    assert left_out == 2 and sorted(round(p.xyz[2]) for p in kept.points3D.values()) == [2, 4, 6, 7]
    assert near_and_far.num_points3D() == 6  # a copy: the model itself is untouched
    assert sum(im.num_points3D for im in kept.images.values()) == 8  # and no observation of a removed point
    mostly_far = model(np.array([2.0, 9.0, 12.0, 20.0]))
    kept, left_out = colmap.without_low_angle_points(mostly_far, 1.5, 0.5)
    assert left_out == 0 and kept.num_points3D() == 4
