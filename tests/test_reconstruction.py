"""Poses that hold on hard video: a cut, a full orbit that must close, a lens with radial
distortion, square pixels, and a verdict that never calls a broken run good."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pycolmap
import pytest

from flowcam_cli import colmap, heldout, reconstruction
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.reconstruction import ReconstructionOptions
from flowcam_cli.training import synthetic

from conftest import GEOMETRY_ONLY, QUICK, known_intrinsics, poses, write_video


def test_a_cut_is_reconnected_in_one_model(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=44, width=192, height=144, seed=12, motion_scale=1.5)
    kept = [i for i in range(44) if not 18 <= i < 28]  # ten frames cut out: a jump the flow cannot follow
    path = write_video(tmp_path / "cut.mp4", [seq.images[i] for i in kept], fps=15.0)
    out = tmp_path / "out"
    summary = poses(path, out, intrinsics=known_intrinsics(seq), resolution=192, **GEOMETRY_ONLY)
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == summary["frames_total"]
    assert not (out / "sparse" / "1").exists()
    truth = {n: seq.world_from_cam[i] for n, i in enumerate(kept)}
    metrics = evaluate_trajectory(read_trajectory(out), truth)
    assert metrics["ate_pct_path"] < 1.0, metrics["ate_pct_path"]  # measured: 0.11 %
    assert summary["verdict"]["overall"] in ("good", "weak")


def test_two_unrelated_shots_become_two_models(tmp_path):
    """An orbit in one scene, then a cut to a forward walk in another: nothing joins them, so
    they are written as sparse/0 and sparse/1, each right in its own frame, and the run says so
    (weak, never good). Before, the few flow pixels that passed the consistency test across the
    cut glued the two into one model called good. No track joins the shots, so the network's
    start, which could only join what tracks join, is not run."""
    a = synthetic.render_sequence("orbit", "room", n_frames=30, width=192, height=144, seed=12, motion_scale=1.5)
    b = synthetic.render_sequence("forward", "ground", n_frames=30, width=192, height=144, seed=3)
    path = write_video(tmp_path / "two.mp4", list(a.images) + list(b.images), fps=15.0)
    out = tmp_path / "out"
    summary = poses(path, out, intrinsics=known_intrinsics(a), resolution=96, **GEOMETRY_ONLY)
    assert summary["verdict"]["overall"] == "weak"
    assert any("came apart into 2 pieces" in w for w in summary["warnings"])
    refinement = summary["refinement"]  # no track crosses the cut: the network's start could not join the pieces
    assert refinement["pieces_no_track_joins"] == 2 and list(refinement["starts"]) == ["global"]
    models = summary["models"]
    assert [m["folder"] for m in models] == ["sparse/0", "sparse/1"] and not (out / "sparse" / "2").exists()
    truth = {i: (a.world_from_cam[i] if i < 30 else b.world_from_cam[i - 30]) for i in range(60)}
    for n, model in enumerate(models):
        frames = model["frames"]
        assert all(f < 30 for f in frames) or all(f >= 30 for f in frames), frames  # one shot each
        cameras = colmap.read_world_from_cam(out / "sparse" / str(n))
        assert sorted(cameras) == frames
        metrics = evaluate_trajectory(cameras, {f: truth[f] for f in frames})
        assert metrics["ate_pct_path"] < 2.0, (n, metrics["ate_pct_path"])  # measured: 0.1 % and 0.8 %
        rec = pycolmap.Reconstruction(str(out / "sparse" / str(n)))
        assert rec.num_points3D() > 100 and rec.compute_mean_reprojection_error() < 1.5
    assert summary["frames_registered"] == models[0]["keyframes"] < summary["frames_total"]
    transforms = json.loads((out / "transforms.json").read_text())
    assert len(transforms["frames"]) == models[0]["keyframes"]  # nerfstudio gets sparse/0, one frame
    assert sorted(read_trajectory(out)) == models[0]["frames"]
    from flowcam_cli.commands.render import scene_cameras
    from flowcam_cli.summary import Summary

    _, piece, _ = scene_cameras(out, Summary.from_dict(summary))  # render's camera path follows sparse/0
    assert [summary["keyframes"]["indices"][k] for k in piece] == models[0]["frames"]


def _full_orbit(frames: int = 72, width: int = 160, height: int = 120):
    """A camera circling the room's centre once, looking in: the last frame meets the first."""
    scene = synthetic.make_scene("room", seed=5)
    intrinsics = synthetic.intrinsics_from_fov(width, height, 60.0)
    centre, radius = np.array([0.0, -1.0, 0.0]), 2.2
    cameras = []
    for t in np.linspace(0, 2 * math.pi, frames, endpoint=False):
        eye = centre + radius * np.array([math.sin(t), 0.0, math.cos(t)])
        forward = -np.array([math.sin(t), 0.0, math.cos(t)])  # looking in, at the objects in the middle
        x = np.cross([0.0, -1.0, 0.0], forward)
        x /= np.linalg.norm(x)
        y = np.cross(forward, x)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, forward, eye
        cameras.append(m)
    world = np.stack(cameras)
    images, _ = synthetic.render_views(scene, world, intrinsics, width, height)
    return images, world, intrinsics


def test_a_full_orbit_closes_its_loop(tmp_path):
    images, world, intrinsics = _full_orbit()
    path = write_video(tmp_path / "orbit360.mp4", list(images), fps=15.0)
    truth = dict(enumerate(world))
    k = (intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2])
    closed = poses(path, tmp_path / "closed", intrinsics=k, stride=4, resolution=120, **GEOMETRY_ONLY)
    assert closed["matches"]["verified_far_pairs"] > 0  # end-to-start pairs were found and verified
    poses(path, tmp_path / "chained", intrinsics=k, stride=4, init="network", feature_matches=False, resolution=120,
          depth_method="network", **GEOMETRY_ONLY)
    end_closed = _end_error(tmp_path / "closed", truth)
    end_chained = _end_error(tmp_path / "chained", truth)
    assert end_closed * 5 <= end_chained, (end_closed, end_chained)


def _end_error(out, truth) -> float:
    """Error of the last camera relative to the first, after aligning the estimate to the truth
    on the first few cameras only (what drift leaves at the end of the loop), over the path."""
    estimate = read_trajectory(out)
    keys = sorted(estimate)
    head = {k: estimate[k] for k in keys[:6]}
    from flowcam_cli.evaluation import _umeyama

    src = np.stack([head[k][:3, 3] for k in head])
    dst = np.stack([truth[k][:3, 3] for k in head])
    s, r, t = _umeyama(src, dst)
    last = s * r @ estimate[keys[-1]][:3, 3] + t
    path = sum(np.linalg.norm(truth[b][:3, 3] - truth[a][:3, 3]) for a, b in zip(keys[:-1], keys[1:]))
    return float(np.linalg.norm(last - truth[keys[-1]][:3, 3]) / path)


def _distort(images: np.ndarray, intrinsics: np.ndarray, k1: float) -> list[np.ndarray]:
    """Images as a SIMPLE_RADIAL lens with coefficient k1 would see them."""
    height, width = images.shape[1:3]
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=width, height=height,
                             params=[intrinsics[0, 0], intrinsics[0, 2], intrinsics[1, 2], k1])
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
    normalized = camera.cam_from_img(pixels)  # where each distorted pixel looks
    source = normalized * intrinsics[0, 0] + intrinsics[:2, 2]  # the pinhole pixel showing that
    map_x = (source[:, 0] - 0.5).reshape(height, width).astype(np.float32)
    map_y = (source[:, 1] - 0.5).reshape(height, width).astype(np.float32)
    return [cv2.remap(im, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT) for im in images]


@pytest.mark.parametrize("known, model, frames, size", [(False, "auto", 40, (256, 192)),
                                                        (True, "simple_radial", 24, (160, 120)),
                                                        (True, "auto", 24, (160, 120))],
                         ids=["intrinsics unknown", "nominal intrinsics, k1 asked for", "nominal intrinsics"])
def test_radial_distortion_is_recovered(tmp_path, known, model, frames, size):
    """(With the intrinsics known, the distortion alone is refined: a smaller clip does. By
    default, camera model auto, the feature tracks alone estimate k1 and k2 and they are kept
    because they lie far from 0: `test_a_lens_without_distortion_keeps_the_given_pinhole` is the
    other side.)"""
    seq = synthetic.render_sequence("orbit", "room", n_frames=frames, width=size[0], height=size[1], seed=14,
                                    motion_scale=1.5)
    k1 = -0.12
    path = write_video(tmp_path / "lens.mp4", _distort(seq.images, seq.intrinsics, k1), fps=15.0)
    k = seq.intrinsics
    flags = {"intrinsics": (k[0, 0], k[1, 1], k[0, 2], k[1, 2]), "camera_model": model} if known else {}
    summary = poses(path, tmp_path / "out", resolution=size[0], **flags, **GEOMETRY_ONLY)
    camera = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0")).cameras[1]
    assert camera.model.name == ("RADIAL" if known and model == "auto" else "SIMPLE_RADIAL")
    assert camera.params[3] == pytest.approx(k1, abs=0.03)  # measured: within 0.01
    if known:  # the given intrinsics are held, only the distortion is refined beside them
        assert camera.params[:3] == pytest.approx([k[0, 0], k[0, 2], k[1, 2]], rel=1e-9)
        if model == "auto":  # from the feature tracks alone, held while all tracks adjust
            test = summary["refinement"]["distortion"]["distortion_test"]
            assert test["kept"] and test["mahalanobis2"] >= 11.8 and test["moves_px"] > 2  # pixels, not a tenth
            assert list(camera.params[3:]) == pytest.approx([test["k1"], test["k2"]], rel=1e-12)
    else:  # the feature tracks' adjustment found the distortion significant and kept it
        assert camera.params[0] == pytest.approx(seq.intrinsics[0, 0], rel=0.05)
        assert summary["refinement"]["calibration"]["distortion_test"]["kept"]
    transforms = json.loads((tmp_path / "out" / "transforms.json").read_text())
    assert transforms["k1"] == pytest.approx(camera.params[3])


def test_a_lens_without_distortion_keeps_the_given_pinhole(tmp_path):
    """Known intrinsics, camera model auto: the feature tracks' k1 and k2 beside them lie within
    the test's bound of 0 on a distortion-free lens, so the intrinsics stand as given, a PINHOLE
    camera; fx and fy apart by more than SQUARE_PIXELS are not tested (one focal length would
    move them)."""
    from flowcam_cli.adjustment import SQUARE_PIXELS, square_pixels

    seq = synthetic.render_sequence("orbit", "room", n_frames=24, width=160, height=120, seed=14, motion_scale=1.5)
    path = write_video(tmp_path / "lens.mp4", list(seq.images), fps=15.0)
    k = seq.intrinsics
    summary = poses(path, tmp_path / "out", resolution=160, intrinsics=(k[0, 0], k[1, 1], k[0, 2], k[1, 2]),
                    **GEOMETRY_ONLY)
    camera = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0")).cameras[1]
    test = summary["refinement"]["distortion"]["distortion_test"]
    assert not test["kept"] and test["mahalanobis2"] < 11.9
    assert camera.model.name == "PINHOLE" and list(camera.params) == pytest.approx([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
    assert square_pixels(k) and not square_pixels(k * np.diag([1 + 2 * SQUARE_PIXELS, 1, 1]))


def test_square_pixels_keep_fx_equal_fy(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=16, width=256, height=144, seed=15, motion_scale=1.5)
    path = write_video(tmp_path / "wide.mp4", list(seq.images), fps=15.0)
    summary = poses(path, tmp_path / "out", resolution=100, **GEOMETRY_ONLY)  # 100x56: not exact 16:9
    camera = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0")).cameras[1]
    fx, fy = camera.focal_length_x, camera.focal_length_y
    assert fx == pytest.approx(fy, rel=1e-9)
    assert summary["intrinsics_written"]["fx"] == pytest.approx(summary["intrinsics_written"]["fy"], rel=1e-9)


def test_the_focal_length_comes_from_the_feature_tracks_and_is_held(orbit_result, orbit_sequence, tmp_path):
    """Unknown intrinsics, by default: chained flow pulls the focal length short, so the feature
    tracks alone set it and the adjustment of all tracks holds it; a lens without distortion
    keeps k1 at 0 (the data do not support it); where the feature tracks cannot set it, all
    tracks refine it, and summary.json says which. A camera the feature tracks settle needs no
    other start to check it (COLMAP's own answer, as it is and adjusted, is all `auto` runs); one
    they do not set brings the mapper over flow and features back."""
    out, summary = orbit_result
    seq, _ = orbit_sequence
    ref = summary["refinement"]
    assert ref["focal_source"].startswith("feature tracks")
    assert set(ref["starts"]) == {"features", "features+tracks"} and ref["focal_uncertainty"]["focal_std_pct"] < 2
    assert ref["camera"]["fx"] == pytest.approx(ref["calibration"]["camera"]["fx"], rel=1e-12)  # held
    assert ref["focal_uncertainty"] == ref["calibration"]["focal_uncertainty"]
    test = ref["calibration"]["distortion_test"]
    assert not test["kept"] and (test["k1_std"] is None or abs(test["k1"]) < 3 * test["k1_std"])
    assert ref["camera"]["k1"] == 0.0 and summary["intrinsics_written"]["k1"] == 0.0  # held at 0, not refined
    error = summary["intrinsics_written"]["fx"] / seq.intrinsics[0, 0] - 1
    assert abs(error) < 0.03  # measured: +0.6 %

    # where the feature tracks cannot set it (here: made to ask for more points than there are),
    # all tracks refine it: the reconstruction stage again on the same stages
    from flowcam_cli.progress import Reporter

    inputs = reconstruction.ReconstructionInputs.load(out / "work", intrinsics_known=False)
    (tmp_path / "again").mkdir()
    again = reconstruction.reconstruct(inputs, reconstruction.ReconstructionOptions(min_calibration_points=10**9),
                                       tmp_path / "again", Reporter()).stats
    assert again.focal_source.startswith("all tracks (the feature tracks alone gave no usable adjustment")
    assert "global" in again.details["starts"]
    assert again.camera["fx"] != pytest.approx(again.details["calibration"]["camera"]["fx"], rel=1e-6)
    assert again.focal_std_pct > 0


class _Counting:
    """A reporter that keeps each stage's total and what advanced it."""

    def __init__(self):
        self.stages: dict[str, list] = {}

    def stage(self, name, total=None):
        import contextlib

        counts = self.stages.setdefault(name, [total, 0])

        @contextlib.contextmanager
        def context():
            def advance(n=1):
                counts[1] += n
            yield advance
        return context()

    def warn(self, message):
        pass


@pytest.mark.parametrize("known", [False, True])
def test_the_focal_length_from_colmaps_answer_is_one_pass_and_every_adjustment_bar_ends_full(
        known, orbit_result, small_result, tmp_path, monkeypatch):
    """COLMAP's answer has its camera adjusted already: the feature tracks' fit of an unknown focal
    length from it (and the fit again without k1) is one adjustment pass, the adjustment of all
    tracks three. Whatever passes run, every adjustment's progress ends at its total."""
    out = small_result if known else orbit_result[0]
    inputs = reconstruction.ReconstructionInputs.load(out / "work", intrinsics_known=known)
    passes: list[bool] = []
    original = colmap.bundle_adjust
    monkeypatch.setattr(colmap, "bundle_adjust", lambda rec, **k: passes.append(k["refine_focal"]) or original(rec, **k))
    reporter = _Counting()
    (tmp_path / "again").mkdir()
    stats = reconstruction.reconstruct(inputs, ReconstructionOptions(rolling_shutter="off"), tmp_path / "again",
                                       reporter).stats
    adjustments = {name: counts for name, counts in reporter.stages.items() if name.startswith("bundle adjustment")}
    assert adjustments and all(total == done for total, done in adjustments.values()), adjustments
    if not known:
        assert not stats.details["calibration"]["distortion_test"]["kept"]  # so the focal length is fitted twice
        assert passes == [True, True, False, False, False]  # one pass each, then three with the camera held
        assert stats.details["calibration"]["passes"] == 1


def test_a_mappers_camera_that_one_pass_moves_far_gets_all_three(orbit_result, tmp_path, monkeypatch):
    """Where COLMAP's answer comes with a camera far off (here: its focal length made 10 % long),
    the one pass moves the focal length beyond START_SIGMAS of its uncertainty, and the fit runs
    again with all three passes from there: the focal length ends where it does from a good start."""
    from flowcam_cli import adjustment

    out, summary = orbit_result
    original = reconstruction.features_start

    def far_off(*args, **kwargs):
        world, camera, report = original(*args, **kwargs)
        camera = colmap.copy_camera(camera)
        params = list(camera.params)
        for i in camera.focal_length_idxs():
            params[i] *= 1.1
        camera.params = params
        return world, camera, report

    monkeypatch.setattr(reconstruction, "features_start", far_off)
    inputs = reconstruction.ReconstructionInputs.load(out / "work", intrinsics_known=False)
    (tmp_path / "again").mkdir()
    stats = reconstruction.reconstruct(inputs, ReconstructionOptions(), tmp_path / "again", _Counting()).stats
    calibration = stats.details["calibration"]
    assert calibration["passes"] == 3
    assert calibration["one_pass_moved_focal_px"] > adjustment.START_SIGMAS * calibration["focal_uncertainty"][
        "focal_std_px"]
    assert stats.camera["fx"] == pytest.approx(summary["refinement"]["camera"]["fx"], rel=0.005)


def test_every_start_is_scored_on_held_out_tracks_and_the_rule_can_choose_by_them(small_clip, tmp_path):
    """`init="all"` runs every start — the global mapper over flow and features, COLMAP's own
    answer over the feature matches alone (as it is, and adjusted with the flow tracks), the
    network's — and, with held-out feature tracks, scores each on them; `choose="held_out"`
    takes the first start (all tracks adjusted first) within the score's noise of the best. Each
    start's cameras are kept for measuring."""
    summary = poses(small_clip, tmp_path / "out", **{**QUICK, "resolution": 128}, init="all", held_out_share=0.2,
                    choose="held_out")  # (at 64 px too few SIFT features for COLMAP to place every keyframe)
    ref = summary["refinement"]
    assert set(ref["starts"]) == {"global", "features", "features+tracks", "network"}
    assert ref["held_out_tracks"] > 0 and ref["features_mapper"]["registered"] == summary["frames_total"]
    scores = {name: start["held_out"] for name, start in ref["starts"].items()}
    assert all(s["observations"] > 0 and 0 < s["within_px_share"] <= 1 for s in scores.values())
    best = max(scores, key=lambda n: (round(scores[n]["within_px_share"], 3), -scores[n]["median_px"]))
    choice = ref["choice"]
    assert choice["rule"] == "held_out" and choice["by_held_out"] == ref["start"] and choice["best_score"] == best
    z = choice["z_against_best"]
    assert z[best] == 0 and z[ref["start"]] > -heldout.SIGNIFICANT_Z
    order = ["features+tracks", "global", "network", "features"]  # PREFERENCE, then the start kept as it is
    assert all(z[name] <= -heldout.SIGNIFICANT_Z for name in order[:order.index(ref["start"])])
    with np.load(tmp_path / "out" / "work" / "reconstruction" / "candidates.npz") as cameras:
        assert sorted(cameras.files) == sorted(n.replace("+", "_plus_") for n in scores)
        assert all(cameras[f].shape == (summary["frames_total"], 4, 4) for f in cameras.files)
    default = ReconstructionOptions()
    assert default.held_out_share > 0 and default.choose == "held_out" and default.init == "auto" and default.anchor


def test_auto_starts_from_colmaps_own_answer_and_keeps_it_unless_the_flow_tracks_score_better(small_clip, tmp_path):
    """With the intrinsics given and COLMAP's global mapper over the feature matches placing every
    keyframe in one model, `auto` runs that one start — as it is and adjusted with all tracks —
    and neither the mapper over flow and features nor the network's start; the chosen one is
    never worse on the held-out tracks than COLMAP's own answer beyond the score's noise."""
    summary = poses(small_clip, tmp_path / "out", **{**QUICK, "resolution": 128})
    ref = summary["refinement"]
    assert set(ref["starts"]) == {"features", "features+tracks"} and "global_mapper" not in ref
    held = {name: start["held_out"] for name, start in ref["starts"].items()}
    assert ref["choice"]["rule"] == "held_out" and ref["start"] == ref["choice"]["by_held_out"]
    assert ref["choice"]["z_against_best"][ref["start"]] > -heldout.SIGNIFICANT_Z
    assert ref["start"] == "features+tracks" or heldout.better(held["features"], held["features+tracks"])
    assert all(s.startswith("COLMAP's global mapper over the feature matches") for s in summary["pose_source"].values())
    before = poses(small_clip, tmp_path / "before", **{**QUICK, "resolution": 128}, anchor=False, held_out_share=0.0,
                   choose="observations")["refinement"]  # as before: the mapper over flow and features first
    assert "global" in before["starts"] and "features" not in before["starts"] and before["choice"]["rule"] == "observations"


def test_the_network_start_is_re_localised_across_broken_flow_only_when_a_start_needs_it(small_result):
    """A broken keyframe pair: the tracks the adjustments see are the flow tracks cut there and
    the feature tracks, nothing added (the PnP matches that re-localise the network's start are
    verified feature matches, already in the feature tracks); the re-localisation runs the first
    time a start asks for the network's cameras, places the keyframes after the break and says so."""
    from dataclasses import replace

    inputs = reconstruction.ReconstructionInputs.load(small_result / "work", intrinsics_known=True)
    broken = replace(inputs, broken=[5])
    prepared = reconstruction.prepare_tracks(broken, ReconstructionOptions())
    assert prepared.stats["broken_pairs"] == 1 and "bridges" not in prepared.stats
    from flowcam_cli.adjustment import MAX_TRACK_OBSERVATIONS, merge_tracks, thin_tracks

    expected = merge_tracks([thin_tracks(t, MAX_TRACK_OBSERVATIONS) for t in (prepared.flow_tracks,
                                                                              prepared.features.tracks)])
    assert np.array_equal(prepared.all_tracks.xy, expected.xy) and prepared.all_tracks.count == expected.count
    assert np.array_equal(prepared.world_from_cam, inputs.world_from_cam)
    world = reconstruction.bridged(prepared, broken)
    (entry,) = prepared.stats["bridges"]
    assert entry["pair"] == [5, 6] and entry["bridged"] and entry["candidates"] > 0
    assert np.allclose(world[:6], inputs.world_from_cam[:6]) and not np.allclose(world[6:], inputs.world_from_cam[6:])
    assert prepared.pose_source[6].startswith("re-localised by PnP") and prepared.unbridged == []
    assert any("re-localised" in w for w in prepared.warnings)
    assert reconstruction.bridged(prepared, broken) is world  # once
