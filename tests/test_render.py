"""Novel views: camera paths, both renderers, the written videos, bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from flowcam_cli import render, video
from flowcam_cli.cli import app
from flowcam_cli.commands.render import RenderCommand, run_render, scene_cameras
from flowcam_cli.errors import ConfigError, InputError
from flowcam_cli.summary import read_result

runner = CliRunner()


def cameras_around(n=8, radius=3.0, height=-0.5):
    """Cameras on a quarter circle looking at the origin (y down = world up is -y)."""
    up = np.array([0.0, -1.0, 0.0])
    out = []
    for t in np.linspace(0, math.pi / 2, n):
        eye = np.array([radius * math.sin(t), height, -radius * math.cos(t)])
        out.append(render.look_at(eye, np.zeros(3), up))
    return np.stack(out)


def assert_valid_rotations(path):
    rotations = path[:, :3, :3]
    assert np.allclose(rotations @ rotations.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(rotations), 1.0, atol=1e-9)


def test_look_at_convention():
    camera = render.look_at(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.array([0.0, -1.0, 0.0]))
    assert np.allclose(camera[:3, :3], np.eye(3))  # looking down +z with y down: the identity


def test_orbit_looks_at_the_centre_and_keeps_the_radius():
    cams = cameras_around()
    assert np.allclose(render.focus_point(cams), 0.0, atol=1e-6)
    path = render.orbit_path(cams, 24, degrees=360)
    assert_valid_rotations(path)
    for camera in path:
        to_centre = -camera[:3, 3] / np.linalg.norm(camera[:3, 3])
        assert np.dot(camera[:3, 2], to_centre) > 1 - 1e-9  # optical axis through the centre
    radii = np.linalg.norm(path[:, :3, 3], axis=1)
    assert np.allclose(radii, np.linalg.norm(cams[:, :3, 3], axis=1).mean())
    half = render.orbit_path(cams, 10, degrees=90, radius_scale=2.0)
    assert np.allclose(np.linalg.norm(half[:, :3, 3], axis=1), 2 * radii[0])


def test_interp_passes_through_the_cameras_and_spiral_is_valid():
    cams = cameras_around(5)
    path = render.interp_path(cams, 9)  # times 0, 0.5, 1, … 4
    assert np.allclose(path[::2], cams, atol=1e-9)
    assert_valid_rotations(path)
    spiral = render.spiral_path(cams, 30)
    assert_valid_rotations(spiral)
    assert len(spiral) == 30


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * math.log10(255**2 / max(mse, 1e-12))


@pytest.mark.parametrize("renderer", ["ibr", "points", "nerf"])
def test_input_renders_reproduce_the_keyframes_better_than_a_constant_image(small_result, tmp_path, renderer):
    scene = small_result
    record = run_render(scene, RenderCommand(trajectory="input", renderer=renderer,
                                               resolution=64, out=tmp_path / renderer))
    indices = read_result(scene).indices
    assert record["frames"] == len(indices)
    gains = []
    for i, index in enumerate(indices):
        truth = video.read_image(scene / "images" / f"frame_{index:06d}.png")
        truth = video.resize(truth, tuple(record["size"]))
        rendered = video.read_image(tmp_path / renderer / "frames" / f"{i:06d}.png")
        constant = np.broadcast_to(truth.reshape(-1, 3).mean(0), truth.shape)
        gains.append(psnr(rendered, truth) - psnr(constant, truth))
    assert np.mean(gains) > 0.5, gains


def test_videos_decode_with_the_stated_frame_count(small_result, tmp_path):
    scene = small_result
    record = run_render(scene, RenderCommand(trajectory="orbit", frames=7, renderer="points",
                                               resolution=64, out=tmp_path / "orbit"))
    for name in ("render.mp4", "depth.mp4"):
        capture = cv2.VideoCapture(str(tmp_path / "orbit" / name))
        count = 0
        while capture.read()[0]:
            count += 1
        assert count == record["frames"] == 7
    assert len(list((tmp_path / "orbit" / "depth").glob("*.npy"))) == 7


def test_render_cli_and_errors(small_result, tmp_path):
    scene = small_result
    result = runner.invoke(app, ["render", str(scene), "--trajectory", "sideways", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and "unknown trajectory" in result.output
    empty = tmp_path / "empty.tum"
    empty.write_text("# nothing\n")
    with pytest.raises((ConfigError, InputError)):
        run_render(scene, RenderCommand(trajectory=str(empty), out=tmp_path / "e"))
    (tmp_path / "bare").mkdir()
    result = runner.invoke(app, ["render", str(tmp_path / "bare")])
    assert result.exit_code == 1 and "not written by 'flowcam poses'" in result.output
    result = runner.invoke(app, ["render", str(scene), "--renderer", "points", "--frames", "3", "--resolution", "48",
                                 "--out", str(tmp_path / "cli")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "cli" / "render.json").is_file()


@pytest.mark.parametrize("radius", [1, 3])
def test_point_splatting_keeps_the_nearest_point(radius):
    intrinsics = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    near = np.array([[0.0, 0.0, 2.0]])
    far = np.array([[0.0, 0.0, 5.0]])
    for points in (np.concatenate([near, far]), np.concatenate([far, near])):  # either order
        colors = np.array([[255, 0, 0], [0, 0, 255]], np.uint8) if points[0, 2] == 2 else \
            np.array([[0, 0, 255], [255, 0, 0]], np.uint8)
        image, depth = render.splat_points(points, colors, np.eye(4), intrinsics, (64, 48), radius=radius)
        assert depth[24, 32] == pytest.approx(2.0) and tuple(image[24, 32]) == (255, 0, 0)
    assert (depth > 0).sum() == (2 * radius - 1) ** 2  # the splat's footprint, nothing else


def test_the_default_orbit_of_an_arc_capture_stays_on_the_arc(small_result, tmp_path):
    from flowcam_cli import render

    world, piece, _ = scene_cameras(small_result, read_result(small_result))
    world = world[piece]
    arc = render.camera_arc_deg(world)
    assert 20 < arc < 300  # the synthetic orbit covers part of a circle
    record = run_render(small_result, RenderCommand(renderer="points", frames=4, resolution=48,
                                                              out=tmp_path / "r"))
    assert record["degrees"] == pytest.approx(max(arc, 30.0))
    assert any("cover" in w for w in record["warnings"])
    record = run_render(small_result, RenderCommand(renderer="points", frames=4, resolution=48,
                                                              degrees=360, out=tmp_path / "r360"))
    assert any("beyond" in w for w in record["warnings"])


def test_the_orbit_follows_the_cameras_in_the_order_they_were_filmed():
    cams = cameras_around(8, height=0.0)  # level with their focus point: the mean up is the world's
    for ordered in (cams, cams[::-1]):
        start, span = render.filmed_arc(ordered)
        assert abs(span) == pytest.approx(90.0, abs=1e-6)
        path = render.orbit_path(ordered, 9, degrees=90)
        assert np.allclose(path[0][:3, 3], ordered[0][:3, 3], atol=1e-6)  # from the first camera …
        assert np.allclose(path[-1][:3, 3], ordered[-1][:3, 3], atol=1e-6)  # … to the last
    wider = render.orbit_path(cams, 9, degrees=120)  # centred on the filmed arc: 15 degrees beyond each end
    middle = cams[:, :3, 3].mean(0)
    assert np.dot(wider[4][:3, 3], middle) / (np.linalg.norm(wider[4][:3, 3]) * np.linalg.norm(middle)) \
        == pytest.approx(1.0, abs=1e-6)


def test_blend_paths_goes_from_one_path_to_the_other():
    a, b = cameras_around(4), render.orbit_path(cameras_around(4), 4, degrees=45, radius_scale=2.0)
    assert np.allclose(render.blend_paths(a, b, 0.0), a, atol=1e-9)
    assert np.allclose(render.blend_paths(a, b, 1.0), b, atol=1e-9)
    half = render.blend_paths(a, b, 0.5)
    assert_valid_rotations(half)
    assert np.allclose(half[:, :3, 3], (a[:, :3, 3] + b[:, :3, 3]) / 2)


def test_size_is_a_long_side_or_width_by_height_with_square_pixels():
    from flowcam_cli.commands.render import render_intrinsics, scaled_size

    assert scaled_size((640, 480), "320") == (320, 240)
    assert scaled_size((640, 480), "1280") == (1280, 960)  # enlarging too
    assert scaled_size((640, 480), "300x300") == (300, 300)
    for bad in ("big", "0", "10x", "4x4"):
        with pytest.raises(ConfigError):
            scaled_size((640, 480), bad)
    k = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    square = render_intrinsics(k, (640, 480), (320, 320))
    assert square[0, 0] == square[1, 1] == 250.0  # the width's scale in both axes
    assert square[0, 2] == 160.0 and square[1, 2] == 160.0  # the centre stays the centre


def test_the_default_orbit_keeps_to_what_was_filmed_and_a_wider_one_is_marked(small_result, tmp_path):
    from flowcam_cli.commands.render import UNSEEN_LIMIT

    record = run_render(small_result, RenderCommand(frames=6, out=tmp_path / "fit"))
    assert record["renderer"] == "ibr" and len(record["unseen_share"]) == 6
    if record["path_kept"] < 1.0:
        assert any("unfilmed" in w for w in record["warnings"])
    wide = run_render(small_result, RenderCommand(frames=6, degrees=360, out=tmp_path / "wide"))
    assert wide["path_kept"] == 1.0  # asked for: rendered as asked
    marked = [i for i, share in enumerate(wide["unseen_share"]) if share > UNSEEN_LIMIT]
    assert marked, wide["unseen_share"]
    capture = cv2.VideoCapture(str(tmp_path / "wide" / "render.mp4"))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == 6
    for i in range(6):
        png = cv2.imread(str(tmp_path / "wide" / "frames" / f"{i:06d}.png")).astype(float)
        corner = (slice(-6, None), slice(0, 20))
        darker = png[corner].mean() - frames[i][corner].astype(float).mean()
        assert (darker > 20) == (i in marked), (i, darker)


def test_size_and_renderer_options_on_the_command_line(small_result, tmp_path):
    result = runner.invoke(app, ["render", str(small_result), "--frames", "2", "--size", "40x30",
                                 "--out", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    assert video.read_image(tmp_path / "s" / "frames" / "000000.png").shape == (30, 40, 3)
    result = runner.invoke(app, ["render", str(small_result), "--size", "huge", "--out", str(tmp_path / "t")])
    assert result.exit_code == 2 and "--size" in result.output
    assert not (tmp_path / "t").exists()  # refused before anything is written
    result = runner.invoke(app, ["render", str(small_result), "--renderer", "gaussians", "--out", str(tmp_path / "u")])
    assert result.exit_code == 2 and "ibr" in result.output
