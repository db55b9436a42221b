"""Synthetic scenes: shapes, exact z-depth, multi-view consistency of poses / depth / texture,
trajectory kinds, texture richness and the ground-truth folder layout."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from flowcam_cli.errors import ConfigError, ExportError
from flowcam_cli.training import synthetic as S
from flowcam_cli.training.synthetic.trajectories import CURVE_LEAD

W, H = 96, 72  # small renders keep the whole file fast


# ------------------------------------------------------------------------------------------
# helpers: the geometry is written out here, independently of the library
# ------------------------------------------------------------------------------------------


def pixel_centres(height: int, width: int) -> np.ndarray:
    """(height * width, 3) homogeneous pixel centres (j + 0.5, i + 0.5, 1), row-major."""
    jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([jj, ii, np.ones_like(jj)], -1).reshape(-1, 3)


def project_into(depth_i, world_from_cam_i, world_from_cam_j, k):
    """Unproject frame i's pixels with their depth, return (uv in frame j (point, 2), z in j)."""
    height, width = depth_i.shape
    pix = pixel_centres(height, width)
    cam_i = (pix @ np.linalg.inv(k).T) * depth_i.reshape(-1, 1).astype(np.float64)
    world = cam_i @ world_from_cam_i[:3, :3].T + world_from_cam_i[:3, 3]
    cam_j = (world - world_from_cam_j[:3, 3]) @ world_from_cam_j[:3, :3]
    uvw = cam_j @ k.T
    return uvw[:, :2] / uvw[:, 2:3], cam_j[:, 2]


def bilinear(image, uv):
    """Sample image (height, width, channel) at continuous pixel coords uv (point, 2) where the
    centre of pixel (i, j) is (j + 0.5, i + 0.5)."""
    height, width = image.shape[:2]
    img = image.reshape(height, width, -1).astype(np.float64)
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0 = np.clip(np.floor(x).astype(int), 0, width - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, height - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


def warp_check(images, depth, world_from_cam, k, i, j):
    """Colour difference and relative z error of frame i's visible pixels seen in frame j."""
    height, width = depth.shape[1:]
    uv, z = project_into(depth[i], world_from_cam[i], world_from_cam[j], k)
    col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (z > 0) & (col >= 1) & (col < width - 1) & (row >= 1) & (row < height - 1)
    nearest = depth[j][np.clip(row, 0, height - 1), np.clip(col, 0, width - 1)]
    visible = inside & (np.abs(z - nearest) < 0.02 * z)  # not occluded
    # 1 / z is affine in pixel coordinates on a plane, so its bilinear interpolation is exact there
    inv_depth_j = bilinear(1.0 / depth[j].astype(np.float64), uv)[:, 0]
    rel_z = np.abs(z * inv_depth_j - 1.0)[visible]
    colour = np.abs(images[i].reshape(-1, 3).astype(np.float64) - bilinear(images[j], uv)).mean(1)[visible]
    return visible.mean(), colour.mean(), rel_z


def mean_flow_px(depth_i, world_from_cam_i, world_from_cam_j, k):
    uv, _ = project_into(depth_i, world_from_cam_i, world_from_cam_j, k)
    return np.linalg.norm(uv - pixel_centres(*depth_i.shape)[:, :2], axis=1).mean()


def rotation_angle(a, b):
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, c)))


def rotation_from_quat_xyzw(x, y, z, w):
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def hand_scene(*primitives):
    """A scene with only the given primitives (materials / texture of room seed 0)."""
    return dataclasses.replace(S.make_scene("room", 0), primitives=tuple(primitives))


@pytest.fixture(scope="module")
def orbit_room():
    return S.render_sequence("orbit", "room", n_frames=4, width=W, height=H, seed=3)


# ------------------------------------------------------------------------------------------
# basics
# ------------------------------------------------------------------------------------------


def test_shapes_dtypes_and_depth_positive_everywhere(orbit_room):
    seq = orbit_room
    assert seq.images.shape == (4, H, W, 3) and seq.images.dtype == np.uint8
    assert seq.depth.shape == (4, H, W) and seq.depth.dtype == np.float32
    assert seq.world_from_cam.shape == (4, 4, 4) and seq.world_from_cam.dtype == np.float64
    assert seq.intrinsics.shape == (3, 3) and seq.intrinsics.dtype == np.float64
    assert np.isfinite(seq.depth).all() and (seq.depth > 0).all()
    np.testing.assert_array_equal(seq.world_from_cam[:, 3], np.tile([0, 0, 0, 1.0], (4, 1)))
    fx = (W / 2) / math.tan(math.radians(30.0))
    np.testing.assert_allclose(seq.intrinsics, [[fx, 0, W / 2], [0, fx, H / 2], [0, 0, 1]])
    assert (seq.kind, seq.scene, seq.seed, seq.fps) == ("orbit", "room", 3, 15.0)

    ground = S.render_sequence("shake", "ground", n_frames=2, width=48, height=36, seed=5)
    assert np.isfinite(ground.depth).all() and (ground.depth > 0).all()
    assert ground.depth.max() > 20  # the far backdrop is seen, no ray is left empty


def test_same_seed_is_identical_and_a_different_seed_is_a_different_scene():
    a = S.render_sequence("pan", "ground", n_frames=2, width=48, height=36, seed=11)
    b = S.render_sequence("pan", "ground", n_frames=2, width=48, height=36, seed=11)
    c = S.render_sequence("pan", "ground", n_frames=2, width=48, height=36, seed=12)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.world_from_cam, b.world_from_cam)
    assert np.abs(a.images.astype(int) - c.images).mean() > 10
    s11, s12 = S.make_scene("room", 11), S.make_scene("room", 12)
    assert len(s11.primitives) != len(s12.primitives) or any(
        not np.allclose(p.center, q.center) for p, q in zip(s11.primitives, s12.primitives))


def test_unknown_kinds_are_config_errors():
    with pytest.raises(ConfigError):
        S.make_scene("beach")
    with pytest.raises(ConfigError):
        S.render_sequence("dolly", n_frames=1, width=8, height=8)


# ------------------------------------------------------------------------------------------
# exact z-depth
# ------------------------------------------------------------------------------------------


def test_depth_is_z_not_ray_distance_on_a_fronto_parallel_wall():
    # inside a box whose +z wall is 2 m ahead and whose other walls are far away
    scene = hand_scene(S.Primitive("box", np.zeros(3), np.eye(3), np.array([50.0, 50.0, 2.0]), (0,), inside=True))
    k = S.intrinsics_from_fov(W, H, 60.0)
    _, depth = S.render_views(scene, np.eye(4), k, W, H)
    np.testing.assert_allclose(depth[0], 2.0, rtol=1e-6)
    ray_distance = 2.0 * np.linalg.norm(pixel_centres(H, W) @ np.linalg.inv(k).T, axis=1)
    assert ray_distance.max() > 2.2  # ray distance would not be constant

    # a camera turned 25 degrees: the z-depth of the plane z = 2 (world) is 2 / (R d)_z
    yaw = math.radians(25.0)
    pose = np.eye(4)
    pose[:3, :3] = [[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]]
    _, depth = S.render_views(scene, pose, k, W, H)
    dirs_world = (pixel_centres(H, W) @ np.linalg.inv(k).T) @ pose[:3, :3].T
    np.testing.assert_allclose(depth[0].ravel(), 2.0 / dirs_world[:, 2], rtol=1e-6)


def test_sphere_silhouette_and_depth_are_exact():
    centre, radius = np.array([0.3, -0.2, 5.0]), 1.0
    scene = hand_scene(
        S.Primitive("sphere", np.zeros(3), np.eye(3), np.full(3, 100.0), (0,), inside=True),
        S.Primitive("sphere", centre, np.eye(3), np.full(3, radius), (1,)),
    )
    k = S.intrinsics_from_fov(W, H, 60.0)
    _, depth = S.render_views(scene, np.eye(4), k, W, H)
    d = pixel_centres(H, W) @ np.linalg.inv(k).T  # camera rays with z = 1
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    angle = np.arccos(unit @ centre / np.linalg.norm(centre))
    cone = math.asin(radius / np.linalg.norm(centre))
    points = d * depth.reshape(-1, 1).astype(np.float64)  # z-depth times a z = 1 ray
    on_sphere = np.abs(np.linalg.norm(points - centre, axis=1) - radius) < 1e-5
    on_backdrop = np.abs(np.linalg.norm(points, axis=1) - 100.0) < 1e-3
    assert (on_sphere | on_backdrop).all()
    clear = np.abs(angle - cone) > 1e-3
    np.testing.assert_array_equal(on_sphere[clear], (angle < cone)[clear])
    assert on_sphere.sum() > 100

    # without the backdrop the other rays hit nothing: depth 0 (invalid) and black
    images, alone = S.render_views(hand_scene(scene.primitives[1]), np.eye(4), k, W, H)
    np.testing.assert_array_equal(alone.ravel()[on_sphere], depth.ravel()[on_sphere])
    assert (alone.ravel()[~on_sphere] == 0).all() and (images[0].reshape(-1, 3)[~on_sphere] == 0).all()


# ------------------------------------------------------------------------------------------
# multi-view consistency: poses, depth and texture agree between views
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind,scene", [("orbit", "room"), ("forward", "ground"), ("shake", "room"), ("pan", "ground")])
def test_views_are_mutually_consistent(kind, scene, orbit_room):
    seq = orbit_room if (kind, scene) == ("orbit", "room") else S.render_sequence(
        kind, scene, n_frames=4, width=W, height=H, seed=3)
    for i, j in ((0, 1), (0, 3)):
        visible, colour, rel_z = warp_check(seq.images, seq.depth, seq.world_from_cam, seq.intrinsics, i, j)
        assert visible > 0.5
        assert colour < 3.0, f"{kind}/{scene} {i}->{j}: colours disagree by {colour:.2f} / 255"
        assert np.median(rel_z) < 1e-4 and (rel_z < 1e-3).mean() > 0.9

    # the same check is sensitive: a 1 degree error in the pose of frame 3 breaks it
    wrong = seq.world_from_cam.copy()
    a = math.radians(1.0)
    wrong[3, :3, :3] = wrong[3, :3, :3] @ np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                                                    [-math.sin(a), 0, math.cos(a)]])
    _, good_colour, _ = warp_check(seq.images, seq.depth, seq.world_from_cam, seq.intrinsics, 0, 3)
    _, bad_colour, bad_z = warp_check(seq.images, seq.depth, wrong, seq.intrinsics, 0, 3)
    assert bad_colour > 1.7 * good_colour and np.median(bad_z) > 3e-4


# ------------------------------------------------------------------------------------------
# trajectories
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scene", S.SCENE_KINDS)
def test_trajectories_are_valid_and_stay_in_free_space(scene):
    for seed in (0, 1, 2):
        description = S.make_scene(scene, seed)
        for kind in S.TRAJECTORY_KINDS:
            poses = S.make_trajectory(description, kind, n_frames=150, seed=seed, motion_scale=1.5)
            r = poses[:, :3, :3]
            np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
            np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
            assert S.scene_clearance(description, poses[:, :3, 3]).min() > 0.5, (scene, seed, kind)
            y = poses[:, 1, 3]
            assert (y > description.y_range[0]).all() and (y < description.y_range[1]).all()


def test_scene_clearance_on_a_hand_made_scene():
    scene = hand_scene(
        S.Primitive("box", np.zeros(3), np.eye(3), np.full(3, 2.0), (0,), inside=True),
        S.Primitive("sphere", np.array([1.0, 0, 0]), np.eye(3), np.full(3, 0.5), (0,)),
    )
    got = S.scene_clearance(scene, np.array([[-1.0, 0, 0], [1.0, 0, 0], [0, 0, 1.9], [0, 0, 3.0]]))
    np.testing.assert_allclose(got, [1.0, -0.5, 0.1, -1.0])


def test_static_poses_are_identical():
    poses = S.make_trajectory(S.make_scene("ground", 4), "static", n_frames=20, seed=4)
    assert (poses == poses[0]).all()


def test_orbit_cameras_look_at_the_centre():
    scene = S.make_scene("room", 2)
    poses = S.make_trajectory(scene, "orbit", n_frames=80, seed=2)
    to_centre = scene.center - poses[:, :3, 3]
    axis = poses[:, :3, 2]
    along = np.einsum("fi,fi->f", to_centre, axis)
    off_axis = np.linalg.norm(to_centre - along[:, None] * axis, axis=1)
    assert (along > 1.0).all() and off_axis.max() < 0.05
    horizontal = np.linalg.norm(to_centre[:, [0, 2]], axis=1)
    np.testing.assert_allclose(horizontal, horizontal[0], rtol=1e-9)  # a circle around the centre
    assert rotation_angle(poses[0, :3, :3], poses[-1, :3, :3]) > math.radians(60)


def test_pan_is_rotation_dominated_and_mostly_yaw():
    poses = S.make_trajectory(S.make_scene("room", 5), "pan", n_frames=60, seed=5)
    angles = np.array([rotation_angle(poses[f, :3, :3], poses[f + 1, :3, :3]) for f in range(59)])
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert angles.min() > math.radians(0.8) and steps.max() < 0.01
    assert angles.mean() > 5 * steps.mean()  # radians vs metres: flow of a point 1 m away
    relative = poses[1:, :3, :3] @ poses[:-1, :3, :3].transpose(0, 2, 1)  # world-frame increments
    axes = np.stack([relative[:, 2, 1] - relative[:, 1, 2], relative[:, 0, 2] - relative[:, 2, 0],
                     relative[:, 1, 0] - relative[:, 0, 1]], 1)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    assert np.abs(axes[:, 1]).min() > 0.9  # about the vertical (world y)


def test_forward_moves_along_the_optical_axis():
    poses = S.make_trajectory(S.make_scene("ground", 6), "forward", n_frames=60, seed=6)
    steps = np.diff(poses[:, :3, 3], axis=0)
    steps /= np.linalg.norm(steps, axis=1, keepdims=True)
    assert np.einsum("fi,fi->f", steps, poses[:-1, :3, 2]).min() > 0.9


def test_curve_walks_straight_then_turns_either_way_looking_ahead():
    """A curving drive's stand-in: about the first CURVE_LEAD of the clip straight, then 120–180°
    of yaw about the vertical, left or right by the seed, always moving along the optical axis."""
    senses = set()
    for seed in range(4):
        poses = S.make_trajectory(S.make_scene("room", seed), "curve", n_frames=60, seed=seed)
        forward = poses[:, :3, 2]
        yaw = np.degrees(np.unwrap(np.arctan2(forward[:, 0], forward[:, 2])))
        lead = int(CURVE_LEAD * 59)
        assert abs(yaw[lead - 3] - yaw[0]) < 10, seed  # (the loop's straight sides sway a little)
        assert 120 < abs(yaw[-1] - yaw[0]) < 180, seed
        senses.add(np.sign(yaw[-1] - yaw[0]))
        steps = np.diff(poses[:, :3, 3], axis=0)
        steps /= np.linalg.norm(steps, axis=1, keepdims=True)
        assert np.einsum("fi,fi->f", steps, poses[:-1, :3, 2]).min() > 0.85, seed
    assert senses == {-1.0, 1.0}


def test_handheld_turns_like_real_hand_held_video():
    """The stand-in for hand-held video that defeats flow: a median of 3–5° of rotation a frame,
    peaks of 10–17°, over 1 000° in 370 frames, on a slow walk (1–2 cm a frame)."""
    for seed in (0, 1):
        poses = S.make_trajectory(S.make_scene("room", seed), "handheld", n_frames=370, seed=seed)
        angles = np.degrees([rotation_angle(poses[f, :3, :3], poses[f + 1, :3, :3]) for f in range(369)])
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        assert 3.0 < np.median(angles) < 5.0 and 10.0 < angles.max() < 17.0 and angles.sum() > 1000, seed
        assert 0.01 < np.median(steps) < 0.03


def test_rotational_blur_smears_along_the_turn_and_leaves_a_still_camera_sharp():
    """With a shutter, a turning camera's frame is its sharp view averaged along the turn: the
    blurred frame loses detail across the turn's direction (a yaw: along rows) far more than
    along it, and a camera that does not turn stays exactly sharp."""
    scene = S.make_scene("room", 3)
    sharp = S.render_sequence("pan", "room", n_frames=3, width=96, height=64, seed=3, motion_scale=3.0)
    blurred = S.render_sequence("pan", "room", n_frames=3, width=96, height=64, seed=3, motion_scale=3.0,
                                shutter=0.8)
    np.testing.assert_array_equal(blurred.world_from_cam, sharp.world_from_cam)
    np.testing.assert_array_equal(blurred.depth, sharp.depth)
    image, original = blurred.images[1].astype(float), sharp.images[1].astype(float)
    across = lambda im: np.abs(np.diff(im, axis=1)).mean()  # between neighbouring columns
    along = lambda im: np.abs(np.diff(im, axis=0)).mean()
    assert across(image) < 0.5 * across(original) and along(image) > 0.7 * along(original)  # measured: 0.40, 0.77
    still = S.make_trajectory(scene, "static", n_frames=3, seed=3)
    images, _ = S.render_views(scene, still, sharp.intrinsics, 96, 64)
    np.testing.assert_array_equal(S.rotational_blur(images, still, sharp.intrinsics, 0.8), images)


@pytest.mark.parametrize("scene", S.SCENE_KINDS)
def test_induced_pixel_motion_is_video_like_and_scales(scene):
    width, height = 64, 48
    k = S.intrinsics_from_fov(width, height, 60.0)
    description = S.make_scene(scene, 8)
    for kind in set(S.TRAJECTORY_KINDS) - {"handheld"}:  # (hand-held turns fast on purpose: below)
        flows = {}
        for scale in (1.0, 2.0):
            poses = S.make_trajectory(description, kind, n_frames=40, seed=8, motion_scale=scale)
            _, depth = S.render_views(description, poses[[0, 10]], k, width, height)
            per_frame = [mean_flow_px(depth[0], poses[0], poses[1], k), mean_flow_px(depth[1], poses[10], poses[11], k)]
            flows[scale] = np.mean(per_frame) * 256 / width  # in pixels at 256 px width
        if kind == "static":
            assert flows[1.0] < 1e-9 and flows[2.0] < 1e-9  # round-off only
            continue
        assert 1.0 < flows[1.0] < 15.0, (kind, flows)
        if kind != "shake":  # the shake's slow drift does not scale, its jitter does
            assert 1.7 < flows[2.0] / flows[1.0] < 2.3, (kind, flows)
        else:
            assert flows[2.0] > 1.3 * flows[1.0]


# ------------------------------------------------------------------------------------------
# texture
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scene", S.SCENE_KINDS)
def test_texture_is_rich_and_colourful_everywhere(scene):
    width, height = 128, 96
    k = S.intrinsics_from_fov(width, height, 60.0)
    for seed, kind in ((0, "forward"), (1, "orbit"), (2, "pan")):
        description = S.make_scene(scene, seed)
        images, _ = S.render_views(description, S.make_trajectory(description, kind, n_frames=1, seed=seed),
                                   k, width, height)
        gray = cv2.cvtColor(images[0], cv2.COLOR_RGB2GRAY).astype(np.float64)
        patches = gray.reshape(height // 8, 8, width // 8, 8).transpose(0, 2, 1, 3).reshape(-1, 64)
        assert (patches.std(axis=1) > 3.0).mean() > 0.85, (scene, seed)
        gy, gx = np.gradient(gray)
        assert np.hypot(gx, gy).mean() > 3.0
        rgb = images[0].astype(np.float64)
        assert rgb.std(axis=-1).mean() > 10.0  # not grey
        assert (rgb.reshape(-1, 3).std(axis=0) > 10).all()  # every channel varies


# ------------------------------------------------------------------------------------------
# files
# ------------------------------------------------------------------------------------------


def test_write_sequence_round_trip(tmp_path):
    seq = S.render_sequence("pan", "room", n_frames=5, width=64, height=48, seed=9, fps=12.0)
    out = S.write_sequence(seq, tmp_path / "seq")
    assert out == tmp_path / "seq"
    for name in ("gt_poses.txt", "intrinsics.txt", "frame_map.txt", "SOURCE.md", "video.mp4"):
        assert (out / name).is_file(), name
    for i in range(5):
        png = cv2.imread(str(out / "frames" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(cv2.cvtColor(png, cv2.COLOR_BGR2RGB), seq.images[i])
        np.testing.assert_array_equal(np.load(out / "depth" / f"{i:06d}.npy"), seq.depth[i])

    rows = np.loadtxt(out / "gt_poses.txt")
    np.testing.assert_array_equal(rows[:, 0], np.arange(5))
    for row, pose in zip(rows, seq.world_from_cam):
        np.testing.assert_allclose(row[1:4], pose[:3, 3], atol=1e-6)
        assert np.linalg.norm(row[4:]) == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(rotation_from_quat_xyzw(*row[4:]), pose[:3, :3], atol=1e-6)

    fx, fy, cx, cy, width, height = open(out / "intrinsics.txt").read().split()
    np.testing.assert_allclose([float(fx), float(fy), float(cx), float(cy)],
                               seq.intrinsics[[0, 1, 0, 1], [0, 1, 2, 2]], atol=1e-5)
    assert (int(width), int(height)) == (64, 48)
    frame_map = [line.split() for line in open(out / "frame_map.txt") if not line.startswith("#")]
    assert frame_map[3] == ["3", "000003.png", f"{3 / 12.0:.6f}"]

    cap = cv2.VideoCapture(str(out / "video.mp4"))
    decoded = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        decoded.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    cap.release()
    assert len(decoded) == 5 and decoded[0].shape == (48, 64, 3)
    for i, frame in enumerate(decoded):  # lossy, but frame k is frames/k, in RGB order
        errors = [np.abs(frame.astype(int) - image).mean() for image in seq.images]
        assert int(np.argmin(errors)) == i and errors[i] < 12
        assert errors[i] < np.abs(frame[..., ::-1].astype(int) - seq.images[i]).mean()


def test_write_sequence_quaternions_for_every_branch_and_no_silent_overwrite(tmp_path):
    rng = np.random.default_rng(0)
    rotations = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for _ in range(6):
        q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        rotations.append(q * np.sign(np.linalg.det(q)))
    poses = np.tile(np.eye(4), (len(rotations), 1, 1))
    poses[:, :3, :3] = rotations
    poses[:, :3, 3] = rng.standard_normal((len(rotations), 3))
    n = len(rotations)
    seq = S.SyntheticSequence(np.zeros((n, 8, 8, 3), np.uint8), np.ones((n, 8, 8), np.float32), poses,
                              S.intrinsics_from_fov(8, 8, 60.0), "static", "room", 0, 10.0)
    out = S.write_sequence(seq, tmp_path / "q", video=False)
    assert not (out / "video.mp4").exists()
    for row, pose in zip(np.loadtxt(out / "gt_poses.txt"), poses):
        assert row[7] >= 0
        np.testing.assert_allclose(rotation_from_quat_xyzw(*row[4:]), pose[:3, :3], atol=1e-6)

    with pytest.raises(ExportError):
        S.write_sequence(seq, out, video=False)
    odd = dataclasses.replace(seq, images=seq.images[:, :7], depth=seq.depth[:, :7])
    with pytest.raises(ExportError):
        S.write_sequence(odd, tmp_path / "odd")
    assert not (tmp_path / "odd").exists()
    short = dataclasses.replace(seq, images=seq.images[:2], depth=seq.depth[:2], world_from_cam=poses[:2])
    S.write_sequence(short, out, video=False, overwrite=True)
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["000000.png", "000001.png"]
    assert len(np.loadtxt(out / "gt_poses.txt")) == 2


def test_a_rolling_shutter_reads_the_rows_below_the_middle_later_along_the_turn():
    """Pins the rolling shutter's convention: the middle row is read at the frame's pose, the last
    row `readout / 2` of a frame interval later, turned that far toward the next frame's rotation
    (a camera yawing toward +x sees there what the sharp frame shows f·tan(angle) to the right),
    the first row as far back toward the previous one; a camera that does not turn is unchanged."""
    k = S.intrinsics_from_fov(64, 48, 60.0)
    yaw = np.radians(4.0)
    poses = np.stack([np.eye(4)] * 3)
    for f in range(3):
        c, s = np.cos(yaw * f), np.sin(yaw * f)
        poses[f, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]  # turning toward +x, 4° a frame
    maps = S.rolling_shutter_maps(poses, k, (64, 48), readout=0.5)
    centre_x = k[0, 2]
    column = int(round(centre_x))
    shift = k[0, 0] * np.tan(yaw * 0.25)  # a quarter frame of turn at either end
    assert abs(maps[1, 47, column, 0] - (column + shift)) < 0.05  # the last row: later, turned toward +x
    assert abs(maps[1, 0, column, 0] - (column - shift)) < 0.05  # the first row: earlier, turned back
    middle = maps[1, 23:25, :, 0] - np.arange(64)
    assert np.abs(middle).max() < shift / 20  # the middle rows: (nearly) the frame's own pixels
    assert np.all(np.diff(maps[1, :, column, 0]) > 0)  # row by row further along the turn
    still = np.stack([np.eye(4)] * 3)
    image = (np.arange(48 * 64 * 3) % 251).reshape(1, 48, 64, 3).repeat(3, axis=0).astype(np.uint8)
    np.testing.assert_array_equal(S.rolling_shutter(image, still, k, 0.5), image)
