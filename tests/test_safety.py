"""The edges a user meets, driven as a user would (subprocesses, real files, real signals): a
user's files survive, odd output folders work, signals stop cleanly, bad input is refused
before the heavy work, progress and messages say what is true, exports load in their tools."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from conftest import REPO, sliding_frames, write_video
from flowcam_cli import pipeline, video
from flowcam_cli.training import synthetic
from flowcam_cli.cli import app
from flowcam_cli.errors import ConfigError, ExportError, GeometryError, InputError
from flowcam_cli.workspace import FolderLock

runner = CliRunner()
EXAMPLE = REPO / "examples" / "orbit_room.mp4"
FAST = ("--resolution", "128", "--quiet")


def flowcam(*args, timeout=300, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flowcam_cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kwargs)


def start_flowcam(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "flowcam_cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for(path: Path, process: subprocess.Popen, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def files_of(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    seq = synthetic.render_sequence("orbit", "room", n_frames=24, width=128, height=96, seed=3, motion_scale=1.5)
    folder = tmp_path_factory.mktemp("clip")
    return write_video(folder / "clip.mp4", list(seq.images), fps=12.0)


@pytest.fixture(scope="module")
def done(clip, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("done") / "result"
    pipeline.run_poses(clip, out, pipeline.PosesOptions(resolution=128))
    return out


# -- data loss --------------------------------------------------------------------------------


def test_a_summary_json_does_not_make_a_folder_flowcams(clip, tmp_path):
    out = tmp_path / "userdir"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    (out / "thesis.tex").write_text("years of work")
    result = flowcam("poses", clip, "--out", out, "--overwrite", *FAST)
    assert result.returncode == 1 and "not written by flowcam" in result.stderr
    assert (out / "thesis.tex").read_text() == "years of work" and (out / "summary.json").read_text() == "{}"


def test_an_output_folder_holding_the_input_is_refused(clip, tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    video_path = folder / "myvideo.mp4"
    shutil.copy(clip, video_path)
    result = flowcam("poses", video_path, "--out", folder, "--overwrite", *FAST)
    assert result.returncode == 2 and "contains the input" in result.stderr
    assert video_path.read_bytes() == clip.read_bytes()
    images = tmp_path / "frames"
    for i, frame in enumerate(sliding_frames(6, 2.0)):
        images.mkdir(exist_ok=True)
        cv2.imwrite(str(images / f"{i:03d}.png"), frame)
    before = files_of(images)
    result = flowcam("poses", images, "--out", images, "--overwrite", *FAST)  # an image folder as its own output
    assert result.returncode == 2 and "is the input" in result.stderr
    assert files_of(images) == before


def test_overwrite_replaces_only_what_flowcam_wrote(done, clip, tmp_path):
    out = tmp_path / "result"
    shutil.copytree(done, out)
    (out / "notes.txt").write_text("mine")
    (out / "images" / "extra.png").write_bytes(b"not ours?")  # inside a flowcam folder: replaced with it
    summary = pipeline.run_poses(clip, out, pipeline.PosesOptions(resolution=128, overwrite=True, stride=4))
    assert (out / "notes.txt").read_text() == "mine"
    assert summary["keyframes"]["method"] == "stride"
    assert not (out / "images" / "extra.png").exists()
    marker = json.loads((out / ".flowcam.json").read_text())
    assert marker["status"] == "complete" and "notes.txt" not in marker["entries"]


# -- output folders people use ----------------------------------------------------------------


def test_the_output_folder_itself_is_never_replaced(done, clip, tmp_path, monkeypatch):
    """A mount point (docker -v $PWD/out:/out) cannot be renamed or removed: flowcam builds
    inside it and swaps its contents."""
    out = tmp_path / "mounted"
    shutil.copytree(done, out)
    inode = out.stat().st_ino
    real_rename, real_rmtree = os.rename, shutil.rmtree

    def rename(src, dst, *args, **kwargs):
        if Path(src) == out:
            raise OSError(16, "Device or resource busy")
        return real_rename(src, dst, *args, **kwargs)

    def rmtree(path, *args, **kwargs):
        assert Path(path) != out, "the output folder itself was removed"
        return real_rmtree(path, *args, **kwargs)

    monkeypatch.setattr(os, "rename", rename)
    monkeypatch.setattr(shutil, "rmtree", rmtree)
    pipeline.run_poses(clip, out, pipeline.PosesOptions(resolution=128, overwrite=True))
    assert out.stat().st_ino == inode and (out / "sparse" / "0" / "images.bin").is_file()


def test_a_symlinked_output_fills_its_target(clip, tmp_path):
    target = tmp_path / "storage" / "result"
    target.mkdir(parents=True)
    link = tmp_path / "out"
    link.symlink_to(target)
    result = flowcam("poses", clip, "--out", link, *FAST)
    assert result.returncode == 0, result.stderr
    assert link.is_symlink() and (target / "sparse" / "0" / "cameras.bin").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # nothing hidden beside it


def _make_read_only(folder: Path) -> callable:
    """Make `folder` unwritable for this user (root ignores modes: the immutable attribute then);
    returns the undo, or skips when neither works here."""
    os.chmod(folder, 0o555)
    if os.geteuid() != 0:
        return lambda: os.chmod(folder, 0o755)
    if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode != 0:
        os.chmod(folder, 0o755)
        pytest.skip("running as root without chattr: no way to make a folder read-only here")
    return lambda: (subprocess.run(["chattr", "-i", str(folder)]), os.chmod(folder, 0o755))


def test_a_read_only_output_fails_before_the_work_and_names_the_path(clip, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    undo = _make_read_only(locked)
    try:
        tick = time.monotonic()
        result = flowcam("poses", clip, "--out", locked, *FAST)
        assert result.returncode == 1, result.stderr
        assert "permission denied" in result.stderr and str(locked) in result.stderr
        assert "internal error" not in result.stderr and "decode" not in result.stderr
        assert time.monotonic() - tick < 60  # refused up front, not after the run
    finally:
        undo()


def test_a_second_run_on_the_same_output_is_refused_at_once(clip, tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    lock = FolderLock(out)
    lock.acquire(out)  # another run holds it
    try:
        result = runner.invoke(app, ["poses", str(clip), "--out", str(out), *FAST])
        assert result.exit_code == 1 and f"another flowcam run (pid {os.getpid()}) is writing to" in result.output
    finally:
        lock.release()


def test_output_folders_get_the_usual_permissions(done):
    mask = os.umask(0)
    os.umask(mask)
    assert done.stat().st_mode & 0o777 == 0o777 & ~mask


# -- signals and leftovers --------------------------------------------------------------------


def test_sigterm_stops_cleanly_without_a_native_dump(tmp_path):
    out = tmp_path / "out"
    process = start_flowcam("poses", EXAMPLE, "--out", out, "--quiet")
    wait_for(out / ".flowcam-partial" / "work" / "flow" / "stage.json", process)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 143, stderr
    assert "interrupted (SIGTERM)" in stderr
    assert "Aborted" not in stderr and "stack trace" not in stderr and "Traceback" not in stderr
    assert not out.exists()  # the run made it, the run removed it


def test_ctrl_c_during_inline_finetuning_leaves_nothing(clip, tmp_path, monkeypatch):
    from flowcam_cli import training

    original = training.clip_losses
    calls = {"n": 0}

    def interrupting(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return original(*args, **kwargs)

    monkeypatch.setattr("flowcam_cli.finetune.clip_losses", interrupting)
    out = tmp_path / "inline"
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_poses(clip, out, pipeline.PosesOptions(resolution=128, finetune_steps=20))
    assert not out.exists()
    assert not list(tmp_path.rglob("*checkpoint*")) and not list(tmp_path.glob(".flowcam*"))


def test_a_killed_run_is_found_and_cleaned_by_the_next(tmp_path):
    out = tmp_path / "out"
    process = start_flowcam("poses", EXAMPLE, "--out", out, "--quiet")
    wait_for(out / ".flowcam-partial" / "work" / "keyframes" / "stage.json", process)
    process.kill()
    process.wait()
    assert (out / ".flowcam-partial").is_dir()
    result = flowcam("poses", EXAMPLE, "--out", out, "--stride", "4", "--refine", "none", "--resolution", "160")
    assert result.returncode == 0, result.stderr
    assert "removed the partial results of an interrupted run" in result.stderr
    assert not (out / ".flowcam-partial").exists()


# -- inputs refused up front ------------------------------------------------------------------


def test_image_folders_of_mixed_sizes_are_refused(tmp_path):
    frames = sliding_frames(8, 2.0, width=96, height=72)
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i, frame in enumerate(frames):
        image = frame if i != 5 else np.ascontiguousarray(np.rot90(frame))
        cv2.imwrite(str(folder / f"img{i}.png"), image)
    result = runner.invoke(app, ["poses", str(folder), "--out", str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 1 and "img5.png is 72x96 (portrait)" in result.output
    assert "96x72 (landscape)" in result.output and not (tmp_path / "out").exists()


def test_all_black_frames_are_not_a_static_camera(tmp_path):
    path = write_video(tmp_path / "black.mp4", [np.zeros((72, 96, 3), np.uint8)] * 20)
    result = runner.invoke(app, ["poses", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 1 and "blank" in result.output and "static" not in result.output
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("option", [("--focal", "nan"), ("--focal", "inf"), ("--fov", "-inf"),
                                    ("--intrinsics", "nan,500,320,240"), ("--intrinsics", "500,500,9999,240"),
                                    ("--flow-confidence", "0.95"), ("--flow-confidence", "nan"), ("--track-span", "1")])
def test_numbers_that_are_not_finite_are_option_errors(clip, tmp_path, option):
    result = runner.invoke(app, ["poses", str(clip), "--out", str(tmp_path / "out"), *option, "--quiet"])
    assert result.exit_code == 2, result.output
    assert "internal error" not in result.output and not (tmp_path / "out").exists()


def test_a_missing_file_is_reported_before_torch_loads(tmp_path):
    code = ("import sys\nfrom flowcam_cli.cli import main\ntry:\n    main(['poses', sys.argv[1], '--out', sys.argv[2]])\n"
            "except SystemExit as e:\n    print(e.code, 'torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code, str(tmp_path / "nope.mp4"), str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=60)
    assert result.stdout.split() == ["1", "False"], result.stdout + result.stderr
    assert "input not found" in result.stderr


# -- feedback that tells the truth ------------------------------------------------------------


def test_long_stages_show_progress_with_totals(clip, tmp_path):
    result = flowcam("poses", clip, "--out", tmp_path / "out", "--resolution", "128")  # stderr: a pipe, not a tty
    assert result.returncode == 0, result.stderr
    lines = {line.split(":")[0]: line for line in result.stderr.splitlines() if ":" in line}
    assert lines["intrinsics"].startswith("intrinsics: 18/18 (")  # each focal candidate counts
    done, budget = (int(v) for v in lines["bundle adjustment"].split()[2].split("/"))
    assert 0 < done <= budget  # iterations, not a bare "0it"
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert lines["depth"].startswith(f"depth: {summary['frames_total']}/{summary['frames_total']} (")
    assert lines["export"].startswith("export: ") and "\r" not in result.stderr


def test_help_renders_at_80_columns_with_its_defaults():
    env = {**os.environ, "COLUMNS": "80", "TERM": "dumb"}
    top = flowcam("--help", env=env)
    assert top.returncode == 0 and max(len(line) for line in top.stdout.splitlines()) <= 80
    result = flowcam("finetune", "--help", env=env)
    text = result.stdout
    assert "Default: 200 when --time is not given" in " ".join(text.split())
    assert "<bool>" not in text and "[default: 5e-05]" in text
    assert max(len(line) for line in text.splitlines()) <= 80


def test_option_errors_are_one_line():
    result = flowcam("poses", "x.mp4", "--out", "o", "--window", "abc")
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith("error: flowcam poses:") and "--window" in lines[0]


def test_finetune_losses_compare_different_steps(done, tmp_path):
    out = tmp_path / "ft"
    shutil.copytree(done, out)
    result = runner.invoke(app, ["finetune", str(out), "--steps", "4", "--checkpoint-every", "10"])
    assert result.exit_code == 0, result.output
    info = json.loads((out / "summary.json").read_text())["finetune"]
    first = np.mean([p["loss"] for p in info["losses"][:2]])
    last = np.mean([p["loss"] for p in info["losses"][-2:]])
    assert info["loss_window"] == 2 and info["loss_first"] == pytest.approx(first) and info["loss_last"] == pytest.approx(last)
    assert f"loss {first:.4f} → {last:.4f}, means of the first and last 2 steps" in result.output


def test_eval_counts_the_estimated_frames(done, clip, tmp_path):
    seq_dir = tmp_path / "gt"
    seq = synthetic.render_sequence("orbit", "room", n_frames=24, width=128, height=96, seed=3, motion_scale=1.5)
    synthetic.write_sequence(seq, seq_dir, video=False)
    result = runner.invoke(app, ["eval", str(done), "--gt", str(seq_dir), "--no-plot"])
    summary = json.loads((done / "summary.json").read_text())
    kf = summary["frames_total"]
    assert result.exit_code == 0, result.output
    assert f"{kf} of {kf} estimated frames have a pose and ground truth (the ground truth has 24 frames)" in result.output


def test_the_default_orbit_of_an_arc_capture_stays_on_the_arc(done, tmp_path):
    from flowcam_cli import render

    world, piece = pipeline.scene_cameras(done, pipeline.read_result(done))
    world = world[piece]
    arc = render.camera_arc_deg(world)
    assert 20 < arc < 300  # the synthetic orbit covers part of a circle
    record = pipeline.run_render(done, pipeline.RenderCommand(renderer="points", frames=4, resolution=48,
                                                              out=tmp_path / "r"))
    assert record["degrees"] == pytest.approx(max(arc, 30.0))
    assert any("cover" in w for w in record["warnings"])
    record = pipeline.run_render(done, pipeline.RenderCommand(renderer="points", frames=4, resolution=48,
                                                              degrees=360, out=tmp_path / "r360"))
    assert any("beyond" in w for w in record["warnings"])


def test_too_few_keyframes_for_the_focal_length_is_said(tmp_path):
    # 4 keyframes of the 75-frame example: the flow between them breaks, the sweep has nothing to go by
    try:
        summary = pipeline.run_poses(EXAMPLE, tmp_path / "out", pipeline.PosesOptions(resolution=128, max_frames=4))
    except GeometryError as exc:  # or the verdict stops the run: the focal length is implausible
        assert "field of view" in str(exc) and "--fov" in str(exc)
        return
    assert any("focal length" in w and "--fov" in w for w in summary["warnings"]), summary["warnings"]


# -- exports that load in their tools ---------------------------------------------------------


def test_tum_times_are_seconds_and_frame_numbers_have_their_own_file(done):
    summary = json.loads((done / "summary.json").read_text())
    rows = [line.split() for line in (done / "trajectory.tum").read_text().splitlines() if not line.startswith("#")]
    times = [float(r[0]) for r in rows]
    assert times == pytest.approx([i / 12.0 for i in summary["keyframes"]["indices"]], abs=1e-3)
    frames = [line.split()[0] for line in (done / "trajectory_frames.tum").read_text().splitlines()
              if not line.startswith("#")]
    assert frames == [str(i) for i in summary["keyframes"]["indices"]]


def test_point_errors_are_in_written_pixels(clip, tmp_path):
    out = tmp_path / "small"
    pipeline.run_poses(clip, out, pipeline.PosesOptions(resolution=64))  # works at 64x48, writes 128x96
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


def test_instant_ngp_box_holds_the_scene(done):
    transforms = json.loads((done / "transforms.json").read_text())
    rec = pycolmap.Reconstruction(str(done / "sparse" / "0"))
    points = np.array([p.xyz for p in rec.points3D.values()])
    ngp = points * transforms["scale"] + np.array(transforms["offset"])  # instant-ngp's mapping
    half = transforms["aabb_scale"] / 2
    inside = (np.abs(ngp - 0.5) <= half).all(1)
    assert inside.mean() >= 0.95
    assert transforms["aabb_scale"] in (1, 2, 4, 8, 16, 32, 64, 128)
    depth = transforms["frames"][0]["depth_file_path"]
    assert depth.endswith(".png") and (done / depth).is_file()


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
    summary = pipeline.run_poses(folder, out, pipeline.PosesOptions(stride=2, refine="none"))
    names = summary["images"]
    assert names[0] == "IMG_1000.JPG" and all(n.startswith("IMG_") for n in names)
    for name in names:
        assert (out / "images" / name).read_bytes() == (folder / name).read_bytes()  # copied: EXIF and all
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert sorted(im.name for im in rec.images.values()) == sorted(names)
    from flowcam_cli.evaluation import read_trajectory

    assert sorted(read_trajectory(out)) == summary["keyframes"]["indices"]  # numbered by position, not name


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


def test_bad_output_paths_say_what_is_wrong(clip, tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match="not a folder"):
        pipeline.run_poses(clip, tmp_path / "file", pipeline.PosesOptions())
    with pytest.raises(ConfigError):
        pipeline.run_poses(clip, tmp_path / "o", pipeline.PosesOptions(max_memory="12 parsecs"))
    with pytest.raises(InputError, match="input not found"):
        pipeline.run_poses(tmp_path / "none.mp4", tmp_path / "o", pipeline.PosesOptions())
