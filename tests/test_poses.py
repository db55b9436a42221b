"""`flowcam poses` end to end on synthetic video with exact ground truth, with the shipped model."""

from __future__ import annotations

import dataclasses
import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from flowcam_cli import export, video
from flowcam_cli.cli import app
from flowcam_cli.commands.poses import PosesOptions
from flowcam_cli.errors import InputError
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.progress import Reporter
from flowcam_cli.reconstruction import ReconstructionOptions
from flowcam_cli.training import synthetic

from conftest import QUICK, QUICK_FLAGS, SMALL_FOCAL, load_model, poses, same_cameras, synthetic_clip, write_video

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
    summary = poses(folder / "video.mp4", out, text=True, dense_depth=True)
    return out, summary


def test_layout_and_summary(orbit_result, orbit_sequence):
    out, summary = orbit_result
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


def test_model_reads_back_with_its_camera_at_image_size(orbit_result):
    out, summary = orbit_result
    rec = load_model(out)
    assert rec.num_reg_images() == len(summary["keyframes"]["indices"])
    camera = rec.cameras[1]
    assert camera.model.name == "SIMPLE_RADIAL"  # unknown intrinsics: one focal length and k1 estimated
    assert (camera.width, camera.height) == (192, 144)  # the input's size ("original")
    assert rec.num_points3D() > 100


def test_points_reproject_onto_their_observations(orbit_result):
    rec = load_model(orbit_result[0])
    errors = []
    for point in rec.points3D.values():
        for element in point.track.elements:
            image = rec.images[element.image_id]
            projected = rec.cameras[image.camera_id].img_from_cam(image.cam_from_world() * point.xyz)
            errors.append(np.linalg.norm(projected - image.points2D[element.point2D_idx].xy))
    errors = np.array(errors)
    # measured: median 0.1-0.3 px after bundle adjustment on this sequence
    assert np.median(errors) < 1.0 and np.percentile(errors, 95) < 4.0


def test_trajectory_is_accurate_on_synthetic_ground_truth(orbit_result, orbit_sequence):
    out, _ = orbit_result
    _, folder = orbit_sequence
    metrics = evaluate_trajectory(read_trajectory(out), read_trajectory(folder))
    # measured: about 0.1-0.5 % of the path; the bound leaves room for model changes
    assert metrics["ate_pct_path"] < 2.0
    assert metrics["rpe_rot_deg_mean"] < 1.0


def test_focal_length_is_estimated(orbit_result, orbit_sequence):
    seq, _ = orbit_sequence
    _, summary = orbit_result
    true_fx = seq.intrinsics[0, 0]
    assert summary["intrinsics_given"] is False
    assert abs(summary["intrinsics_written"]["fx"] / true_fx - 1) < 0.1


def test_known_intrinsics_are_kept_and_working_size_export(small_clip, tmp_path):
    out = tmp_path / "known"
    summary = poses(small_clip, out, **QUICK, refine="none", image_size="working")
    rec = load_model(out)
    camera = rec.cameras[1]
    assert (camera.width, camera.height) == (64, 48)
    assert camera.params[0] == pytest.approx(SMALL_FOCAL / 2, rel=1e-6)
    assert summary["refinement"]["mode"] == "none" and rec.num_points3D() > 0


def test_interrupted_run_leaves_the_previous_result_untouched(small_result, small_clip, tmp_path, monkeypatch):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(small_result, out)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(export, "write_scene", interrupted)
    with pytest.raises(KeyboardInterrupt):
        poses(small_clip, out, overwrite=True, refine="none", **QUICK)
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert not [p for p in out.iterdir() if p.name.startswith(".flowcam-")]  # the partial run is gone


def test_static_camera_gives_one_pose_and_a_warning(tmp_path):
    seq = synthetic.render_sequence("static", "room", n_frames=12, width=128, height=96, seed=4)
    path = write_video(tmp_path / "static.mp4", list(seq.images))
    summary = poses(path, tmp_path / "out", resolution=64)
    assert summary["keyframes"]["static"]
    assert any("static" in w for w in summary["warnings"])
    cameras = read_trajectory(tmp_path / "out")
    centres = np.stack([m[:3, 3] for m in cameras.values()])
    assert np.allclose(centres, centres[0])


def test_too_few_keyframes_is_an_error(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=2, width=96, height=72, seed=4)
    path = write_video(tmp_path / "short.mp4", list(seq.images))
    with pytest.raises(InputError, match="at least 3"):
        poses(path, tmp_path / "out")
    result = runner.invoke(app, ["poses", str(path), "--out", str(tmp_path / "out2")])
    assert result.exit_code == 1 and "at least 3" in result.output


def test_original_size_export_scales_the_camera_and_the_points(small_clip, tmp_path):
    """Working at 64 px, writing the 128 px originals: camera and 2D points scale by 2."""
    out = tmp_path / "orig"
    summary = poses(small_clip, out, **QUICK, dense_depth=True)
    assert summary["working_size"] == [64, 48] and summary["written_image_size"] == [128, 96]
    rec = load_model(out)
    camera = rec.cameras[1]
    assert (camera.width, camera.height) == (128, 96)
    k = summary["intrinsics_working"]
    assert camera.calibration_matrix()[0, 0] == pytest.approx(2 * k["fx"], rel=1e-6)
    assert camera.calibration_matrix()[1, 2] == pytest.approx(2 * k["cy"], rel=1e-6)
    image = next(iter(rec.images.values()))
    assert video.read_image(out / "images" / image.name).shape == (96, 128, 3)
    errors = [np.linalg.norm(camera.img_from_cam(image.cam_from_world() * rec.points3D[p.point3D_id].xyz) - p.xy)
              for p in image.points2D if p.has_point3D()]
    assert np.median(errors) < 2.0  # 2D points scaled with the camera (else ~ half the image off)
    depth = pycolmap.DepthMap()
    depth.read(str(out / "dense" / "stereo" / "depth_maps" / f"{image.name}.geometric.bin"))
    assert abs(depth.width - 64) <= 2 and abs(depth.height - 48) <= 2  # the working size (less the undistorted border)


def test_bars_are_cropped_and_the_camera_is_the_pictures(small_result, small_clip, tmp_path):
    """The small clip letterboxed: the written images, camera and depth maps are the picture's
    (the given focal length's principal point at the picture's centre, in the crop's pixels), and
    the poses as good as those of the clip without bars."""
    frames = [np.pad(f.image, ((16, 16), (0, 0), (0, 0))) for f in video.FrameSource(small_clip).frames()]
    out = tmp_path / "out"
    summary = poses(write_video(tmp_path / "barred.mp4", frames, 12.0), out, **QUICK)
    x0, y0, x1, y1 = summary["keyframes"]["crop"]
    assert (x0, x1) == (0, 128) and 16 <= y0 <= 20 and 108 <= y1 <= 112
    assert summary["written_image_size"] == [128, y1 - y0] and summary["working_size"][0] == 64
    camera = load_model(out).cameras[1]
    assert (camera.width, camera.height) == (128, y1 - y0)
    assert camera.params[0] == pytest.approx(SMALL_FOCAL, rel=1e-6)
    assert camera.calibration_matrix()[1, 2] == pytest.approx(64 - y0, rel=1e-6)  # the picture's centre, 16 + 48
    first = summary["images"][0]
    image = video.read_image(out / "images" / first)
    assert image.shape == (y1 - y0, 128, 3) and image[:2].mean() > 20 and image[-2:].mean() > 20  # no bar rows
    depth = np.load(out / "depth" / f"{first.rsplit('.', 1)[0]}.npy")
    assert (depth > 0).mean() > 0.95
    truth = read_trajectory(small_clip.parent)
    plain = evaluate_trajectory(read_trajectory(small_result), truth)["ate_pct_path"]
    assert evaluate_trajectory(read_trajectory(out), truth)["ate_pct_path"] < 1.5 * plain + 0.2


def test_a_run_killed_between_stages_resumes_to_the_same_result(small_clip, tmp_path):
    clip = small_clip
    whole = tmp_path / "whole"
    poses(clip, whole, **QUICK)
    out = tmp_path / "killed"
    process = subprocess.Popen([sys.executable, "-m", "flowcam_cli", "poses", str(clip), "--out", str(out),
                                *QUICK_FLAGS, "--quiet"], stderr=subprocess.PIPE)
    flow_done = out / ".flowcam-partial" / "work" / "flow" / "stage.json"
    deadline = time.monotonic() + 240
    while not flow_done.exists():
        assert process.poll() is None, process.stderr.read()
        assert time.monotonic() < deadline
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (out / ".flowcam.json").exists() or json.loads((out / ".flowcam.json").read_text())["status"] != "complete"
    summary = poses(clip, out, **QUICK, resume=True)
    assert {"keyframes", "flow"} <= set(summary["resumed_stages"])
    assert same_cameras(whole, out)
    assert json.loads((out / "summary.json").read_text())["keyframes"] == \
        json.loads((whole / "summary.json").read_text())["keyframes"]
    for name in ("depth", "images"):  # the exports are the same files
        assert sorted(p.name for p in (out / name).iterdir()) == sorted(p.name for p in (whole / name).iterdir())


def test_resume_with_other_settings_starts_again(small_clip, tmp_path):
    out = tmp_path / "out"
    partial = out / ".flowcam-partial"
    partial.mkdir(parents=True)
    (partial / "run.json").write_text(json.dumps({"settings_hash": "something else"}))
    reporter_warnings = []

    class Collect(Reporter):
        def warn(self, message):
            reporter_warnings.append(message)

    summary = poses(small_clip, out, Collect(), **QUICK, resume=True, refine="none")
    assert summary["resumed_stages"] == []
    assert any("other settings" in w for w in reporter_warnings)


def test_a_run_under_max_memory_stays_under_it(tmp_path):
    """A clip whose adjustment alone would outgrow the budget (observations beyond what
    --max-memory allows, here its least) is adjusted on fewer observations, and the whole run (a
    child process) peaks under the bound."""
    clip = synthetic_clip(tmp_path, "long", "orbit", 9, frames=96)
    limit = "0.93G"
    log, status = tmp_path / "stderr.txt", tmp_path / "status.txt"
    # the child's own peak (VmHWM of its process image, written as it exits): os.wait4's
    # ru_maxrss would also hold this test process's peak, which a vforked child inherits at exec
    own_peak = (f"import atexit, pathlib, runpy, sys; atexit.register(lambda: pathlib.Path({str(status)!r})"
                ".write_text(pathlib.Path('/proc/self/status').read_text())); sys.argv[0] = 'flowcam'; "
                "runpy.run_module('flowcam_cli', run_name='__main__')")
    with log.open("w") as stderr:
        child = subprocess.run([sys.executable, "-c", own_peak, "poses", str(clip), "--out", str(tmp_path / "out"),
                                "--stride", "1", "--max-memory", limit, "--focal", f"{SMALL_FOCAL}",
                                "--network-depth-size", "16", "--quiet"],
                               stdout=subprocess.DEVNULL, stderr=stderr)
    assert child.returncode == 0, log.read_text()
    peak = int(re.search(r"VmHWM:\s+(\d+) kB", status.read_text()).group(1)) * 1024
    refinement = json.loads((tmp_path / "out" / "summary.json").read_text())["refinement"]
    cap = ReconstructionOptions(max_memory=limit).max_observations()
    assert refinement["observations_before_cap"] > cap >= refinement["observations"]
    assert peak < 0.93 * 2**30, f"peak {peak / 2**20:.0f} MB"


# -- the options --------------------------------------------------------------------------------


def test_every_flag_of_poses_is_an_option_of_its_stage():
    """The command line and the options hold the same names: each `flowcam poses` flag (but the
    input, the output and how the run reports) is one stage's option or a run setting, and
    every option but the tuning constants is a flag; `from_flags` and `settings` map between."""
    import typer.main

    from flowcam_cli.cli import app
    from flowcam_cli.commands.poses import FLAG_STAGE, RUN_FLAGS, STAGE_OPTIONS

    command = next(c for c in typer.main.get_command(app).commands.values() if c.name == "poses")
    flags = {p.name for p in command.params} - {"video_path", "out", "json_out", "quiet", "verbose"}
    tuning = {f.name for cls in STAGE_OPTIONS.values() for f in dataclasses.fields(cls) if f.metadata.get("tuning")}
    assert flags == (set(FLAG_STAGE) - tuning) | set(RUN_FLAGS)
    assert set(PosesOptions().settings()) == flags  # summary.json's settings: the flags, by name


def test_options_map_to_flags_and_back():
    options = PosesOptions.from_flags(resolution=96, flow_preset="fast", refine="none", depth_size=32,
                                      intrinsics=(100.0, 100.0, 48.0, 36.0), resume=True, loss_scale_px=2.0)
    assert options.keyframes.resolution == 96 and options.flow.flow_preset == "fast"
    assert options.reconstruction.refine == "none" and options.reconstruction.loss_scale_px == 2.0
    assert options.depth.depth_size == 32 and options.resume
    assert PosesOptions.from_flags(**options.settings()) == options
    assert options.settings()["loss_scale_px"] == 2.0 and "loss_scale_px" not in PosesOptions().settings()
    changed = options.with_flags(depth_size=0, threads=1)
    assert changed.depth.depth_size == 0 and changed.threads == 1 and changed.reconstruction == options.reconstruction
    with pytest.raises(TypeError, match="colour"):
        PosesOptions.from_flags(colour="red")
    assert PosesOptions.from_flags(strict=False, colour="red") == PosesOptions()


def test_a_stage_key_follows_its_own_options_and_inputs_only():
    from flowcam_cli.workspace import stage_key

    base = PosesOptions()
    other = base.with_flags(depth_size=32)
    assert stage_key("reconstruction", 7, other.reconstruction, "in") == stage_key("reconstruction", 7,
                                                                                    base.reconstruction, "in")
    assert stage_key("depth", 5, other.depth, "in") != stage_key("depth", 5, base.depth, "in")
    assert stage_key("depth", 5, base.depth, "in") != stage_key("depth", 5, base.depth, "another input")
    assert stage_key("depth", 5, base.depth, "in") != stage_key("depth", 6, base.depth, "in")
    assert base.result_key("a.mp4") != other.result_key("a.mp4") == other.with_flags(resume=True).result_key("a.mp4")
