"""The rolling-shutter correction's conventions (`flowcam_cli.rolling`), pinned against the
synthetic renderer's rolling shutter: what one reads out, the other undoes."""

import json

import numpy as np
import pytest

from flowcam_cli import reconstruction, rolling
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory, rotation_angle_deg
from flowcam_cli.progress import Reporter
from flowcam_cli.training import synthetic as S

from conftest import GEOMETRY_ONLY, known_intrinsics, poses


def _turning(rates_deg: list[float], axis: int = 1) -> np.ndarray:
    """Cameras at the origin turning about one of their axes, frame f by the sum of the first f rates."""
    cameras = np.stack([np.eye(4)] * len(rates_deg))
    angles = np.radians(np.concatenate([[0.0], np.cumsum(rates_deg[:-1])]))
    for f, a in enumerate(angles):
        c, s = np.cos(a), np.sin(a)
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        cameras[f, i, i] = cameras[f, j, j] = c
        cameras[f, i, j], cameras[f, j, i] = -s, s
    return cameras


def test_angular_velocity_is_the_turn_per_video_frame_in_each_camera_s_axes():
    cameras = _turning([2.0] * 7)  # a constant yaw of 2° a frame
    keyframes = [0, 2, 3, 6]
    velocity = rolling.angular_velocities(cameras[keyframes], keyframes)
    np.testing.assert_allclose(velocity, np.tile([0.0, np.radians(2.0), 0.0], (4, 1)), atol=1e-12)
    # the turn is about the camera's own axis: a camera rolled by 90° first sees the same yaw as a pitch
    rolled = cameras.copy()
    rolled[:, :3, :3] = cameras[:, :3, :3] @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    velocity = rolling.angular_velocities(rolled[keyframes], keyframes)
    np.testing.assert_allclose(np.abs(velocity[:, 0]), np.radians(2.0), atol=1e-12)


def test_unroll_undoes_the_renderer_s_rolling_shutter():
    """A pixel of a rolling-shutter frame, unrolled with the camera's velocity and the readout,
    lands where the renderer read it from the sharp frame (`rolling_shutter_maps`), for rows
    either way and for columns; no readout moves nothing."""
    k = S.intrinsics_from_fov(96, 64, 60.0)
    cameras = _turning([5.0] * 3, axis=1)
    maps = S.rolling_shutter_maps(cameras, k, (96, 64), readout=0.6)
    ys, xs = np.mgrid[0:64:7, 0:96:9]
    xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    velocity = rolling.angular_velocities(cameras, [0, 1, 2])
    frame = np.ones(len(xy), int)
    # the renderer's rows are read from row 0 to row 63 (its middle between them); ours from 0 to the height
    moved = rolling.unroll(xy, frame, velocity, k, (96, 63), 0.6)
    np.testing.assert_allclose(moved, maps[1, ys.ravel(), xs.ravel()], atol=0.02)
    backwards = rolling.unroll(xy, frame, velocity, k, (96, 63), -0.6)
    assert np.all(np.sign(backwards[:, 0] - xy[:, 0]) == -np.sign(moved[:, 0] - xy[:, 0]))
    columns = rolling.unroll(xy, frame, velocity, k, (96, 64), 0.6, axis="x")
    left = xy[:, 0] < 40
    # a yaw read by columns: the left ones earlier, turned back; along x, a little y at the corners
    assert np.all(columns[left, 0] < xy[left, 0] + 1e-9) and np.abs(columns[:, 1] - xy[:, 1]).max() < 1.0
    np.testing.assert_array_equal(rolling.unroll(xy, frame, velocity, k, (96, 64), 0.0), xy)


def test_the_largest_shift_is_half_the_median_turn_at_the_focal_length():
    velocity = np.array([[0.0, 0.01, 0.0], [0.0, 0.02, 0.0], [0.03, 0.0, 0.0]])
    assert abs(rolling.largest_shift_px(velocity, np.diag([500.0, 500.0, 1.0])) - 0.02 * 500 / 2) < 1e-12
    assert rolling.largest_shift_px(np.zeros((0, 3)), np.eye(3)) == 0.0


@pytest.fixture(scope="module")
def rolled_result(tmp_path_factory):
    """`flowcam poses` on a 40-frame hand-held clip, 256x192, read by a rolling shutter over the
    whole frame interval (the intrinsics given): (the clip's folder, the result)."""
    seq = S.render_sequence("handheld", "room", n_frames=40, width=256, height=192, seed=2, fps=30.0, readout=1.0)
    clip = S.write_sequence(seq, tmp_path_factory.mktemp("rolled") / "clip", video=False)
    out = clip.parent / "result"
    poses(clip / "frames", out, resolution=256, intrinsics=known_intrinsics(seq), **GEOMETRY_ONLY)
    return clip, out


def test_a_rolling_shutter_is_found_and_undone(rolled_result, tmp_path):
    """On the rolled clip the readout's direction is found (rows, top to bottom), the
    reconstruction from the undone observations is kept, and its cameras are closer to the truth
    than the same stage's with a global shutter assumed (measured: 3.3 % of the path against
    16.2 %; the clip is small and hard either way)."""
    clip, out = rolled_result
    summary = json.loads((out / "summary.json").read_text())
    record = summary["refinement"]["rolling_shutter"]
    assert record["undone"]["axis"] == "y" and record["undone"]["readout"] > 0, record
    assert any("rolling shutter was undone" in w for w in summary["warnings"])
    truth = read_trajectory(clip)
    undone = evaluate_trajectory(read_trajectory(out), truth)["ate_pct_path"]
    inputs = reconstruction.ReconstructionInputs.load(out / "work", intrinsics_known=True)
    (tmp_path / "off").mkdir()
    off = reconstruction.reconstruct(inputs, reconstruction.ReconstructionOptions(rolling_shutter="off"),
                                     tmp_path / "off", Reporter())
    assumed = evaluate_trajectory({i: c for i, c in zip(inputs.indices, off.world_from_cam)}, truth)["ate_pct_path"]
    assert undone < 0.7 * assumed, (undone, assumed)


def test_a_kept_pass_tries_the_readout_again_near_the_one_it_used(rolled_result):
    """After the first pass is kept, the readout is tried again from its cameras around the one
    it used, for the next pass: on the rolled clip (read over the whole frame interval) it stays
    near the truth (measured: 0.98 from 0.9, 1.0 and 1.1; the first trials' three magnitudes
    would put their parabola's peak at 0.83 from the same cameras)."""
    _, out = rolled_result
    record = json.loads((out / "summary.json").read_text())["refinement"]["rolling_shutter"]
    first = record["passes"][0]
    assert first["kept"] and len(record["passes"]) == 2, record["passes"]
    again = first["readout_again"]
    assert [t["readout"] for t in again["trials"]] == [0.9, 1.0, 1.1], again
    assert abs(again["readout"] - 1.0) <= 0.05, again


@pytest.mark.parametrize("peak, middle, expected", [(0.6, 0.5, 0.6), (0.63, 0.6, 0.63), (1.3, 0.95, 1.0),
                                                    (-1.0, 0.5, 0.4)])
def test_the_readout_tried_again_is_the_peak_of_three_shares(peak, middle, expected, monkeypatch):
    """`refine_readout` scores the readout it is given and ROLLING_REFINE_STEP either side (the
    sign kept: rows read bottom to top stay so), takes the peak of the parabola through the three
    shares, inside them and at most a whole frame interval; where the shares have no peak
    between them, the best of the three."""
    def fake_errors(*_):
        def errors(axis, readout):  # a share of 1 - (|readout| - peak)^2 within the inlier bound
            share = 1 - (abs(readout) - peak) ** 2 if peak > 0 else 1 - abs(readout)  # no peak: falling
            bound = reconstruction.heldout.INLIER_PX
            return np.where(np.arange(10_000) < share * 10_000, 0.0, 2 * bound)
        return errors

    monkeypatch.setattr(reconstruction, "_readout_errors", fake_errors)
    calls = []
    for sign in (1, -1):
        found, trials = reconstruction.refine_readout(None, None, None, None, None, None, "y", sign * middle,
                                                      lambda n=1: calls.append(n))
        assert found == pytest.approx(sign * expected, abs=0.011), (found, trials)
        assert [t["readout"] for t in trials] == pytest.approx([sign * (middle + d) for d in (-0.1, 0.0, 0.1)])
    assert len(calls) == 6


def test_the_trials_find_a_readout_of_a_third_of_the_frame_interval(monkeypatch):
    """`readout_trials` tries each direction at a quarter of the frame interval: a readout of 0.3
    (held-out share falling off faster past it, as measured on a rolled clip: 0.61 with none,
    0.83 at 0.25, 0.60 at 0.5) is found beyond the gate, where trials at a half scored below none
    and no magnitude was tried."""
    from types import SimpleNamespace

    n = 10_000
    held = SimpleNamespace(point=np.arange(n) // 5, count=n // 5)  # five observations a track

    def share_of(axis, readout):
        if axis != "y" or readout < 0:
            return 0.3
        return max(0.05, 0.85 - (2.5 if readout < 0.3 else 6.0) * (readout - 0.3) ** 2)

    def fake_errors(*_):
        order = np.random.default_rng(0).permutation(n)  # the same observations pass first in every trial
        bound = reconstruction.heldout.INLIER_PX
        return lambda axis, readout: np.where(order < share_of(axis, readout) * n, 0.0, 2 * bound)

    monkeypatch.setattr(reconstruction, "_readout_errors", fake_errors)
    (axis, readout), z, trials = reconstruction.readout_trials(SimpleNamespace(held_out=held), None, None, None, None,
                                                               None, lambda n=1: None)
    assert axis == "y" and 0.25 <= readout <= 0.35, (axis, readout, trials)
    assert z > reconstruction.ROLLING_TRIAL_Z
    assert share_of("y", 0.5) < share_of("y", 0.0)  # a half overshoots: the step that missed it


def test_a_global_shutter_clip_keeps_its_reconstruction(orbit_result):
    """The orbit (a global shutter): whether or not its turn is fast enough to try readouts, no
    reconstruction from undone observations replaces its own."""
    _, summary = orbit_result
    record = summary["refinement"]["rolling_shutter"]
    assert "undone" not in record and not any(p["kept"] for p in record.get("passes", [])), record
    assert "all_tracks_left_out" not in summary["refinement"]


def test_the_undone_shutter_is_kept_with_the_reconstruction_for_the_depth(rolled_result):
    """The rolled clip's reconstruction keeps what its observations were undone with, and moves a
    keyframe's pixels exactly as `rolling.unroll` does; a reconstruction without one moves nothing."""
    _, out = rolled_result
    rec = reconstruction.Reconstruction.load(out / "work" / "reconstruction")
    u = rec.unroll
    assert u is not None and u["axis"] == "y" and u["readout"] > 0
    assert np.asarray(u["velocity"]).shape == (len(rec.world_from_cam), 3)
    xy, frame = np.array([[10.0, 5.0], [100.0, 180.0]]), np.array([3, 3])
    np.testing.assert_array_equal(rec.unrolled(xy, frame), rolling.unroll(
        xy, frame, np.asarray(u["velocity"]), np.asarray(u["intrinsics"]), tuple(u["size"]), u["readout"], u["axis"]))
    assert np.abs(rec.unrolled(xy, frame) - xy).max() > 0.5  # the first and last rows move
    plain = reconstruction.Reconstruction(rec.world_from_cam, rec.intrinsics, rec.model_dir, rec.stats)
    np.testing.assert_array_equal(plain.unrolled(xy, frame), xy)


def test_a_frame_between_keyframes_turns_at_the_rate_of_its_gap(rolled_result):
    """`rolling.gap_velocity`: a frame between two keyframes turns as they do from one to the
    other, per frame interval (the keyframes' own velocities average their gaps either side: where
    they crowd a fast turn, the frames between slower ones would inherit it); beyond the ends, the
    first or last gap's. `Reconstruction.unrolled_between` moves a frame's pixels by it."""
    cameras = _turning([1.0, 1.0, 3.0, 3.0, 3.0, 3.0, 3.0])  # 1° a frame to frame 2, then 3°
    keyframes = [0, 2, 3, 6]
    world = cameras[keyframes]
    for index, rate in ((1, 1.0), (2.5, 3.0), (4, 3.0), (9, 3.0)):
        np.testing.assert_allclose(rolling.gap_velocity(world, keyframes, index), [0.0, np.radians(rate), 0.0],
                                   atol=1e-12)
    no_pose = world.copy()
    no_pose[3] = np.nan
    np.testing.assert_array_equal(rolling.gap_velocity(no_pose, keyframes, 4), np.zeros(3))
    _, out = rolled_result
    rec = reconstruction.Reconstruction.load(out / "work" / "reconstruction")
    indices = json.loads((out / "work" / "keyframes" / "keyframes.json").read_text())["indices"]
    xy, u = np.array([[10.0, 5.0], [100.0, 180.0]]), rec.unroll
    index = indices[3] + 0.5
    velocity = rolling.gap_velocity(rec.world_from_cam[[3, 4]], indices[3:5], index)
    moved = rec.unrolled_between(xy, index, [4, 3], indices)  # the neighbours in any order
    np.testing.assert_allclose(moved, rolling.unroll(
        xy, np.zeros(2, int), velocity[None], np.asarray(u["intrinsics"]), tuple(u["size"]), u["readout"], u["axis"]))
    assert np.abs(moved - xy).max() > 0.1


@pytest.mark.parametrize("only", ["features", "features+tracks"])
def test_a_pass_reruns_the_chosen_start_alone(only, orbit_result, tmp_path):
    """A rolling-shutter pass asks `run_starts` for one start (the one chosen before): that one
    is the only candidate and the choice, and no other start is computed (COLMAP's answer under
    `features+tracks` is run, being what it adjusts, but is no candidate)."""
    out, _ = orbit_result
    inputs = reconstruction.ReconstructionInputs.load(out / "work", intrinsics_known=False)
    options = reconstruction.ReconstructionOptions()
    prepared = reconstruction.prepare_tracks(inputs, options)
    stages: list[str] = []

    class Stages(Reporter):
        def stage(self, name, total=None):
            stages.append(name)
            return super().stage(name, total)

    starts = reconstruction.run_starts(prepared, inputs, options, tmp_path, Stages(), only=only)
    assert set(starts.results) == {only} and starts.chosen == only and starts.adjusted
    assert set(starts.stats["starts"]) == {only} and "global_mapper" not in starts.stats
    expected = ["global mapper (features)"] + (["bundle adjustment (features start)"] if only != "features" else [])
    assert stages == expected, stages


@pytest.mark.parametrize("found", [True, False])
def test_a_shutter_seen_in_colmap_s_answer_leaves_the_all_tracks_start_out(found, orbit_result, tmp_path):
    """With the intrinsics known, `run_starts` asks `rolled` about COLMAP's answer as it is,
    before adjusting it with all tracks; where a shutter is seen, that adjustment is not run on
    the rolled observations (and the record says why), else it runs as before."""
    out, _ = orbit_result
    inputs = reconstruction.ReconstructionInputs.load(out / "work", intrinsics_known=True)
    options = reconstruction.ReconstructionOptions()
    prepared = reconstruction.prepare_tracks(inputs, options)
    asked: list[str] = []

    def rolled(start, rec):
        asked.append(start)
        assert rec is not None
        return found

    starts = reconstruction.run_starts(prepared, inputs, options, tmp_path, Reporter(), rolled=rolled)
    assert asked == ["features"]
    assert ("features+tracks" in starts.results) is not found, set(starts.results)
    assert ("all_tracks_left_out" in starts.stats) is found
    if found:
        assert starts.chosen == "features" and set(starts.stats["starts"]) == {"features"}


def test_the_rolled_clip_looks_once_from_colmap_s_answer(rolled_result):
    """On the rolled clip the readout trials run once, from COLMAP's answer as it is; the readout
    brings more than ROLLING_LEAVE_OUT_GAIN of the held-out observations within the bound, so its
    adjustment with all tracks is not run on the rolled observations: the passes rerun COLMAP's
    answer from the undone ones."""
    _, out = rolled_result
    details = json.loads((out / "summary.json").read_text())["refinement"]
    record = details["rolling_shutter"]
    assert record["trials_from"] == "features" and record["trial_z"] > reconstruction.ROLLING_TRIAL_Z, record
    assert record["trial_gain"] >= reconstruction.ROLLING_LEAVE_OUT_GAIN, record
    assert "all_tracks_left_out" in details
    assert all(p["start"] == "features" for p in record["passes"]), record["passes"]
    with np.load(out / "work" / "reconstruction" / "candidates.npz") as cameras:
        assert cameras.files == ["features"], cameras.files


def test_every_frame_of_a_rolled_clip_is_registered_with_the_shutter_undone(rolled_result, tmp_path, monkeypatch):
    """`--frames all` on the rolled clip: with the keyframes' depth lifted along the rays the model
    sees them by and each frame's observations undone at its gap's rate, every frame is registered
    and its turn from its nearest keyframe is closer to the truth than with nothing undone
    (measured: a median error of 0.20° against 0.30°)."""
    import shutil

    clip, out = rolled_result
    given = json.loads((out / "summary.json").read_text())["settings"]["intrinsics"]
    seq_flags = {"resolution": 256, "intrinsics": tuple(given)}

    truth = read_trajectory(clip)

    def every_frame(name: str) -> tuple[dict, float]:
        again = tmp_path / name
        shutil.copytree(out, again, symlinks=True)
        summary = poses(clip / "frames", again, frames="all", resume=True, **seq_flags, **GEOMETRY_ONLY)
        assert "reconstruction" in summary["resumed_stages"]
        estimate, keyframes = read_trajectory(again), sorted(summary["keyframes"]["indices"])
        errors = []  # each frame's turn from its nearest keyframe against the true turn, degrees
        for i in set(estimate) - set(keyframes):
            j = min(keyframes, key=lambda k: abs(k - i))
            turn = np.linalg.inv(estimate[j]) @ estimate[i] @ np.linalg.inv(np.linalg.inv(truth[j]) @ truth[i])
            errors.append(rotation_angle_deg(turn[:3, :3]))
        return summary["frames"], float(np.median(errors))

    undone, undone_deg = every_frame("undone")
    monkeypatch.setattr(reconstruction.Reconstruction, "unrolled", lambda self, xy, frame: np.asarray(xy, float))
    monkeypatch.setattr(reconstruction.Reconstruction, "unrolled_between", lambda self, xy, *_: np.asarray(xy, float))
    plain, plain_deg = every_frame("plain")
    assert not undone["left_out"] and undone["registered"] == undone["requested"]
    assert undone_deg < 0.8 * plain_deg, (undone_deg, plain_deg)
