"""The pycolmap home: the model reader's conventions (by name, cam_from_world), the focal length's
uncertainty against the spread of repeated adjustments."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pycolmap
import pytest

from flowcam_cli import colmap
from flowcam_cli.colmap import frame_index_from_name, read_world_from_cam
from flowcam_cli.errors import InputError

from conftest import assert_same_trajectory, noisy_scene, random_trajectory, write_colmap


def test_the_focal_uncertainty_matches_the_spread_of_repeated_adjustments():
    """The reported 1-sigma focal uncertainty (bundle-adjustment covariance) agrees with the
    spread of the focal length over repeated adjustments with fresh noise, and grows with it."""
    rng = np.random.default_rng(3)
    focals, predicted = [], []
    for _ in range(12):
        rec = noisy_scene(rng, 1.0)
        colmap.bundle_adjust(rec, refine_focal=True, loss_scale_px=10.0, max_iterations=50)
        focals.append(rec.cameras[1].params[0])
        predicted.append(colmap.focal_uncertainty(rec, refine_extra=False)["focal_std_px"])
    spread, sigma = float(np.std(focals, ddof=1)), float(np.median(predicted))
    assert 0.5 * spread < sigma < 2.0 * spread, (spread, sigma)
    louder = noisy_scene(np.random.default_rng(4), 3.0)
    colmap.bundle_adjust(louder, refine_focal=True, loss_scale_px=10.0, max_iterations=50)
    assert colmap.focal_uncertainty(louder, refine_extra=False)["focal_std_px"] > 2 * sigma


def test_colmap_reader_maps_by_name_and_pins_cam_from_world(tmp_path):
    assert frame_index_from_name("frame_000012.png") == 12
    assert frame_index_from_name("cam2/img_7_000045.jpg") == 45
    with pytest.raises(InputError, match="no frame number"):
        frame_index_from_name("left.png")
    traj = {k: m for k, m in random_trajectory(9).items() if k != 4}
    write_colmap(tmp_path, traj, rng=np.random.default_rng(3))
    assert_same_trajectory(read_world_from_cam(tmp_path), traj)
    # COLMAP stores cam_from_world: its projection centre is our world_from_cam's centre
    rec = pycolmap.Reconstruction(str(tmp_path))
    for image in rec.images.values():
        k = frame_index_from_name(image.name)
        np.testing.assert_allclose(image.projection_center(), traj[k][:3, 3], atol=1e-9)
    with pytest.raises(InputError, match="cannot read a COLMAP model"):
        read_world_from_cam(tmp_path / "missing")


def _perturbed_scene(seed: int):
    rec = noisy_scene(np.random.default_rng(seed), 1.0)
    rng = np.random.default_rng(seed + 100)
    for point in rec.points3D.values():  # off the truth, so the adjustment has work to do
        point.xyz = point.xyz + rng.normal(0.0, 0.05, 3)
    return rec


def test_an_adjustment_pass_ends_converged_stalled_or_at_its_cap_and_says_which(monkeypatch):
    """A pass stops when Ceres converges or when a chunk of iterations lowers the cost by less
    than STALLED_REDUCTION of it (both `converged`); only a pass cut off by its iteration cap
    while still making progress is NO_CONVERGENCE, which the verdict calls weak."""
    flags = {"refine_focal": True, "loss_scale_px": 10.0}
    run = colmap.bundle_adjust(_perturbed_scene(6), **flags, max_iterations=200)
    assert run["converged"] and run["termination"] in ("CONVERGENCE", "STALLED") and run["iterations"] < 200
    monkeypatch.setattr(colmap, "ITERATION_CHUNK", 1)  # too short to converge in
    monkeypatch.setattr(colmap, "STALLED_REDUCTION", 1.0)  # any chunk lowers the cost by less than all of it
    again = colmap.bundle_adjust(_perturbed_scene(6), **flags, max_iterations=200)
    assert again["termination"] == "STALLED" and again["converged"] and again["iterations"] <= 2
    monkeypatch.setattr(colmap, "STALLED_REDUCTION", 0.0)
    capped = colmap.bundle_adjust(_perturbed_scene(7), **flags, max_iterations=1)
    assert capped["termination"] == "NO_CONVERGENCE" and not capped["converged"]


def test_an_image_is_registered_from_its_2d_3d_correspondences():
    from flowcam_cli.colmap import make_camera, register_image

    rng = np.random.default_rng(4)
    camera = make_camera("pinhole", (320, 240), np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]]))
    angle = np.radians(7.0)
    truth = np.eye(4)
    truth[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    truth[:3, 3] = [0.3, -0.1, 0.2]
    world = rng.uniform([-2, -1.5, 3], [2, 1.5, 6], (300, 3))
    local = world @ truth[:3, :3].T + truth[:3, 3]
    pixels = local[:, :2] / local[:, 2:] * 200 + [160, 120] + rng.normal(0, 0.3, (300, 2))
    pixels[:60] += rng.uniform(-40, 40, (60, 2))  # outliers
    pose, inliers = register_image(pixels, world, camera, max_error_px=2.0)
    assert np.abs(pose - truth).max() < 5e-3
    assert inliers[60:].mean() > 0.95 and inliers[:60].mean() < 0.2


def test_images_added_to_a_model_keep_every_observation():
    from flowcam_cli.colmap import build_reconstruction, make_camera, with_images

    rng = np.random.default_rng(0)
    camera = make_camera("pinhole", (320, 240), np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]]))
    world_from_cam = np.stack([np.eye(4)] * 3)
    world_from_cam[:, 0, 3] = [0.0, 0.2, 0.4]
    points = rng.uniform([-1, -1, 4], [1, 1, 6], (50, 3))
    point_of, frame_of, xy = [], [], []
    for frame in range(3):
        local = points - world_from_cam[frame, :3, 3]
        point_of += list(range(50))
        frame_of += [frame] * 50
        xy.append(local[:, :2] / local[:, 2:] * 200 + [160, 120])
    rec = build_reconstruction(world_from_cam, ["a.png", "b.png", "c.png"], camera,
                               (np.array(point_of), np.array(frame_of), np.concatenate(xy)), points,
                               np.zeros((50, 3), np.uint8))
    rec.update_point_3d_errors()
    between = np.eye(4)
    between[0, 3] = -0.1
    order = [(1, "a.png", np.linalg.inv(world_from_cam[0])), (None, "ab.png", between),
             (2, "b.png", np.linalg.inv(world_from_cam[1])), (3, "c.png", np.linalg.inv(world_from_cam[2]))]
    merged = with_images(rec, order)
    assert [merged.images[i].name for i in sorted(merged.images)] == ["a.png", "ab.png", "b.png", "c.png"]
    assert merged.images[2].num_points2D() == 0 and merged.images[4].num_points3D == 50
    assert merged.num_points3D() == 50
    assert np.allclose(merged.images[2].cam_from_world().matrix(), between[:3])
    assert merged.compute_mean_reprojection_error() < 1e-6


def test_the_undistortion_by_its_map_is_pycolmaps_at_the_centres_and_close_between():
    """`pinhole_pixels_by_map`: exact (to float32) at the pixel centres the map holds, within a
    hundredth of a pixel between them away from the image's edge; no map for a pinhole camera."""
    k = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    camera = colmap.make_camera("radial", (320, 240), k, (0.08, -0.05))
    assert colmap.undistortion_map(colmap.make_camera("pinhole", (320, 240), k)) is None
    offsets = colmap.undistortion_map(camera)
    assert offsets.shape == (240, 320, 2)
    rng = np.random.default_rng(2)
    centres = rng.integers(0, [320, 240], (500, 2)) + 0.5
    assert np.abs(colmap.pinhole_pixels_by_map(offsets, centres) - colmap.pinhole_pixels(camera, centres)).max() < 1e-4
    between = rng.uniform([1, 1], [319, 239], (5000, 2))
    exact = colmap.pinhole_pixels(camera, between)
    assert np.abs(exact - between).max() > 2  # a lens that moves pixels
    assert np.abs(colmap.pinhole_pixels_by_map(offsets, between) - exact).max() < 0.01


@pytest.mark.parametrize("model, distortion", [("pinhole", None), ("simple_pinhole", None), ("simple_radial", (0.1,)),
                                               ("radial", (0.08, -0.05)), ("opencv", (0.08, -0.05, 0.004, -0.003))])
def test_the_projection_through_a_lens_is_pycolmaps(model, distortion):
    """`image_from_normalized` (numpy over COLMAP's polynomials) gives pycolmap's `img_from_cam`
    for every model we write — the tangential terms' order too, which a swapped p1, p2 breaks —
    and `distorted_pixels` inverts `pinhole_pixels`."""
    k = np.array([[300.0, 0, 160], [0, 310, 120], [0, 0, 1]])
    camera = colmap.make_camera(model, (320, 240), k, distortion)
    uv = np.random.default_rng(3).uniform(-0.6, 0.6, (400, 2))
    expected = camera.img_from_cam(np.c_[uv, np.ones(len(uv))])
    x, y = colmap.image_from_normalized(camera)(uv[:, 0].reshape(20, 20), uv[:, 1].reshape(20, 20))
    assert x.shape == (20, 20)
    np.testing.assert_allclose(np.c_[x.ravel(), y.ravel()], expected, atol=1e-9)
    pixels = np.random.default_rng(4).uniform([10, 10], [310, 230], (200, 2))
    back = colmap.distorted_pixels(camera, colmap.pinhole_pixels(camera, pixels))
    np.testing.assert_allclose(back, pixels, atol=1e-6)


def test_the_observations_read_packed_are_pycolmaps_point_by_point(monkeypatch):
    """`observations_by_image` reads the 2D points from COLMAP's binary model in one go: the same
    indices, point ids, pixels and camera-frame points as pycolmap's objects one at a time, with
    observations deleted (2D points left without a 3D point), a point gone and an image unposed."""
    rec = noisy_scene(np.random.default_rng(5), 0.5)
    image = rec.images[3]
    observed = image.get_observation_point2D_idxs()
    rec.delete_observation(3, observed[0])
    rec.delete_observation(3, observed[5])
    rec.delete_point3D(next(iter(rec.point3D_ids())))
    rec.deregister_frame(rec.images[6].frame_id)  # an image without a pose: not written, not read
    assert colmap._packed_points2d(rec) is not None
    packed = list(colmap.observations_by_image(rec))
    monkeypatch.setattr(colmap, "_packed_points2d", lambda rec: None)
    one_by_one = list(colmap.observations_by_image(rec))
    assert [a[0].image_id for a in packed] == [b[0].image_id for b in one_by_one] and len(packed) == 7
    counts = {a[0].image_id: len(a[1]) for a in packed}
    assert counts[3] == rec.images[3].num_points3D < counts[2]
    for a, b in zip(packed, one_by_one):
        for x, y in zip(a[1:], b[1:]):
            np.testing.assert_array_equal(x, y)


PNG_WRITES = ("import numpy as np, cv2\n"
              "image = np.random.default_rng(0).integers(0, 65535, (305, 1009), dtype=np.uint16)\n"
              "for _ in range(300):\n"
              "    assert cv2.imencode('.png', image)[0]\n")


def test_pycolmap_is_loaded_after_opencv_so_that_png_writes_survive():
    """With pycolmap's native library loaded before OpenCV, OpenCV's PNG writer corrupts the heap
    and glibc aborts the process (measured: within 300 encodes, every time); the module that
    imports pycolmap loads OpenCV first, and flowcam warns where the user's own code imported
    pycolmap first."""
    safe = subprocess.run([sys.executable, "-c", "import flowcam_cli.colmap\n" + PNG_WRITES],
                          capture_output=True, text=True, timeout=120)
    assert safe.returncode == 0, safe.stderr[-2000:]
    warned = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-c", "import pycolmap, flowcam_cli"],
                            capture_output=True, text=True, timeout=120)
    assert warned.returncode != 0 and "import cv2 or flowcam_cli before pycolmap" in warned.stderr
    quiet = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-c", "import cv2, pycolmap, flowcam_cli"],
                           capture_output=True, text=True, timeout=120)
    assert quiet.returncode == 0, quiet.stderr[-2000:]


def test_a_global_mapper_that_finds_no_model_says_so_in_its_report_and_not_on_stderr(tmp_path, capfd):
    rng = np.random.default_rng(0)
    camera = pycolmap.Camera(model="PINHOLE", width=320, height=240, params=[300, 300, 160, 120])
    keypoints = [rng.uniform(0, 300, (200, 2)) for _ in range(3)]
    pairs = [(0, 1), (1, 2), (0, 2)]
    matches = [np.stack([np.arange(200), rng.permutation(200)], 1) for _ in pairs]  # no scene behind them
    found, mapped, report = colmap.global_mapping(["a.png", "b.png", "c.png"], camera, keypoints, pairs, matches,
                                                  intrinsics_known=True, work=tmp_path)
    assert found == [] and mapped is None and report["models"] == []
    assert "Failed to create sparse model" not in capfd.readouterr().err  # glog's E-lines: noise to a user
