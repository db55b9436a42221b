"""Tests of flowcam_cli.evaluation and flowcam_cli.colmap, and agreement with the referee."""

from __future__ import annotations

import importlib.util
import math
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch

from flowcam_cli import evaluation as ev
from flowcam_cli import geometry as g
from flowcam_cli.errors import ConfigError, InputError

from conftest import assert_same_trajectory, random_trajectory, write_colmap

SHARED = Path(__file__).resolve().parents[2] / "shared"
SEQUENCES = ["kitti06_f0000-0050", "7scenes_redkitchen_f0000-0299", "ingp_fox",
             "euroc_v101_static_micro"]


def sim3_copy(traj, scale, rng, noise=0.0, rot_noise=0.0):
    """world_a_from_cam for a random Sim(3) a_from_b applied to traj, optionally with noise."""
    a_from_b = g.make_transform(scale * g.rotation_from_axis_angle(torch.from_numpy(rng.normal(size=3))),
                                torch.from_numpy(rng.normal(size=3) * 5))
    out = {}
    for k, m in traj.items():
        moved = g.apply_sim3(a_from_b, torch.from_numpy(m)).numpy()
        jitter = g.rotation_from_axis_angle(torch.from_numpy(rng.normal(0, rot_noise, 3))).numpy()
        moved[:3, :3] = moved[:3, :3] @ jitter
        moved[:3, 3] += rng.normal(0, noise, 3)
        out[k] = moved
    return out


def write_tum(path: Path, traj: dict[int, np.ndarray]) -> None:
    lines = []
    for k, m in sorted(traj.items()):
        q = g.quat_xyzw_from_rotation(torch.from_numpy(m[:3, :3])).tolist()
        lines.append(" ".join(f"{v:.12f}" for v in [k, *m[:3, 3], *q]))
    path.write_text("# index tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")


# ---------------------------------------------------------------------------- readers


def test_read_tum_and_kitti(tmp_path):
    traj = random_trajectory(5)
    write_tum(tmp_path / "t.txt", traj)
    assert_same_trajectory(ev.read_tum(tmp_path / "t.txt"), traj)
    # index = rounded first column; quaternion order qx qy qz qw; normalised
    (tmp_path / "r.tum").write_text("12.0004 1 2 3 0 0 0.7071068 0.7071068\n\n# c\n13.6 0 0 0 0 0 0 2\n")
    poses = ev.read_tum(tmp_path / "r.tum")
    assert sorted(poses) == [12, 14]
    np.testing.assert_allclose(poses[12][:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-7)
    assert poses[12][:3, 3].tolist() == [1, 2, 3]
    np.testing.assert_array_equal(poses[14], np.eye(4))
    kitti = "\n".join(" ".join(f"{v:.15g}" for v in traj[k][:3].ravel()) for k in sorted(traj))
    (tmp_path / "kitti.txt").write_text(kitti + "\n")
    assert_same_trajectory(ev.read_kitti(tmp_path / "kitti.txt"), traj)
    assert_same_trajectory(ev.read_trajectory(tmp_path / "kitti.txt"), traj)
    assert_same_trajectory(ev.read_trajectory(tmp_path / "t.txt"), traj)


def test_read_trajectory_folders(tmp_path):
    gt, other = random_trajectory(6, seed=1), random_trajectory(6, seed=2)
    seq = tmp_path / "seq"
    seq.mkdir()
    write_tum(seq / "gt_poses.txt", gt)
    assert_same_trajectory(ev.read_trajectory(seq), gt)
    # our output folder: sparse/0 wins over trajectory.tum
    out = tmp_path / "out"
    write_colmap(out / "sparse" / "0", gt)
    write_tum(out / "trajectory.tum", other)
    assert_same_trajectory(ev.read_trajectory(out), gt)
    only_tum = tmp_path / "only_tum"
    only_tum.mkdir()
    write_tum(only_tum / "trajectory.tum", other)
    assert_same_trajectory(ev.read_trajectory(only_tum), other)
    # a bare COLMAP model, in the folder itself or under sparse/, binary or text
    write_colmap(tmp_path / "model", other)
    assert_same_trajectory(ev.read_trajectory(tmp_path / "model"), other)
    rec = pycolmap.Reconstruction(str(tmp_path / "model"))
    (tmp_path / "text" / "sparse").mkdir(parents=True)
    rec.write_text(str(tmp_path / "text" / "sparse"))
    assert_same_trajectory(ev.read_trajectory(tmp_path / "text"), other)


def test_a_results_images_are_numbered_as_the_referee_numbers_them(tmp_path):
    """An image folder of every fourth frame (000000, 000004, …): the result's images are its
    keyframes 0, 1, 2, … of the folder, and are scored by the numbers in their names, as
    trajeval scores them; names that carry no distinct number keep their source frame numbers."""
    import json

    gt = random_trajectory(6, seed=3)
    traj = {4 * k: m for k, m in gt.items()}
    out = tmp_path / "out"
    write_colmap(out / "sparse" / "0", traj)
    names = [f"frame_{k:06d}.png" for k in sorted(traj)]
    (out / "summary.json").write_text(json.dumps({"images": names, "keyframes": {"indices": list(range(6))}}))
    assert_same_trajectory(ev.read_trajectory(out), traj)
    (out / "summary.json").write_text(json.dumps({"images": ["a.png", "b2.png", "c2.png"],
                                                  "keyframes": {"indices": [0, 3, 5]}}))
    assert ev.result_frame_numbers(out) == {"a.png": 0, "b2.png": 3, "c2.png": 5}


@pytest.mark.parametrize("content, match", [
    (None, "does not exist"),
    ("1 2 3 4 5\n", r"\[5\] numbers"),
    ("1 2 3 4 5 6 7 x\n", "line 1: not a row of numbers"),
    ("# only a comment\n", "holds no poses"),
    ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0 0 0 0 0\n", "neither TUM"),
    ("0 0 0 0 0 0 0 0\n", "zero norm"),
])
def test_read_trajectory_errors_name_the_formats(tmp_path, content, match):
    path = tmp_path / "est.txt"
    if content is not None:
        path.write_text(content)
    with pytest.raises(InputError, match=match) as info:
        ev.read_trajectory(path)
    assert "TUM" in str(info.value)


def test_read_trajectory_unknown_folder(tmp_path):
    with pytest.raises(InputError, match="no trajectory") as info:
        ev.read_trajectory(tmp_path)
    assert "COLMAP" in str(info.value) and "KITTI" in str(info.value)


# ---------------------------------------------------------------------------- metrics


def test_sim3_copy_scores_zero():
    gt = random_trajectory(30)
    est = sim3_copy(gt, 0.25, np.random.default_rng(1))
    out = ev.evaluate_trajectory(est, gt, n_frames=40)
    assert out["frames"] == 40 and out["registered"] == 30
    assert out["sim3_scale"] == pytest.approx(4.0, rel=1e-9)  # 1 / s
    for key in ("ate_rmse", "ate_pct_path", "paper_ate", "paper_ate_20"):
        assert out[key] < 1e-9, key
    for key in ("rot_err_deg_mean", "rpe_rot_deg_mean", "rpe_tdir_deg_median"):
        assert out[key] < 1e-5, key  # degrees through arccos: ~sqrt(eps) resolution
    np.testing.assert_allclose(out["est_centres_aligned"], out["gt_centres"], atol=1e-9)
    aligned = out["gt_from_est"][:3, :3] @ est[3][:3, 3] + out["gt_from_est"][:3, 3]
    np.testing.assert_allclose(aligned, gt[3][:3, 3], atol=1e-9)


def test_metrics_respond_to_errors():
    gt = random_trajectory(40)
    rng = np.random.default_rng(2)
    est = sim3_copy(gt, 2.0, rng, noise=0.2, rot_noise=math.radians(2))
    out = ev.evaluate_trajectory(est, gt)
    assert out["frames"] == 40
    assert 0.02 < out["ate_rmse"] < 0.2  # noise 0.2 in b units = 0.1 GT units per axis
    assert out["ate_pct_path"] == pytest.approx(100 * out["ate_rmse"] / out["gt_path_length"])
    assert 1 < out["rot_err_deg_mean"] < 5
    assert out["rpe_tdir_deg_median"] > 1
    assert out["paper_ate_20"] is not None and out["paper_ate"] > 0


def test_path_length_runs_over_all_gt_frames():
    gt = random_trajectory(10)
    est = {k: gt[k] for k in (2, 3, 4, 5)}
    out = ev.evaluate_trajectory(est, gt)
    centres = np.stack([gt[k][:3, 3] for k in range(10)])
    assert out["gt_path_length"] == pytest.approx(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())
    assert out["registered"] == 4 and out["matched_frames"] == [2, 3, 4, 5]
    assert out["paper_ate_20"] is None


def test_fewer_than_three_shared_frames():
    gt = random_trajectory(10)
    est = {k + 100: m for k, m in random_trajectory(5).items()}
    est[3] = gt[3]
    with pytest.raises(InputError, match=r"only 1 frames .*estimate \(6 frames\).*truth \(10 frames\)") as info:
        ev.evaluate_trajectory(est, gt)
    assert "source frame number" in str(info.value)


# ---------------------------------------------------------------------------- the referee


@pytest.fixture(scope="module")
def trajeval():
    path = SHARED / "tools" / "trajeval.py"
    if not path.is_file():
        pytest.skip("../shared/tools/trajeval.py is absent")
    spec = importlib.util.spec_from_file_location("trajeval", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def assert_agrees(ref: dict, ours: dict):
    for key, value in ref.items():
        if key == "sequence":
            continue
        if value is None or ours[key] is None:
            assert value is None and ours[key] is None, key
        else:
            assert ours[key] == pytest.approx(value, abs=1e-6, rel=1e-9), key


@pytest.mark.parametrize("name", SEQUENCES)
def test_agrees_with_referee_on_colmap_and_tum(trajeval, tmp_path, name):
    seq = SHARED / "data" / name
    if not seq.is_dir():
        pytest.skip(f"{seq} is absent")
    gt = ev.read_trajectory(seq)
    rng = np.random.default_rng(sum(map(ord, name)))
    est = sim3_copy(gt, 0.37, rng, noise=0.01, rot_noise=math.radians(0.5))
    dropped = rng.choice(sorted(est), size=len(est) // 8, replace=False)
    est = {k: m for k, m in est.items() if k not in dropped}
    n_frames = len(list((seq / "frames").iterdir()))

    write_colmap(tmp_path / "out" / "sparse" / "0", est, rng)
    ref = trajeval.evaluate(seq, trajeval.read_colmap(tmp_path / "out" / "sparse" / "0")[0])
    ours = ev.evaluate_trajectory(ev.read_trajectory(tmp_path / "out"), gt, n_frames=n_frames)
    assert "error" not in ref
    assert_agrees(ref, ours)

    write_tum(tmp_path / "est.tum", est)
    ref = trajeval.evaluate(seq, trajeval.read_tum(tmp_path / "est.tum"))
    ours = ev.evaluate_trajectory(ev.read_trajectory(tmp_path / "est.tum"), gt, n_frames=n_frames)
    assert_agrees(ref, ours)
    # the GT scored against itself: near-zero angles agree too (same arithmetic)
    assert_agrees(trajeval.evaluate(seq, trajeval.read_tum(seq / "gt_poses.txt")),
                  ev.evaluate_trajectory(gt, gt, n_frames=n_frames))


def test_agrees_with_referee_when_orientations_disagree_wildly(trajeval, tmp_path):
    # G_i E_i^T = 180-degree turns about x, y, z in turn: their sum has det < 0, so the best global
    # rotation of the orientations needs the det-sign fix
    gt = random_trajectory(8, seed=5)
    est = sim3_copy(gt, 1.5, np.random.default_rng(5), noise=0.05)
    for i in est:
        turn = g.rotation_from_axis_angle(torch.from_numpy(math.pi * np.eye(3)[i % 3])).numpy()
        est[i][:3, :3] = turn.T @ gt[i][:3, :3]
    seq = tmp_path / "seq"
    (seq / "frames").mkdir(parents=True)
    for k in range(10):
        (seq / "frames" / f"{k:06d}.png").touch()
    write_tum(seq / "gt_poses.txt", gt)
    write_tum(tmp_path / "est.tum", est)
    ref = trajeval.evaluate(seq, trajeval.read_tum(tmp_path / "est.tum"))
    ours = ev.evaluate_trajectory(ev.read_trajectory(tmp_path / "est.tum"), ev.read_trajectory(seq),
                                  n_frames=10)
    assert_agrees(ref, ours)


# ---------------------------------------------------------------------------- plot


def test_plot_trajectories_writes_a_readable_png(tmp_path):
    gt = random_trajectory(50)
    est = sim3_copy(gt, 1.0, np.random.default_rng(0), noise=0.1)
    out = ev.evaluate_trajectory(est, gt)
    path = tmp_path / "trajectory.png"
    ev.plot_trajectories(out["gt_centres"], out["est_centres_aligned"], path, title="test")
    img = cv2.imread(str(path))
    assert img is not None and img.shape == (660, 1300, 3)
    for colour in (ev._GT_COLOUR, ev._EST_COLOUR):
        assert (np.abs(img.astype(int) - colour).sum(-1) < 30).sum() > 500, colour
    assert ev.plot_written_by_flowcam(path)
    data, at, kinds = path.read_bytes(), 8, []  # every chunk's CRC holds, the signature chunk included
    while at < len(data):
        length, kind = struct.unpack(">I4s", data[at:at + 8])
        crc = struct.unpack(">I", data[at + 8 + length:at + 12 + length])[0]
        assert crc == zlib.crc32(data[at + 4:at + 8 + length])
        kinds.append(kind)
        at += 12 + length
    assert kinds[:2] == [b"IHDR", b"tEXt"] and kinds[-1] == b"IEND"
    # a static camera (zero extent) still plots
    still = np.zeros((5, 3))
    ev.plot_trajectories(still, still, tmp_path / "still.png")
    assert cv2.imread(str(tmp_path / "still.png")) is not None


def test_the_eval_plot_never_lands_on_a_file_flowcam_did_not_write(tmp_path):
    model = tmp_path / "sparse"
    model.mkdir()
    assert ev.plot_path(model, None) == model / "eval.png"
    (model / "eval.png").write_bytes(b"\x89PNG\r\n\x1a\n a user's own plot")
    assert ev.plot_path(model, None) == model / "eval-2.png"  # kept; the plot goes beside it
    ev.plot_trajectories(np.eye(3), np.eye(3), model / "eval-2.png")
    assert ev.plot_path(model, None) == model / "eval-2.png"  # flowcam's own plot is rewritten
    tum = tmp_path / "estimate.tum"
    assert ev.plot_path(tum, None) == tmp_path / "estimate_eval.png"
    with pytest.raises(ConfigError, match="exists and was not written by flowcam"):
        ev.plot_path(tum, model / "eval.png")
    assert ev.plot_path(tum, model / "eval-2.png") == model / "eval-2.png"
    assert (model / "eval.png").read_bytes().endswith(b"a user's own plot")


def test_a_plot_written_into_a_flowcam_result_is_listed_as_flowcam_s(tmp_path):
    from flowcam_cli import workspace

    result = tmp_path / "result"
    (result / "colmap" / "sparse" / "0").mkdir(parents=True)
    workspace._write_marker(result, kind="poses", status="complete", entries=["colmap"], settings=None)
    plot = ev.plot_path(result, None)
    ev.claim_plot(plot)
    ev.plot_trajectories(np.eye(3), np.eye(3), plot)
    assert workspace.user_entries(result, workspace.read_marker(result)) == []  # --overwrite replaces it
    ev.claim_plot(result / "colmap" / "sparse" / "0" / "eval.png")  # inside an entry it already lists
    assert workspace.read_marker(result)["entries"] == ["colmap", "eval.png"]
    elsewhere = tmp_path / "other" / "eval.png"
    elsewhere.parent.mkdir()
    ev.claim_plot(elsewhere)  # no flowcam result around it: nothing to record
    assert not (elsewhere.parent / workspace.MARKER).exists()
