"""The files other tools read, read the way they read them: the COLMAP model, transforms.json, the
trajectories, the images with their names and EXIF."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pycolmap
import pytest

from flowcam_cli import colmap, export, video
from flowcam_cli.evaluation import read_trajectory

from conftest import QUICK, load_model, poses, sliding_frames


def test_tum_times_are_seconds_and_frame_numbers_have_their_own_file(small_result):
    summary = json.loads((small_result / "summary.json").read_text())
    rows = [line.split() for line in (small_result / "trajectory.tum").read_text().splitlines() if not line.startswith("#")]
    times = [float(r[0]) for r in rows]
    assert times == pytest.approx([i / 15.0 for i in summary["keyframes"]["indices"]], abs=1e-3)  # at 15 fps
    frames = [line.split()[0] for line in (small_result / "trajectory_frames.tum").read_text().splitlines()
              if not line.startswith("#")]
    assert frames == [str(i) for i in summary["keyframes"]["indices"]]


def test_point_errors_are_in_written_pixels(small_clip, tmp_path):
    out = tmp_path / "small"
    poses(small_clip, out, **QUICK)  # works at 64x48, writes 128x96
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    stored, measured = [], []
    for point in rec.points3D.values():
        errors = []
        for element in point.track.elements:
            image = rec.images[element.image_id]
            projected = rec.cameras[image.camera_id].img_from_cam(image.cam_from_world() * point.xyz)
            errors.append(np.linalg.norm(projected - image.points2D[element.point2D_idx].xy))
        stored.append(point.error)
        measured.append(np.mean(errors))
    assert np.allclose(stored, measured, rtol=1e-3, atol=1e-6)


def test_instant_ngp_box_holds_the_scene(small_result):
    transforms = json.loads((small_result / "transforms.json").read_text())
    rec = pycolmap.Reconstruction(str(small_result / "sparse" / "0"))
    points = np.array([p.xyz for p in rec.points3D.values()])
    ngp = points * transforms["scale"] + np.array(transforms["offset"])  # instant-ngp's mapping
    half = transforms["aabb_scale"] / 2
    inside = (np.abs(ngp - 0.5) <= half).all(1)
    assert inside.mean() >= 0.95
    assert transforms["aabb_scale"] in (1, 2, 4, 8, 16, 32, 64, 128)
    depth = transforms["frames"][0]["depth_file_path"]
    assert depth.endswith(".png") and (small_result / depth).is_file()


def _jpeg_with_exif(image: np.ndarray, orientation: int) -> bytes:
    """A JPEG with an APP1 Exif segment: Orientation and a camera Make."""
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    make = b"FlowcamTestCam\x00"
    entries = 2
    ifd_size = 2 + 12 * entries + 4
    make_offset = 8 + ifd_size
    tiff = b"II*\x00" + (8).to_bytes(4, "little") + entries.to_bytes(2, "little")
    tiff += (0x010F).to_bytes(2, "little") + (2).to_bytes(2, "little") + len(make).to_bytes(4, "little") \
        + make_offset.to_bytes(4, "little")
    tiff += (0x0112).to_bytes(2, "little") + (3).to_bytes(2, "little") + (1).to_bytes(4, "little") \
        + orientation.to_bytes(2, "little") + b"\x00\x00"
    tiff += (0).to_bytes(4, "little") + make
    body = b"Exif\x00\x00" + tiff
    segment = b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body
    data = jpeg.tobytes()
    return data[:2] + segment + data[2:]


def test_image_folders_keep_their_names_and_exif(tmp_path):
    frames = [f[:, :, ::-1] for f in sliding_frames(14, 3.0, width=160, height=120)]  # BGR for OpenCV
    folder = tmp_path / "photos"
    folder.mkdir()
    for i, frame in enumerate(frames):
        (folder / f"IMG_{1000 + 7 * i}.JPG").write_bytes(_jpeg_with_exif(frame, 1))
    out = tmp_path / "out"
    summary = poses(folder, out, stride=2, refine="none", resolution=80, focal=100.0)
    names = summary["images"]
    assert names[0] == "IMG_1000.JPG" and all(n.startswith("IMG_") for n in names)
    for name in names:
        assert (out / "images" / name).read_bytes() == (folder / name).read_bytes()  # copied: EXIF and all
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert sorted(im.name for im in rec.images.values()) == sorted(names)
    numbers = sorted(int(n[len("IMG_"):-len(".JPG")]) for n in names)  # as the referee numbers them: by name
    assert sorted(read_trajectory(out)) == numbers and numbers[:2] == [1000, 1014]


def test_a_rotated_jpeg_is_written_upright_with_its_exif(tmp_path):
    frame = sliding_frames(1, 0.0, width=96, height=72)[0][:, :, ::-1]
    source = tmp_path / "r.jpg"
    source.write_bytes(_jpeg_with_exif(frame, 6))  # "rotate 90° clockwise to view"
    upright = video.read_image(source)
    assert upright.shape == (96, 72, 3)
    dest = tmp_path / "out.jpg"
    assert video.write_keyframe_image(dest, upright, source) == "encoded with EXIF"
    segment = video.jpeg_exif_segment(dest.read_bytes())
    assert segment is not None and b"FlowcamTestCam" in segment
    assert video.read_image(dest).shape == (96, 72, 3)  # orientation now 1: read as written


def test_the_written_points_are_seen_under_a_real_triangulation_angle(orbit_result):
    out, summary = orbit_result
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


def test_no_point_is_written_twice(orbit_result):
    """Two points at one position with the same keypoints would count their observations twice
    in a consumer's bundle adjustment."""
    rec = load_model(orbit_result[0])
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    seen = {(e.image_id, tuple(np.round(rec.images[e.image_id].points2D[e.point2D_idx].xy, 6)))
            for p in rec.points3D.values() for e in p.track.elements}
    assert len(np.unique(xyz, axis=0)) == len(xyz) > 0
    assert len(seen) == sum(p.track.length() for p in rec.points3D.values())  # no keypoint seen twice


def test_transforms_json_is_the_inverse_and_axis_flip_of_images_bin(orbit_result):
    out, _ = orbit_result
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


def test_tum_file_matches_the_model(orbit_result):
    out, _ = orbit_result
    from flowcam_cli.evaluation import read_tum

    tum = read_tum(out / "trajectory_frames.tum")
    colmap_poses = read_trajectory(out / "sparse" / "0")
    assert tum.keys() == colmap_poses.keys()
    for key in tum:
        assert np.allclose(tum[key], colmap_poses[key], atol=1e-6)


def test_dense_depth_is_a_colmap_workspace_that_fuses(orbit_result, orbit_sequence):
    """--dense-depth: COLMAP's own reader takes the depth and normal maps, and its stereo fusion
    puts points on the synthetic surfaces (checked against the exact depth of a view)."""
    out, summary = orbit_result
    seq, _ = orbit_sequence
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


def test_depth_png_reads_as_the_npy_with_nerfstudios_rule(orbit_result):
    out, summary = orbit_result
    transforms = json.loads((out / "transforms.json").read_text())
    for frame in transforms["frames"][:3]:
        png = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        npy = np.load(out / frame["depth_file_path"].replace(".png", ".npy"))
        assert png.dtype == np.uint16 and png.shape[::-1] == _size(out / frame["file_path"])
        # depth_unit_scale_factor 1e-3; the .npy at the maps' size, the PNG enlarged to the image's
        assert np.allclose(png * 1e-3, video.resize_nearest(npy, png.shape[::-1]), atol=0.5e-3 + 1e-6)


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
                           model_working=model, size_out=(160, 120), world_from_cam=world, pieces=pieces)
        for n, frames in enumerate(expected):
            rec = pycolmap.Reconstruction(str(out / "sparse" / str(n)))
            assert sorted(image.name for image in rec.images.values()) == [names[i] for i in frames]
        assert not (out / "sparse" / str(len(expected))).exists()
        transforms = json.loads((out / "transforms.json").read_text())
        assert [f["file_path"] for f in transforms["frames"]] == [f"images/{names[i]}" for i in expected[0]]
        assert sorted(read_trajectory(out)) == expected[0]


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


# -- each consumer's loader at its defaults, as its (public) source reads the folder ----------


def _size(path):
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return image.shape[1], image.shape[0]


def test_nerfstudio_colmap_parser_finds_the_model_and_the_downscaled_images(small_result, tmp_path):
    """ColmapDataParser reads DATA/colmap/sparse/0 and DATA/images/NAME, and with a downscale
    factor f DATA/images_f/NAME at floor(w / f) x floor(h / f); the model link survives a move."""
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(small_result, moved, symlinks=True)
    model = moved / "colmap" / "sparse" / "0"
    assert model.is_symlink() and model.resolve() == (moved / "sparse" / "0").resolve()  # relative: moves along
    rec = pycolmap.Reconstruction(str(model))
    camera = rec.cameras[1]
    layout = json.loads((moved / "summary.json").read_text())["consumer_layout"]
    assert layout["nerfstudio_colmap_path"] == "colmap/sparse/0 (link to sparse/0)"
    assert sorted(layout["downscaled_images"]) == ["images_2", "images_4", "images_8"]
    for image in rec.images.values():
        assert _size(moved / "images" / image.name) == (camera.width, camera.height)
        for factor in (2, 4, 8):
            assert _size(moved / f"images_{factor}" / image.name) == (camera.width // factor, camera.height // factor)


def test_the_model_is_copied_where_no_link_can_be_made(tmp_path, monkeypatch):
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    (tmp_path / "sparse" / "0" / "cameras.bin").write_bytes(b"model")

    def no_links(*args, **kwargs):
        raise OSError("symbolic links are not supported")

    monkeypatch.setattr(os, "symlink", no_links)
    assert export.link_nerfstudio_model(tmp_path) == "copy"
    assert (tmp_path / "colmap" / "sparse" / "0" / "cameras.bin").read_bytes() == b"model"


def test_gsplat_parser_pairs_every_image_with_its_downscaled_copy(small_result):
    """gsplat's Parser(factor=4) reads DATA/sparse/0, pairs the sorted files of images/ and
    images_4/ by position and scales the intrinsics by the file's size over the model's // 4."""
    rec = pycolmap.Reconstruction(str(small_result / "sparse" / "0"))
    camera = rec.cameras[1]
    originals = sorted(p.name for p in (small_result / "images").iterdir())
    smaller = sorted(p.name for p in (small_result / "images_4").iterdir())
    assert originals == smaller and {i.name for i in rec.images.values()} <= set(originals)
    width, height = _size(small_result / "images_4" / smaller[0])
    assert (width / (camera.width // 4), height / (camera.height // 4)) == (1.0, 1.0)


def test_instant_ngp_reads_depth_at_the_image_size_and_the_field_of_view(small_result):
    """instant-ngp refuses a depth image whose resolution is not its colour image's; loaders that
    read only camera_angle_x get the focal length from it."""
    transforms = json.loads((small_result / "transforms.json").read_text())
    assert abs(transforms["w"] / (2 * np.tan(transforms["camera_angle_x"] / 2)) - transforms["fl_x"]) < 1e-9
    assert abs(transforms["h"] / (2 * np.tan(transforms["camera_angle_y"] / 2)) - transforms["fl_y"]) < 1e-9
    for frame in transforms["frames"]:
        size = _size(small_result / frame["file_path"])
        png = cv2.imread(str(small_result / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        assert (png.shape[1], png.shape[0]) == size == (transforms["w"], transforms["h"])
        confidence = small_result / frame["depth_file_path"].replace(".png", ".confidence.png")
        assert _size(confidence) == size
        npy = np.load(small_result / frame["depth_file_path"].replace(".png", ".npy"))
        assert npy.shape[::-1] != size  # the maps are smaller here: the PNGs were enlarged
