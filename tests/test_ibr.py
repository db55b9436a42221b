"""Image-based rendering: the warp's conventions on scenes whose views are known exactly, the
depth vote, the crack and hole fills, what counts as unseen, the choice of sources."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flowcam_cli import ibr
from flowcam_cli.render import look_at

K = np.array([[60.0, 0.0, 40.0], [0.0, 60.0, 30.0], [0.0, 0.0, 1.0]])
SIZE = (80, 60)
UP = np.array([0.0, -1.0, 0.0])


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth colour pattern on the plane z = 4 (world x, y in scene units) → (..., 3) uint8."""
    r = 0.5 + 0.5 * np.sin(3.1 * x + 0.3)
    g = 0.5 + 0.5 * np.cos(2.3 * y - 0.7)
    b = 0.5 + 0.5 * np.sin(1.7 * (x + y))
    return (np.stack([r, g, b], -1) * 255).round().astype(np.uint8)


def view_of_plane(world_from_cam: np.ndarray, depth_plane: float = 4.0):
    """The exact image and z-depth of the textured plane z = depth_plane seen by a camera."""
    width, height = SIZE
    j, i = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([(j - K[0, 2]) / K[0, 0], (i - K[1, 2]) / K[1, 1], np.ones_like(j)], -1)
    directions = rays @ world_from_cam[:3, :3].T
    centre = world_from_cam[:3, 3]
    t = (depth_plane - centre[2]) / directions[..., 2]
    hit = centre + t[..., None] * directions
    z = t  # the rays' third camera coordinate is 1, so t is the z-depth when the camera looks along +z
    return texture(hit[..., 0], hit[..., 1]), z.astype(np.float32)


def camera_at(x: float, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    forward = np.array([math.sin(math.radians(yaw_deg)), 0.0, math.cos(math.radians(yaw_deg))])
    eye = np.array([x, y, 0.0])
    return look_at(eye, eye + forward, UP)


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * math.log10(255**2 / max(mse, 1e-12))


def plane_source(world_from_cam):
    image, depth = view_of_plane(world_from_cam)
    return ibr.make_source(image, depth, None, world_from_cam, K)


def test_a_view_between_two_sources_matches_the_exact_image():
    left, right = camera_at(-0.3), camera_at(0.3)
    target = camera_at(0.05, 0.05)  # between them, a little above: a translation no source had
    view = ibr.render_view([plane_source(left), plane_source(right)], target, K, SIZE)
    truth, truth_depth = view_of_plane(target)
    inner = (slice(4, -4), slice(8, -8))  # the sources' fields of view cover all but the margins
    assert psnr(view.rgb[inner], truth[inner]) > 30
    assert np.allclose(view.depth[inner], truth_depth[inner], rtol=0.02)
    assert view.unseen_share < 0.05


def test_the_source_s_own_camera_gives_back_its_image():
    camera = camera_at(0.2, yaw_deg=5)
    source = plane_source(camera)
    view = ibr.render_view([source], camera, K, SIZE)
    image, _ = view_of_plane(camera)
    assert psnr(view.rgb, image) > 35
    assert view.unseen_share == 0.0


def test_twice_the_size_needs_twice_the_focal_and_gives_the_same_picture():
    camera = camera_at(0.0)
    source = plane_source(camera_at(0.1))
    small = ibr.render_view([source], camera, K, SIZE)
    k2 = K.copy()
    k2[:2] *= 2
    large = ibr.render_view([source], camera, k2, (2 * SIZE[0], 2 * SIZE[1]))
    shrunk = large.rgb.reshape(SIZE[1], 2, SIZE[0], 2, 3).mean((1, 3))
    assert psnr(shrunk[4:-4, 4:-10], small.rgb[4:-4, 4:-10]) > 28


def test_the_depth_vote_passes_over_a_stray_point_in_front_of_a_surface_the_others_see():
    far = torch.full((3, 1, 1), 4.0)
    far[0] = 1.0  # one source has a stray near point there
    assert ibr.fuse_depth(far, 0.1).item() == pytest.approx(4.0)
    occluder = torch.tensor([[[1.0]], [[1.02]], [[float("inf")]]])  # two see a near surface, one sees nothing
    assert ibr.fuse_depth(occluder, 0.1).item() == pytest.approx(1.0)
    empty = torch.full((2, 1, 1), float("inf"))
    assert torch.isinf(ibr.fuse_depth(empty, 0.1)).all()
    alone = torch.tensor([[[2.0]], [[float("inf")]]])  # one source sees it: taken as it is
    assert ibr.fuse_depth(alone, 0.1).item() == 2.0
    split = torch.tensor([[[3.0]], [[6.0]]])  # no two agree: the nearest
    assert ibr.fuse_depth(split, 0.1).item() == 3.0


def test_cracks_close_with_the_nearest_surface_holes_with_the_farther():
    zbuf = torch.full((1, 5, 5), 2.0)
    zbuf[0, :, 3:] = 5.0
    zbuf[0, 2, 2] = float("inf")  # a crack beside the edge of the near surface
    closed = ibr.close_cracks(zbuf, 1)
    assert closed[0, 2, 2].item() == 2.0
    assert closed.shape == zbuf.shape and torch.isfinite(closed).all()
    depth = torch.full((9, 9), 2.0)
    depth[:, 5:] = 5.0
    depth[3:6, 4:6] = 0.0  # a disocclusion at the near surface's edge
    filled = ibr.fill_holes(depth, 4)
    assert (filled[3:6, 4:6] == 5.0).all()
    assert (ibr.fill_holes(torch.zeros(4, 4), 4) == 0).all()  # nothing to fill from


def test_close_cracks_keeps_an_empty_border_empty():
    zbuf = torch.full((1, 6, 6), float("inf"))
    zbuf[0, 2:4, 2:4] = 3.0
    closed = ibr.close_cracks(zbuf, 1)
    assert torch.isinf(closed[0, 0]).all() and torch.isinf(closed[0, :, 0]).all()  # no FLT_MAX at the border
    assert (closed[0, 1:5, 1:5] == 3.0).all()


def test_a_view_looking_away_is_unseen_and_fades_to_grey():
    source = plane_source(camera_at(0.0))
    away = camera_at(0.0, yaw_deg=180)
    view = ibr.render_view([source], away, K, SIZE)
    assert view.unseen_share == 1.0 and (view.depth == 0).all()
    assert np.abs(view.rgb.astype(int) - round(255 * ibr.GREY)).max() <= 1
    assert ibr.unseen_share([source.points], away, K, SIZE) == 1.0
    assert ibr.unseen_share([source.points], camera_at(0.0), K, SIZE) == 0.0


def test_the_fade_carries_the_nearest_colours_into_a_half_unseen_view():
    source = plane_source(camera_at(0.0))
    view = ibr.render_view([source], camera_at(0.0, yaw_deg=35), K, SIZE)
    assert 0.1 < view.unseen_share < 0.9
    edge = view.unseen[view.unseen.shape[0] // 2].argmax()  # the first unseen column of the middle row
    row = view.rgb[view.unseen.shape[0] // 2].astype(int)
    assert np.abs(row[edge] - row[edge - 2]).max() < 60  # no hard step to grey at the border of the filmed part


def test_depth_edges_do_not_warp_forward():
    depth = np.full((20, 20), 2.0, np.float32)
    depth[:, 10:] = 8.0
    source = ibr.make_source(np.zeros((20, 20, 3), np.uint8), depth, None, np.eye(4), K)
    assert len(source.points) < 20 * 20 - 20 * 4  # the columns beside the step are left out
    assert len(source.points) > 20 * 10


def test_nearest_sources_prefers_near_cameras_and_never_faces_away():
    sources = np.stack([camera_at(x) for x in (-2.0, -1.0, 0.0, 1.0, 2.0)] + [camera_at(0.1, yaw_deg=180)])
    spacing = ibr.source_spacing(sources[:5])
    assert spacing == pytest.approx(1.0)
    chosen = ibr.nearest_sources(sources, camera_at(0.4), 2, spacing)
    assert chosen == [2, 3]
    assert 5 not in ibr.nearest_sources(sources, camera_at(0.1), 5, spacing)
    turned = ibr.nearest_sources(sources, camera_at(0.0, yaw_deg=60), 1, spacing)
    assert turned == [2]
