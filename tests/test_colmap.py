"""The pycolmap home: the model reader's conventions (by name, cam_from_world), the focal length's
uncertainty against the spread of repeated adjustments."""

from __future__ import annotations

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
