"""Depth maps: dense multi-view depth against the exact depth, the network's fill at the measured
scale, confidence that flags occlusion borders, smaller maps."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from flowcam_cli import geometry, video
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.flow import FlowSet

from conftest import keyframe_depth, load_model


def test_depth_maps_agree_with_cameras_and_flow(orbit_result):
    """Unproject keyframe i's depth, move it into keyframe i+1 with the estimated cameras,
    project: the displacement must match the optical flow (the depth and poses are one model)."""
    out, summary = orbit_result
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


def test_dense_depth_matches_the_exact_depth_at_the_trajectorys_scale(orbit_result, orbit_sequence):
    """Each keyframe's depth map, times the scale of the trajectory's Sim(3) alignment to the
    ground truth (the one scale a user gets), against the renderer's exact z-depth: the
    triangulated (confident) pixels within a few per cent, the map as a whole too, and the
    confidence map lower where the depth is worse."""
    out, summary = orbit_result
    seq, _ = orbit_sequence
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


def _run_stages(orbit_result):
    """A finished run's stages for the dense depth again: (flows, the network's result, the
    reconstruction, the working size, each keyframe's sparse points (pixels, depths), the
    network's depth scale per keyframe)."""
    from flowcam_cli import colmap, depth
    from flowcam_cli.inference import Inference
    from flowcam_cli.reconstruction import Reconstruction

    out, summary = orbit_result
    work = out / "work"
    flows, network = FlowSet.load(work / "flow"), Inference.load(work / "inference")
    rec = Reconstruction.load(work / "reconstruction")
    working = tuple(summary["working_size"])
    observations = colmap.point_observations(rec.model(), len(network.depth))
    factors = [depth.point_scale(d, xy, z, working) for d, (xy, z) in zip(network.depth, observations)]
    return flows, network, rec, working, observations, factors


def test_a_smaller_depth_size_keeps_the_dense_depths_accuracy(orbit_result, orbit_sequence):
    """`--depth-size` at half the working size: the dense depth from the run's own stages comes
    at that size (the aspect ratio kept), as accurate against the exact depth as the full-size
    maps (the bounds of the full-size test), and the same threads-or-not."""
    from flowcam_cli import colmap, depth

    out, summary = orbit_result
    seq, _ = orbit_sequence
    flows, network, rec, working, _, factors = _run_stages(orbit_result)
    model = rec.model()
    half = depth.map_size(working, max(working) // 2)
    assert half == (working[0] // 2, working[1] // 2) and depth.map_size(working, 10_000) == working
    options = depth.DepthOptions(depth_size=max(working) // 2)
    maps = {workers: list(depth.dense_depth(flows, rec.world_from_cam, colmap.read_camera(model), network.depth,
                                            factors, options, size=working, workers=workers)) for workers in (1, 2)}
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


def test_dense_depth_measures_only_within_the_range_of_the_keyframes_own_points(orbit_result):
    """A measured depth beyond twice the far or under half the near end of the keyframe's own
    sparse points' depths (their 1st and 99th percentiles) is not measured: the run's own points
    leave (almost) every measured pixel of the clean orbit; points far beyond the scene leave
    none, and the fill is then the network's depth at the points' scale, not at the scale of a
    few stray pixels."""
    from flowcam_cli import colmap, depth

    np.testing.assert_array_equal(depth.within_point_range(np.array([0.4, 0.65, 5.5, 7.0]),
                                                           np.array([1.2, 1.5, 2.0, 2.5, 3.0])),
                                  [False, True, True, False])
    with_stray = np.r_[0.01, np.linspace(2.0, 3.0, 199)]  # one stray point near the camera does not stretch it
    np.testing.assert_array_equal(depth.within_point_range(np.array([0.02, 1.05]), with_stray), [False, True])
    assert depth.within_point_range(np.array([0.01, 100.0]), np.array([1.0, 2.0])).all()  # too few points: no range
    flows, network, rec, working, observations, factors = _run_stages(orbit_result)

    camera = colmap.read_camera(rec.model())

    def maps(point_depths):
        return list(depth.dense_depth(flows, rec.world_from_cam, camera, network.depth, factors,
                                      size=working, workers=1, point_depths=point_depths))

    free, bounded, beyond = maps(None), maps([z for _, z in observations]), maps([np.full(10, 1e3)] * len(factors))
    measured = sum(int((m > 0).sum()) for m, _, _ in free)
    assert measured > 0 and sum(int((m > 0).sum()) for m, _, _ in bounded) >= 0.999 * measured
    for (m, filled, _), low, factor in zip(beyond, network.depth, factors):
        assert not m.any()
        np.testing.assert_allclose(filled, depth.upsample_depth(low, filled.shape[::-1]) * factor, rtol=1e-5)


def test_the_confidence_map_flags_occlusion_borders(orbit_result, orbit_sequence):
    """Where the exact depth jumps (an object's silhouette against the wall behind it: one side
    is hidden in the neighbouring views), the confidence is lower than on the surfaces."""
    out, summary = orbit_result
    seq, _ = orbit_sequence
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
    # measured: 0.34 against 0.68 (0.29 against 0.43 with the angle-ramp confidence; 0.46 against 0.44 before depth
    # edges lowered it)
    assert len(border_conf) >= 3 and np.mean(border_conf) < 0.8 * np.mean(surface_conf), (border_conf, surface_conf)


def test_the_summary_says_how_much_of_the_depth_is_confident(orbit_result, orbit_sequence):
    out, summary = orbit_result
    seq, _ = orbit_sequence
    shares = [float((confidence >= 0.5).mean()) for _, confidence, _ in keyframe_depth(out, summary, seq)]
    assert summary["depth"]["confident_from"] == 0.5 and summary["depth"]["confident_predicted_error"] == 0.04
    assert abs(summary["depth"]["confident_share"] - np.mean(shares)) < 0.02  # the PNG rounds to 1/255
    assert 0.2 < summary["depth"]["confident_share"] < 1.0


def _two_view_triangulation(z: np.ndarray, baseline: float, noise_px: float, seed: int = 0, chunk: int | None = None):
    """Pixels at depths z (n,) on the optical axis's plane seen from a camera moved `baseline`
    sideways and one moved -baseline, their matches disturbed by Gaussian noise of noise_px."""
    from flowcam_cli import depth

    rng = np.random.default_rng(seed)
    k = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    pixels = np.stack([rng.uniform(100, 540, len(z)), rng.uniform(80, 400, len(z))], 1)
    rays = np.concatenate([pixels, np.ones((len(z), 1))], 1) @ np.linalg.inv(k).T
    points = rays * z[:, None]
    matched, poses = [], []
    for shift in (baseline, -baseline):
        pose = np.eye(4)
        pose[0, 3] = -shift  # cam_j_from_cam: camera j sits `shift` to the right
        projected = (points + pose[:3, 3]) @ k.T
        matched.append(projected[:, :2] / projected[:, 2:] + rng.normal(0, noise_px, (len(z), 2)))
        poses.append(pose)
    valid = [np.ones(len(z), bool)] * 2
    chunked = {} if chunk is None else {"chunk": chunk}
    return depth.triangulate_pixels(rays, matched, poses, k, valid, **chunked), k


def test_the_triangulation_knows_how_its_depth_is_conditioned():
    """Sideways by b at depth z, a relative depth change moves each reprojection by f b / z
    pixels: over two such neighbours the sensitivity is sqrt(2) f b / z; the flow's noise comes
    back from the residuals."""
    from flowcam_cli import depth

    z = np.linspace(2.0, 20.0, 4000)
    found, k = _two_view_triangulation(z, baseline=0.2, noise_px=0.0)
    ok = found.agree == 2
    assert ok.all()
    np.testing.assert_allclose(found.z, z, rtol=1e-6)
    np.testing.assert_allclose(found.sensitivity, np.sqrt(2) * 500 * 0.2 / z, rtol=1e-3)
    found, _ = _two_view_triangulation(z, baseline=0.2, noise_px=0.5)
    assert abs(depth.flow_noise_px(found, found.agree == 2) - 0.5) < 0.05


def test_a_confident_pixel_is_one_whose_predicted_depth_error_is_small():
    """The confidence is 0.5 where the predicted relative error is CONFIDENT_ERROR, and falls
    where neighbours disagree; with real noise the confident pixels' actual error is within it,
    the others' above it."""
    from flowcam_cli import depth

    error = np.array([depth.CONFIDENT_ERROR])
    all_agree = depth.pixel_confidence(error, np.array([2]), np.array([2]))
    none_agree = depth.pixel_confidence(error, np.array([0]), np.array([2]))
    np.testing.assert_allclose(all_agree, 0.5)
    np.testing.assert_allclose(none_agree, 0.5 * (1 - depth.AGREE_WEIGHT))

    z = np.linspace(2.0, 12.0, 20000)
    found, _ = _two_view_triangulation(z, baseline=0.1, noise_px=0.5, seed=1)
    measured = found.agree == 2
    confidence = depth.pixel_confidence(depth.predicted_error(found, measured), np.full(len(z), 2), np.full(len(z), 2))
    error = np.abs(found.z - z) / z
    confident = measured & (confidence >= depth.CONFIDENT)
    doubtful = measured & (confidence < depth.CONFIDENT)
    assert 0.2 < confident.mean() < 0.8
    assert error[confident].mean() < depth.CONFIDENT_ERROR < error[doubtful].mean()


def test_the_triangulation_is_the_same_chunk_by_chunk_and_reports_the_widest_angle():
    """Pixels are triangulated a chunk at a time: any chunk size gives the same result; the
    angle reported is the widest between the pixel's ray and a neighbour's ray to the point."""
    z = np.linspace(2.0, 20.0, 4000)
    whole, k = _two_view_triangulation(z, baseline=0.2, noise_px=0.3)
    chunked, _ = _two_view_triangulation(z, baseline=0.2, noise_px=0.3, chunk=333)
    for name, a, b in zip(whole._fields, whole, chunked):
        assert np.array_equal(a, b), name
    rng = np.random.default_rng(0)  # the helper's pixels
    pixels = np.stack([rng.uniform(100, 540, len(z)), rng.uniform(80, 400, len(z))], 1)
    point = (np.concatenate([pixels, np.ones((len(z), 1))], 1) @ np.linalg.inv(k).T) * whole.z[:, None]
    widest = np.zeros(len(z))
    for shift in (0.2, -0.2):
        other = point - np.array([shift, 0.0, 0.0])  # the point from the neighbour's centre
        cross = np.linalg.norm(np.cross(point, other), axis=1)
        widest = np.maximum(widest, np.degrees(np.arctan2(cross, np.einsum("ij,ij->i", point, other))))
    np.testing.assert_allclose(whole.angle, widest, rtol=1e-6)


def test_the_cross_check_counts_the_neighbours_that_measured_a_point_and_agree():
    """A point moved into a neighbour is checked against the depth that neighbour measured where
    it lands: at that depth it agrees, 10 % off it does not, and where the neighbour measured
    nothing (or the point leaves its view) it is not checked; any chunk size counts the same."""
    from flowcam_cli import colmap, depth

    height, width = 48, 64
    k = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    camera = colmap.make_camera("pinhole", (width, height), k)
    pose = np.eye(4)
    pose[0, 3] = -0.1  # cam_j_from_cam: the neighbour 0.1 to the right
    measured_j = np.full(height * width, 3.0)  # it sees a wall at depth 3
    measured_j[-width * 8:] = 0.0  # and measured nothing in its bottom 8 rows
    error_j = np.full(height * width, 0.01)
    rng = np.random.default_rng(2)
    pixels = np.stack([rng.uniform(0, width, 500), rng.uniform(0, height, 500)], 1)
    rays = np.concatenate([pixels, np.ones((500, 1))], 1) @ np.linalg.inv(k).T
    off = rng.random(500) < 0.5
    points = rays * np.where(off, 3.3, 3.0)[:, None]
    args = (np.full(500, 0.01), [(pose, measured_j, error_j)], k, camera, (1.0, 1.0), (height, width))
    consistent, checked = depth.cross_check(points, *args)
    lands = (pose[:3, :3] @ points.T).T + pose[:3, 3]
    u, v = lands[:, 0] / lands[:, 2] * k[0, 0] + k[0, 2], lands[:, 1] / lands[:, 2] * k[1, 1] + k[1, 2]
    seen = (u >= 0) & (u < width) & (v >= 0) & (v < height - 8)
    assert 100 < seen.sum() < 500
    np.testing.assert_array_equal(checked, seen)
    np.testing.assert_array_equal(consistent, seen & ~off)
    again = depth.cross_check(points, *args, chunk=37)
    np.testing.assert_array_equal(again[0], consistent)
    np.testing.assert_array_equal(again[1], checked)


def test_a_point_far_beyond_a_distorted_view_is_not_looked_up_in_it():
    """A lens's polynomial folds a direction far outside the image back into it (1 + k2 r^4 = 0
    at r = 2.11 for k2 = -0.05: the image's centre): the consistency check must not look such a
    point up, while one inside the view is."""
    from flowcam_cli import colmap, depth

    width = height = 200
    k = np.array([[200.0, 0, 100], [0, 200, 100], [0, 0, 1]])
    camera = colmap.make_camera("radial", (width, height), k, (0.0, -0.05))
    assert np.abs(colmap.distorted_pixels(camera, np.array([[100 + 200 * 20 ** 0.25, 100.0]])) - 100).max() < 1
    inside, beyond = np.array([0.1, 0.05, 1.0]) * 3, np.array([20 ** 0.25, 0, 1.0]) * 3
    measured = np.full(height * width, 3.0)
    args = (np.full(2, 0.01), [(np.eye(4), measured, np.full(height * width, 0.01))], k, camera, (1.0, 1.0),
            (height, width))
    consistent, checked = depth.cross_check(np.stack([inside, beyond]), *args)
    assert list(checked) == [1, 0] and list(consistent) == [1, 0]


def test_neighbour_flows_read_each_pair_once_through_the_cache():
    """The keyframes of a sliding window chain the same flows: through a `OneWayCache` each
    pair's flow one way is read once, and the chained flows are those read directly."""
    from flowcam_cli import depth

    class Flows:
        reads = 0

        def one_way(self, i, backward=False):
            Flows.reads += 1
            seeded = np.random.default_rng(2 * i + backward)
            return seeded.normal(0, 0.3, (6, 8, 2)).astype(np.float32), seeded.random((6, 8)) > 0.1

    frames = 10
    cache = depth.OneWayCache(Flows(), 2 * (2 * 3 + 2 + 1))
    for frame in range(frames):
        direct = depth.neighbour_flows(Flows(), frame, frames, 3)
        cached = depth.neighbour_flows(cache, frame, frames, 3)
        assert [j for j, *_ in cached] == [j for j, *_ in direct]
        for (_, flow_a, valid_a), (_, flow_b, valid_b) in zip(direct, cached):
            np.testing.assert_array_equal(flow_a, flow_b)
            np.testing.assert_array_equal(valid_a, valid_b)
    Flows.reads = 0
    cache = depth.OneWayCache(Flows(), 2 * (2 * 3 + 2 + 1))
    for frame in range(frames):
        depth.neighbour_flows(cache, frame, frames, 3)
    assert Flows.reads == 2 * (frames - 1)  # every pair, both ways, once


def test_the_network_fill_takes_each_cells_median_ratio():
    """Each cell of the scale grid takes the median of its measured / network ratios (the lower
    of the two middle ones for an even count), whatever the order they come in."""
    from flowcam_cli.depth import network_fill

    rng = np.random.default_rng(4)
    network = np.full((10, 10), 2.0, np.float32)
    measured = np.zeros(100)
    at = rng.permutation(100)
    ratios = [1.0] * 29 + [2.0, 3.0] + [4.0] * 29  # 60: the lower middle one is 2
    measured[at[:60]] = 2.0 * np.array(ratios)
    fill = network_fill(network, measured.reshape(10, 10), 1.0, rows=1, min_pixels=1)
    np.testing.assert_allclose(fill, 2.0 * 2.0, rtol=1e-6)
    measured[at[60]] = 2.0 * 5.0  # 61: the middle one is 3
    fill = network_fill(network, measured.reshape(10, 10), 1.0, rows=1, min_pixels=1)
    np.testing.assert_allclose(fill, 2.0 * 3.0, rtol=1e-6)


def test_bars_kept_around_the_picture_have_no_depth_and_the_shares_count_the_picture(small_result, tmp_path):
    """The small clip letterboxed, its bars kept (`--keep-bars`): the keyframe stage finds the
    picture, the depth maps hold 0 (unknown, confidence 0) in the bars and depth inside, and the
    measured and confident shares are of the picture's pixels (about the clip's own without bars,
    not three quarters of it)."""
    import json

    from flowcam_cli.training import synthetic

    from conftest import QUICK, poses, write_video

    seq = synthetic.render_sequence("orbit", "room", n_frames=24, width=128, height=96, seed=3, motion_scale=1.5)
    clip = write_video(tmp_path / "barred.mp4", [np.pad(im, ((16, 16), (0, 0), (0, 0))) for im in seq.images], 12.0)
    summary = poses(clip, tmp_path / "out", keep_bars=True, **QUICK)
    x0, y0, x1, y1 = summary["keyframes"]["picture"]
    assert (x0, x1) == (0, 128) and 12 <= y0 <= 18 and 110 <= y1 <= 116
    for name in summary["images"]:
        stem = name.rsplit(".", 1)[0]
        depth = np.load(tmp_path / "out" / "depth" / f"{stem}.npy")
        confidence = cv2.imread(str(tmp_path / "out" / "depth" / f"{stem}.confidence.png"), cv2.IMREAD_UNCHANGED)
        rows = depth.shape[0]
        assert not depth[: rows * 12 // 128].any() and not depth[rows * 116 // 128:].any()
        assert (depth[rows * 20 // 128: rows * 108 // 128] > 0).mean() > 0.95
        assert not confidence[: confidence.shape[0] * 12 // 128].any()
    plain = json.loads((small_result / "summary.json").read_text())["depth"]
    assert summary["depth"]["measured_share"] == pytest.approx(plain["measured_share"], abs=0.1)
