"""`flowcam poses` end to end on synthetic video with exact ground truth, with the shipped model."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest
import torch
from typer.testing import CliRunner

from conftest import write_video
from flowcam_cli import export, geometry, pipeline, reconstruction, video
from flowcam_cli.training import synthetic
from flowcam_cli.cli import app
from flowcam_cli.errors import ConfigError, InputError
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.flow import FlowSet
from flowcam_cli.keyframes import window_starts

runner = CliRunner()


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    seq = synthetic.render_sequence("orbit", "room", n_frames=36, width=192, height=144, seed=11, motion_scale=1.5)
    folder = tmp_path_factory.mktemp("seq")
    synthetic.write_sequence(seq, folder)
    return seq, folder


@pytest.fixture(scope="module")
def result(sequence, tmp_path_factory):
    _, folder = sequence
    out = tmp_path_factory.mktemp("run") / "out"
    summary = pipeline.run_poses(folder / "video.mp4", out, pipeline.PosesOptions(text=True, dense_depth=True))
    return out, summary


def load_model(out):
    return pycolmap.Reconstruction(str(out / "sparse" / "0"))


def test_layout_and_summary(result, sequence):
    out, summary = result
    for name in ("images", "sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin",
                 "sparse/0/images.txt", "depth", "transforms.json", "trajectory.tum", "trajectory_frames.tum",
                 "trajectory.png", "summary.json", "sparse_pc.ply", "work/flow/flow.json",
                 "work/keyframes/images.npy", "work/reconstruction/model", "dense/fused.ply", ".flowcam.json"):
        assert (out / name).exists(), name
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["frames_registered"] == len(on_disk["keyframes"]["indices"]) >= 3
    assert on_disk["timings_s"]["total"] > 0
    indices = on_disk["keyframes"]["indices"]
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"frame_{i:06d}.png" for i in indices]
    assert not (out / ".flowcam-partial").exists() and not (out / ".flowcam.lock").exists()  # nothing left over


def test_the_networks_flow_confidence_is_kept_and_can_cut_tracks(result, sequence, tmp_path):
    out, summary = result
    confidence = np.load(out / "work" / "inference" / "flow_confidence.npy")
    assert confidence.shape[0] == summary["frames_total"] - 1 and confidence.shape[1:] == (24, 32)  # the pose grid
    assert ((confidence >= 0) & (confidence <= 1)).all() and confidence.std() > 0
    assert summary["refinement"]["flow_steps_cut_by_confidence"] == 0  # off by default
    _, folder = sequence
    cut = pipeline.run_poses(folder / "video.mp4", tmp_path / "cut", pipeline.PosesOptions(flow_confidence=0.25))
    refinement = cut["refinement"]
    assert refinement["flow_steps_cut_by_confidence"] > 0
    assert refinement["observations_before_cap"] < summary["refinement"]["observations_before_cap"]
    metrics = evaluate_trajectory(read_trajectory(tmp_path / "cut"), read_trajectory(folder))
    assert metrics["ate_pct_path"] < 2.0  # the bound of the default run's test


def test_model_reads_back_with_its_camera_at_image_size(result):
    out, summary = result
    rec = load_model(out)
    assert rec.num_reg_images() == len(summary["keyframes"]["indices"])
    camera = rec.cameras[1]
    assert camera.model.name == "SIMPLE_RADIAL"  # unknown intrinsics: one focal length and k1 estimated
    assert (camera.width, camera.height) == (192, 144)  # the input's size ("original")
    assert rec.num_points3D() > 100


def test_points_reproject_onto_their_observations(result):
    rec = load_model(result[0])
    errors = []
    for point in rec.points3D.values():
        for element in point.track.elements:
            image = rec.images[element.image_id]
            projected = rec.cameras[image.camera_id].img_from_cam(image.cam_from_world() * point.xyz)
            errors.append(np.linalg.norm(projected - image.points2D[element.point2D_idx].xy))
    errors = np.array(errors)
    # measured: median 0.1-0.3 px after bundle adjustment on this sequence
    assert np.median(errors) < 1.0 and np.percentile(errors, 95) < 4.0


def test_the_written_points_are_seen_under_a_real_triangulation_angle(result):
    out, summary = result
    rec = load_model(out)
    written = summary["points_written"]
    assert written["points3D"] == rec.num_points3D() > 0 and written["min_angle_deg"] == export.MIN_POINT_ANGLE_DEG
    assert written["points3D"] + written["left_out"] == summary["refinement"]["points3D"]
    if written["left_out"]:
        centres = {i: image.projection_center() for i, image in rec.images.items()}
        for point in rec.points3D.values():
            rays = np.array([point.xyz - centres[e.image_id] for e in point.track.elements])
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            assert np.degrees(np.arccos(np.clip(rays @ rays.T, -1, 1).min())) >= export.MIN_POINT_ANGLE_DEG - 1e-6


def test_trajectory_is_accurate_on_synthetic_ground_truth(result, sequence):
    out, _ = result
    _, folder = sequence
    metrics = evaluate_trajectory(read_trajectory(out), read_trajectory(folder))
    # measured: about 0.1-0.5 % of the path; the bound leaves room for model changes
    assert metrics["ate_pct_path"] < 2.0
    assert metrics["rpe_rot_deg_mean"] < 1.0


def test_focal_length_is_estimated(result, sequence):
    seq, _ = sequence
    _, summary = result
    true_fx = seq.intrinsics[0, 0]
    assert summary["intrinsics_given"] is False
    assert abs(summary["intrinsics_written"]["fx"] / true_fx - 1) < 0.1


def test_transforms_json_is_the_inverse_and_axis_flip_of_images_bin(result):
    out, _ = result
    rec = load_model(out)
    transforms = json.loads((out / "transforms.json").read_text())
    assert transforms["w"] == rec.cameras[1].width and transforms["h"] == rec.cameras[1].height
    by_name = {im.name: im for im in rec.images.values()}
    for frame in transforms["frames"]:
        image = by_name[frame["file_path"].split("/")[-1]]
        cam_from_world = np.eye(4)
        cam_from_world[:3] = image.cam_from_world().matrix()
        opencv = np.linalg.inv(cam_from_world)
        opengl = opencv @ np.diag([1.0, -1.0, -1.0, 1.0])
        assert np.allclose(frame["transform_matrix"], opengl, atol=1e-6)
        assert (out / frame["depth_file_path"]).is_file()


def test_tum_file_matches_the_model(result):
    out, _ = result
    from flowcam_cli.evaluation import read_tum

    tum = read_tum(out / "trajectory_frames.tum")
    colmap_poses = read_trajectory(out / "sparse" / "0")
    assert tum.keys() == colmap_poses.keys()
    for key in tum:
        assert np.allclose(tum[key], colmap_poses[key], atol=1e-6)


def test_depth_maps_agree_with_cameras_and_flow(result):
    """Unproject keyframe i's depth, move it into keyframe i+1 with the estimated cameras,
    project: the displacement must match the optical flow (the depth and poses are one model)."""
    out, summary = result
    rec = load_model(out)
    flows = FlowSet.load(out / "work" / "flow").window(0, len(summary["keyframes"]["indices"]))
    width, height = summary["working_size"]
    k = summary["intrinsics_working"]
    intrinsics = torch.tensor([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1]], dtype=torch.float64)
    world = read_trajectory(out)
    indices = summary["keyframes"]["indices"]
    errors = []
    for i in range(len(indices) - 1):
        depth = np.load(out / "depth" / f"frame_{indices[i]:06d}.npy")
        assert depth.shape == (height, width) and depth.dtype == np.float32
        next_from_this = geometry.relative(torch.tensor(world[indices[i + 1]]), torch.tensor(world[indices[i]]))
        induced = geometry.pose_induced_flow(torch.tensor(depth, dtype=torch.float64), intrinsics, next_from_this)
        valid = flows.forward_valid[i] & (depth > 0)
        errors.append(np.linalg.norm(induced.numpy() - flows.forward_px[i], axis=-1)[valid])
    errors = np.concatenate(errors)
    motion = np.linalg.norm(flows.forward_px, axis=-1).mean()
    # the network's depth is coarse (rendered at 64 px), so allow a fraction of the motion
    assert np.median(errors) < max(1.5, 0.35 * motion), (np.median(errors), motion)
    assert rec.num_points3D() > 0


def test_the_network_fills_in_at_the_scale_of_the_measured_depth_around_it():
    """A network depth whose scale drifts across the image (right about shapes, not about
    distances across the image) fills the unmeasured pixels at the measured depth's local
    scale: far closer to the truth there than one scale for the whole keyframe."""
    from flowcam_cli.depth import network_fill

    rng = np.random.default_rng(0)
    height, width = 120, 160
    ys, xs = np.mgrid[0:height, 0:width]
    truth = 2.0 + np.sin(xs / 17.0) + 0.5 * np.cos(ys / 11.0)
    network = truth * (0.5 + xs / width)  # its scale drifts from 0.5 to 1.5 across the image
    measured = np.where(rng.random((height, width)) < 0.3, truth, 0.0)
    measured[40:80, 60:100] = 0.0  # a hole: nothing measured there
    unmeasured = measured == 0
    local = network_fill(network, measured, 1.0)
    one = network_fill(network, measured, 1.0, rows=1)  # a single cell: one scale per keyframe
    error = lambda d: float(np.mean(np.abs(d[unmeasured] - truth[unmeasured]) / truth[unmeasured]))  # noqa: E731
    assert error(local) < 0.03 and error(one) > 0.2, (error(local), error(one))
    assert network_fill(network, np.zeros_like(truth), 0.7) == pytest.approx(network * 0.7)  # nothing measured


def test_depth_edges_are_steps_not_slopes():
    from flowcam_cli.depth import EDGE_SPAN, depth_edges

    columns = np.arange(60, dtype=np.float32)
    slope = np.tile(2.0 + 0.01 * columns, (20, 1))  # a wall seen obliquely: 0.5 % per pixel
    step = slope.copy()
    step[:, 30:] *= 1.5  # an object's silhouette against the wall behind it
    assert not depth_edges(slope).any()
    band = np.flatnonzero(depth_edges(step)[10])
    assert band.min() >= 30 - 3 * EDGE_SPAN and band.max() < 30 + 3 * EDGE_SPAN, band
    assert not depth_edges(np.where(columns < 30, 0.0, slope)).any()  # the edge of the valid depth is not one


def test_dense_depth_is_a_colmap_workspace_that_fuses(result, sequence):
    """--dense-depth: COLMAP's own reader takes the depth and normal maps, and its stereo fusion
    puts points on the synthetic surfaces (checked against the exact depth of a view)."""
    out, summary = result
    seq, _ = sequence
    dense = out / "dense"
    for name in ("images", "sparse", "stereo/patch-match.cfg", "stereo/fusion.cfg", "fused.ply"):
        assert (dense / name).exists(), name
    name = summary["images"][0]
    depth = pycolmap.DepthMap()
    depth.read(str(dense / "stereo" / "depth_maps" / f"{name}.geometric.bin"))
    normal = pycolmap.NormalMap()
    normal.read(str(dense / "stereo" / "normal_maps" / f"{name}.geometric.bin"))
    camera = pycolmap.Reconstruction(str(dense / "sparse")).cameras[1]
    assert (depth.width, depth.height) == (normal.width, normal.height) == (camera.width, camera.height)
    assert summary["dense_workspace"]["fused_points"] > 1000
    fused = pycolmap.Reconstruction()
    fused.import_PLY(str(dense / "fused.ply"))
    points = np.array([p.xyz for p in fused.points3D.values()])
    # the fused points, moved into the first ground-truth camera, lie where its exact depth says
    estimate = read_trajectory(out)
    keys = sorted(estimate)
    src = np.stack([estimate[k][:3, 3] for k in keys])
    dst = np.stack([seq.world_from_cam[k][:3, 3] for k in keys])
    from flowcam_cli.evaluation import _umeyama

    s, r, t = _umeyama(src, dst)
    world = points @ (s * r).T + t
    first = keys[0]
    cam = (np.linalg.inv(seq.world_from_cam[first]) @ np.c_[world, np.ones(len(world))].T)[:3]
    z = cam[2]
    k = seq.intrinsics
    u = k[0, 0] * cam[0] / np.maximum(z, 1e-9) + k[0, 2]
    v = k[1, 1] * cam[1] / np.maximum(z, 1e-9) + k[1, 2]
    h, w = seq.depth.shape[1:]
    seen = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    true_z = seq.depth[first][v[seen].astype(int), u[seen].astype(int)]
    visible = z[seen] <= true_z * 1.03  # in front of the visible surface or on it, not behind it
    on_surface = np.abs(z[seen][visible] / true_z[visible] - 1) < 0.03
    assert seen.sum() > 200 and on_surface.mean() > 0.8, (seen.sum(), on_surface.mean())


def keyframe_depth(out, summary, seq):
    """Per keyframe of a run: its written depth map, its confidence in [0, 1] and the exact
    depth at the map's size."""
    for name, index in zip(summary["images"], summary["keyframes"]["indices"]):
        stem = name.rsplit(".", 1)[0]
        estimate = np.load(out / "depth" / f"{stem}.npy")
        confidence = cv2.imread(str(out / "depth" / f"{stem}.confidence.png"), cv2.IMREAD_UNCHANGED) / 255
        yield estimate, confidence, video.resize_nearest(seq.depth[index].astype(np.float32), estimate.shape[::-1])


def test_dense_depth_matches_the_exact_depth_at_the_trajectorys_scale(result, sequence):
    """Each keyframe's depth map, times the scale of the trajectory's Sim(3) alignment to the
    ground truth (the one scale a user gets), against the renderer's exact z-depth: the
    triangulated (confident) pixels within a few per cent, the map as a whole too, and the
    confidence map lower where the depth is worse."""
    out, summary = result
    seq, _ = sequence
    scale = evaluate_trajectory(read_trajectory(out), {i: p for i, p in enumerate(seq.world_from_cam)})["sim3_scale"]
    measured, overall, confident_better = [], [], []
    for estimate, confidence, truth in keyframe_depth(out, summary, seq):
        estimate = estimate * scale
        error = np.abs(estimate - truth) / truth
        ok = estimate > 0
        high = ok & (confidence > 0.5)
        measured.append(np.median(error[high]))
        overall.append(error[ok].mean())
        confident_better.append(error[high].mean() < error[ok & (confidence <= 0.5)].mean())
    # measured: median 1.0-1.6 % on the confident pixels, mean abs-rel 3.2-6.5 % per map
    assert np.median(measured) < 0.03 and np.mean(overall) < 0.08, (measured, overall)
    assert np.mean(confident_better) >= 0.8, confident_better


def test_a_smaller_depth_size_keeps_the_dense_depths_accuracy(result, sequence):
    """`--depth-size` at half the working size: the dense depth from the run's own stages comes
    at that size (the aspect ratio kept), as accurate against the exact depth as the full-size
    maps (the bounds of the full-size test), and the same threads-or-not."""
    from flowcam_cli import colmap, depth
    from flowcam_cli.inference import Inference
    from flowcam_cli.reconstruction import Reconstruction

    out, summary = result
    seq, _ = sequence
    work = out / "work"
    flows, inference = FlowSet.load(work / "flow"), Inference.load(work / "inference")
    rec = Reconstruction.load(work / "reconstruction")
    model = rec.model()
    working = tuple(summary["working_size"])
    half = depth.map_size(working, max(working) // 2)
    assert half == (working[0] // 2, working[1] // 2) and depth.map_size(working, 10_000) == working
    factors = [depth.point_scale(d, xy, z, working)
               for d, (xy, z) in zip(inference.depth, colmap.point_observations(model, len(inference.depth)))]
    maps = {workers: list(depth.dense_depth(flows, rec.world_from_cam, colmap.read_camera(model), inference.depth,
                                            working, factors, out_size=half, workers=workers)) for workers in (1, 2)}
    assert all(np.array_equal(a, b) for one, two in zip(maps[1], maps[2]) for a, b in zip(one, two))
    scale = evaluate_trajectory(read_trajectory(out), {i: p for i, p in enumerate(seq.world_from_cam)})["sim3_scale"]
    unit = summary["scale"]["scene_scale"]  # the run's maps are in scene units, these in the model's
    measured, overall = [], []
    for (_, filled, confidence), index in zip(maps[2], summary["keyframes"]["indices"]):
        assert filled.shape == (half[1], half[0]) and confidence.shape == filled.shape
        truth = video.resize_nearest(seq.depth[index].astype(np.float32), half)
        estimate = filled * unit * scale
        error = np.abs(estimate - truth) / truth
        ok = estimate > 0
        measured.append(np.median(error[ok & (confidence > 0.5)]))
        overall.append(error[ok].mean())
    assert np.median(measured) < 0.03 and np.mean(overall) < 0.08, (measured, overall)


def test_the_confidence_map_flags_occlusion_borders(result, sequence):
    """Where the exact depth jumps (an object's silhouette against the wall behind it: one side
    is hidden in the neighbouring views), the confidence is lower than on the surfaces."""
    out, summary = result
    seq, _ = sequence
    border_conf, surface_conf = [], []
    for _, confidence, truth in keyframe_depth(out, summary, seq):
        truth = np.log(truth)
        jump = np.zeros(truth.shape, bool)
        jump[:, 1:] |= np.abs(np.diff(truth, axis=1)) > 0.1  # a 10 % step in depth between neighbours
        jump[1:, :] |= np.abs(np.diff(truth, axis=0)) > 0.1
        near = cv2.dilate(jump.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        far = cv2.dilate(jump.astype(np.uint8), np.ones((31, 31), np.uint8)) == 0
        if near.sum() > 100:
            border_conf.append(confidence[near].mean())
            surface_conf.append(confidence[far].mean())
    # measured: 0.29 against 0.43 (0.46 against 0.44 before depth edges lowered the confidence)
    assert len(border_conf) >= 3 and np.mean(border_conf) < 0.8 * np.mean(surface_conf), (border_conf, surface_conf)


def test_depth_png_reads_as_the_npy_with_nerfstudios_rule(result):
    out, summary = result
    transforms = json.loads((out / "transforms.json").read_text())
    for frame in transforms["frames"][:3]:
        png = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        npy = np.load(out / frame["depth_file_path"].replace(".png", ".npy"))
        assert png.dtype == np.uint16 and png.shape == npy.shape
        assert np.allclose(png * 1e-3, npy, atol=0.5e-3 + 1e-6)  # depth_unit_scale_factor 1e-3


def test_known_intrinsics_are_kept_and_working_size_export(sequence, tmp_path):
    seq, folder = sequence
    fx = seq.intrinsics[0, 0]
    out = tmp_path / "known"
    summary = pipeline.run_poses(folder / "video.mp4", out, pipeline.PosesOptions(
        focal=fx, refine="none", image_size="working", resolution=96))
    rec = load_model(out)
    camera = rec.cameras[1]
    assert (camera.width, camera.height) == (96, 72)
    assert camera.params[0] == pytest.approx(fx / 2, rel=1e-6)
    assert summary["refinement"]["mode"] == "none" and rec.num_points3D() > 0


def test_a_doubtful_focal_sweep_warns_unless_the_adjustment_settles_the_focal_length(sequence, tmp_path,
                                                                                      monkeypatch):
    _, folder = sequence
    doubt = "the focal-length sweep barely preferred any value (test)"
    monkeypatch.setattr(pipeline, "focal_warnings", lambda *args: [doubt])
    settled = pipeline.run_poses(folder / "video.mp4", tmp_path / "ba", pipeline.PosesOptions(resolution=96))
    assert settled["refinement"]["focal_uncertainty"]["focal_std_pct"] <= reconstruction.MAX_FOCAL_STD_PCT
    assert doubt not in settled["warnings"]  # the adjustment determined the focal length
    assert settled["intrinsics"]["warnings"] == [doubt] and "warnings_settled" in settled["intrinsics"]
    unsettled = pipeline.run_poses(folder / "video.mp4", tmp_path / "none",
                                   pipeline.PosesOptions(resolution=96, refine="none"))
    assert doubt in unsettled["warnings"] and "warnings_settled" not in unsettled["intrinsics"]


def test_existing_output_is_refused_then_replaced_with_overwrite(sequence, tmp_path):
    _, folder = sequence
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("user data")
    result = runner.invoke(app, ["poses", str(folder / "video.mp4"), "--out", str(out)])
    assert result.exit_code == 1 and "not written by flowcam" in result.output
    result = runner.invoke(app, ["poses", str(folder / "video.mp4"), "--out", str(out), "--overwrite"])
    assert result.exit_code == 1 and "not written by flowcam" in result.output
    assert (out / "mine.txt").read_text() == "user data"  # never deleted


def test_interrupted_run_leaves_the_previous_result_untouched(result, sequence, tmp_path, monkeypatch):
    import shutil

    _, folder = sequence
    out = tmp_path / "out"
    shutil.copytree(result[0], out)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(export, "write_scene", interrupted)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_poses(folder / "video.mp4", out, pipeline.PosesOptions(overwrite=True, refine="none",
                                                                             resolution=96))
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert not [p for p in out.iterdir() if p.name.startswith(".flowcam-")]  # the partial run is gone


def test_static_camera_gives_one_pose_and_a_warning(tmp_path):
    seq = synthetic.render_sequence("static", "room", n_frames=12, width=128, height=96, seed=4)
    path = write_video(tmp_path / "static.mp4", list(seq.images))
    summary = pipeline.run_poses(path, tmp_path / "out", pipeline.PosesOptions())
    assert summary["keyframes"]["static"]
    assert any("static" in w for w in summary["warnings"])
    poses = read_trajectory(tmp_path / "out")
    centres = np.stack([m[:3, 3] for m in poses.values()])
    assert np.allclose(centres, centres[0])


def test_too_few_keyframes_is_an_error(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=2, width=96, height=72, seed=4)
    path = write_video(tmp_path / "short.mp4", list(seq.images))
    with pytest.raises(InputError, match="at least 3"):
        pipeline.run_poses(path, tmp_path / "out", pipeline.PosesOptions())
    result = runner.invoke(app, ["poses", str(path), "--out", str(tmp_path / "out2")])
    assert result.exit_code == 1 and "at least 3" in result.output


def test_window_starts_cover_every_keyframe_with_overlap():
    for frames in (3, 15, 16, 27, 40, 100):
        starts = window_starts(frames, 15, 3)
        covered = set()
        for a, b in zip(starts, starts[1:]):
            assert a + 15 - b >= 3  # shared keyframes
        for s in starts:
            covered |= set(range(s, min(s + 15, frames)))
        assert covered == set(range(frames))
    with pytest.raises(ConfigError):
        window_starts(20, 5, 1)


def test_original_size_export_scales_the_camera_and_the_points(sequence, tmp_path):
    """Working at 96 px, writing the 192 px originals: camera and 2D points scale by 2."""
    _, folder = sequence
    out = tmp_path / "orig"
    summary = pipeline.run_poses(folder / "video.mp4", out, pipeline.PosesOptions(resolution=96, dense_depth=True))
    assert summary["working_size"] == [96, 72] and summary["written_image_size"] == [192, 144]
    rec = load_model(out)
    camera = rec.cameras[1]
    assert (camera.width, camera.height) == (192, 144)
    k = summary["intrinsics_working"]
    assert camera.calibration_matrix()[0, 0] == pytest.approx(2 * k["fx"], rel=1e-6)
    assert camera.calibration_matrix()[1, 2] == pytest.approx(2 * k["cy"], rel=1e-6)
    image = next(iter(rec.images.values()))
    assert video.read_image(out / "images" / image.name).shape == (144, 192, 3)
    errors = [np.linalg.norm(camera.img_from_cam(image.cam_from_world() * rec.points3D[p.point3D_id].xyz) - p.xy)
              for p in image.points2D if p.has_point3D()]
    assert np.median(errors) < 2.0  # 2D points scaled with the camera (else ~ half the image off)
    depth = pycolmap.DepthMap()
    depth.read(str(out / "dense" / "stereo" / "depth_maps" / f"{image.name}.geometric.bin"))
    assert abs(depth.width - 96) <= 2 and abs(depth.height - 72) <= 2  # the working size (less the undistorted border)


def test_help_does_not_import_torch():
    # `flowcam --help` stays quick: torch (over a second to import) loads only when a command runs
    import subprocess
    import sys

    code = "import sys, flowcam_cli.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
