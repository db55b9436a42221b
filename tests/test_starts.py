"""Where the adjustment starts: the global mapper's window models chained by the keyframes they share,
keyframes no window placed filled from the network's motion, a long video's windowed mapper end to
end."""

from __future__ import annotations

import math

import cv2
import numpy as np

from flowcam_cli import starts
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.training import synthetic

from conftest import GEOMETRY_ONLY, ground_truth, known_intrinsics, poses, write_video


def _rotation(vector) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(vector, np.float64))[0]


def _moved(world: np.ndarray, scale: float, rotation: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Cameras (n, 4, 4) in another frame: centres s R c + t, orientations R."""
    out = world.copy()
    out[:, :3, :3] = rotation @ world[:, :3, :3]
    out[:, :3, 3] = scale * world[:, :3, 3] @ rotation.T + shift
    return out


def _curved_path(frames: int) -> np.ndarray:
    world = np.repeat(np.eye(4)[None], frames, 0)
    for i in range(frames):
        world[i, :3, :3] = _rotation([0.0, 0.05 * i, 0.01 * i])
        world[i, :3, 3] = [math.cos(i / 10), 0.1 * math.sin(i / 7), math.sin(i / 10)]
    return world


def test_window_models_are_chained_by_their_shared_keyframes():
    """Overlapping windows, each in a frame of its own (scale, rotation, shift), become one path
    equal to the truth up to one Sim(3); a model that shares nothing starts a path of its own, one
    whose shared keyframes do not fit is not glued on, and one that overlaps two paths joins them."""

    truth = _curved_path(100)
    rng = np.random.default_rng(0)

    def model(start, end, cams=None):
        cams = truth[start:end] if cams is None else cams
        moved = _moved(cams, rng.uniform(0.5, 2.0), _rotation(rng.normal(size=3)), rng.normal(size=3))
        return {start + k: m for k, m in enumerate(moved)}

    spans = starts.windows(100, size=40, overlap=10)
    assert spans[0][0] == 0 and spans[-1][1] == 100 and all(b - a == 40 for a, b in spans)
    assert all(a2 <= b1 - 10 for (_, b1), (a2, _) in zip(spans, spans[1:]))
    world, path, report = starts.chain_models(100, [model(a, b) for a, b in spans])
    assert (path == 0).all()
    metrics = evaluate_trajectory(dict(enumerate(world)), dict(enumerate(truth)))
    assert metrics["ate_pct_path"] < 1e-6 and metrics["rot_err_deg_mean"] < 1e-6
    assert all(j["shared"] >= 10 for entry in report[1:] for j in entry["joins"])

    # 0-39 and 60-99 share nothing: two paths; a wrong model over 30-69 (its path mirrored, which
    # no Sim(3) undoes) is glued to neither and starts a third; a right one joins the two into one
    wrong = truth[30:70].copy()
    wrong[:, :3, 3] *= np.array([1.0, 1.0, -1.0])
    world, path, report = starts.chain_models(100, [model(0, 40), model(60, 100), model(30, 70, wrong)])
    assert (path[:40] == 0).all() and (path[60:] == 1).all() and (path[40:60] == 2).all()
    assert report[2]["path"] == 2 and len(report[2]["joins"]) == 2  # both tried, both refused
    world, path, report = starts.chain_models(100, [model(0, 40), model(60, 100), model(30, 70)])
    assert (path == 0).all()
    assert evaluate_trajectory(dict(enumerate(world)), dict(enumerate(truth)))["ate_pct_path"] < 1e-6


def test_keyframes_no_window_placed_start_from_the_networks_motion():

    truth = _curved_path(30)
    world = _moved(truth, 3.0, _rotation([0.3, -0.2, 0.1]), np.array([1.0, 2.0, 3.0]))
    path = np.zeros(30, int)
    path[10:14] = -1
    world[10:14] = np.nan
    network = _moved(truth, 0.2, _rotation([-0.5, 0.1, 0.0]), np.zeros(3))  # right motion, another scale
    filled = starts.fill_from_network(world, path, network)
    assert filled == [10, 11, 12, 13] and (path == 0).all()
    expected = _moved(truth, 3.0, _rotation([0.3, -0.2, 0.1]), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(world, expected, atol=1e-9)


def test_a_long_video_runs_the_global_mapper_on_chained_windows(tmp_path):
    """Past max_global_keyframes (set low here) the global mapper runs on overlapping windows
    whose models are chained into one start: one model, every keyframe registered, close to the
    truth. Before, such videos started from the network's chained poses alone."""

    seq = synthetic.render_sequence("orbit", "room", n_frames=32, width=192, height=144, seed=12, motion_scale=1.5)
    path = write_video(tmp_path / "long.mp4", list(seq.images), fps=15.0)
    summary = poses(path, tmp_path / "out", intrinsics=known_intrinsics(seq), init="global", max_global_keyframes=12,
                    global_window=14, global_window_overlap=8, resolution=96, **GEOMETRY_ONLY)
    mapper = summary["refinement"]["global_mapper"]
    assert summary["frames_total"] > 12 and len(mapper["windows"]) >= 2
    assert mapper["paths"] == 1 and mapper["placed"] == summary["frames_total"]
    assert summary["refinement"]["start"] == "global"
    assert len(summary["models"]) == 1 and summary["frames_registered"] == summary["frames_total"]
    metrics = evaluate_trajectory(read_trajectory(tmp_path / "out"), ground_truth(seq))
    assert metrics["ate_pct_path"] < 0.5, metrics["ate_pct_path"]  # measured: 0.13 %
