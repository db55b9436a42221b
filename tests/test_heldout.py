"""The held-out signal: feature tracks kept out of every adjustment, triangulated and reprojected
under a candidate's cameras. Right cameras reproject them to the pixel; a wrong baseline
(scale drift) or a camera not placed does not."""

from __future__ import annotations

import numpy as np

from flowcam_cli import heldout
from flowcam_cli.matching import FeatureMatches, feature_tracks, track_nodes
from flowcam_cli.tracks import Tracks


def _scene(rng, frames: int = 5, points: int = 60):
    """Cameras moving sideways over random points, and every point's exact pixels in each."""
    k = np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]])
    world = np.repeat(np.eye(4)[None], frames, 0)
    world[:, 0, 3] = 0.3 * np.arange(frames)
    xyz = rng.uniform([-2, -1.5, 5], [2, 1.5, 9], (points, 3))
    local = xyz[None] - world[:, None, :3, 3]
    pixels = (local @ k.T)[..., :2] / local[..., 2:]
    tracks = Tracks(np.repeat(np.arange(points), frames), np.tile(np.arange(frames), points),
                    pixels.transpose(1, 0, 2).reshape(-1, 2), points)
    return world, k, tracks


def _tilted(world: np.ndarray, degrees: float, first: int = 3) -> np.ndarray:
    """The cameras from `first` on tilted by `degrees` about their x axis (across the epipolar
    lines of a sideways path: a turn about y would move the image along them, which a
    triangulation absorbs as depth)."""
    import cv2

    out = world.copy()
    out[first:, :3, :3] = out[first:, :3, :3] @ cv2.Rodrigues(np.array([np.radians(degrees), 0.0, 0.0]))[0]
    return out


def test_right_cameras_reproject_the_held_out_tracks_and_wrong_ones_do_not():
    world, k, tracks = _scene(np.random.default_rng(0))
    assert np.nanmax(heldout.reprojection_px(world, k, tracks)) < 1e-6
    error = heldout.reprojection_px(_tilted(world, 2.0), k, tracks)  # two cameras tilted 2° (7 px at 200 px)
    assert np.median(error) > heldout.INLIER_PX
    missing = world.copy()
    missing[4] = np.nan  # a keyframe the candidate did not place
    error = heldout.reprojection_px(missing, k, tracks)
    assert np.isinf(error[tracks.frame == 4]).all() and np.isfinite(error[tracks.frame != 4]).all()


def test_drift_along_a_straight_path_is_hardly_seen():
    """The signal's blind spot, pinned: along a straight path the rays of every view of a point
    stay in one epipolar plane, so a baseline 15 % too long moves the held-out tracks by well
    under the 2 px bound (what the dev sequences show: benchmarks/README.md, "Which start")."""
    world, k, tracks = _scene(np.random.default_rng(0))
    drifted = world.copy()
    drifted[3:, 0, 3] *= 1.15
    error = heldout.reprojection_px(drifted, k, tracks)
    assert 1e-3 < np.median(error) < heldout.INLIER_PX


def test_the_score_ranks_the_right_cameras_first():
    import pycolmap

    world, k, tracks = _scene(np.random.default_rng(1))
    camera = pycolmap.Camera(model="PINHOLE", width=320, height=240, params=[200.0, 200.0, 160.0, 120.0])
    right = heldout.score(world, camera, tracks)
    wrong = heldout.score(_tilted(world, 2.0), camera, tracks)
    assert right["within_px_share"] == 1.0 and right["scored"] == right["observations"] == len(tracks.point)
    assert heldout.better(right, wrong) and not heldout.better(wrong, right)
    assert heldout.score(world, camera, heldout.empty()) is None and heldout.better(right, None)


def test_held_out_tracks_leave_the_matches_the_adjustment_and_mapper_see():
    """Every third-view-or-longer track a fixed hash picks is held out: its matches leave every
    verified pair, so no held-out observation is in the kept tracks; the same ones each time."""
    rng = np.random.default_rng(2)
    frames, per = 6, 400
    keypoints = [rng.uniform(0, 300, (per, 2)).astype(np.float32) for _ in range(frames)]
    pairs = [(a, b) for a in range(frames) for b in range(a + 1, min(frames, a + 3))]
    matches = [np.stack([np.arange(per), np.arange(per)], 1) for _ in pairs]  # keypoint i is point i everywhere
    features = FeatureMatches(keypoints, pairs, matches, feature_tracks(keypoints, pairs, matches), {})
    kept, held = heldout.split(features, 0.25)
    assert 0.15 < held.count / features.tracks.count < 0.35 and (held.lengths() >= heldout.MIN_VIEWS).all()
    _, nodes = track_nodes(keypoints, pairs, matches)
    held_points = {int(p) for p in np.unique(nodes[np.isin(features.tracks.point,
                                                            np.flatnonzero(heldout._chosen(features.tracks.count,
                                                                                           0.25)))] % per)}
    for m in kept.matches:
        assert not set(m[:, 0].tolist()) & held_points
    assert kept.tracks.count + held.count == features.tracks.count
    again, held_again = heldout.split(features, 0.25)
    assert np.array_equal(held.xy, held_again.xy)
    untouched, none = heldout.split(features, 0.0)
    assert untouched is features and none.count == 0


def test_the_choice_goes_by_the_held_out_score_and_falls_back_to_preference_without_one():
    """By the held-out score where there is one; without (nothing held out), the first candidate
    in the order of preference, not the one that keeps the most observations (issue 29)."""
    figures = {"a": {"observations_kept": 900, "reprojection_error_px_after": 0.5},
               "b": {"observations_kept": 700, "reprojection_error_px_after": 0.4}}
    good = {"within_px_share": 0.95, "median_px": 0.2}
    worse = {"within_px_share": 0.80, "median_px": 0.2}
    tied_sharper = {"within_px_share": 0.9505, "median_px": 0.1}  # the same share to within 1e-3: the median decides
    chosen, record = heldout.choose({"a": (figures["a"], worse), "b": (figures["b"], good)}, "held_out")
    assert chosen == "b" and record == {"rule": "held_out", "by_held_out": "b", "by_observations": "a"}
    assert heldout.choose({"a": (figures["a"], good), "b": (figures["b"], tied_sharper)}, "held_out")[0] == "b"
    assert heldout.choose({"a": (figures["a"], worse), "b": (figures["b"], good)}, "observations")[0] == "a"
    chosen, record = heldout.choose({"b": (figures["b"], None), "a": (figures["a"], None)}, "held_out")
    assert chosen == "b" and record["rule"] == "preference" and record["by_observations"] == "a"
    assert heldout.choose({"b": (figures["b"], None), "a": (figures["a"], None)}, "observations")[0] == "a"


def test_paired_z_counts_a_track_as_one_unit_and_is_zero_where_candidates_agree():
    """The paired difference's standard error treats each held-out track as one unit: a
    difference on every observation of a few tracks is weaker evidence than the same number of
    observations spread over many tracks."""
    point = np.repeat(np.arange(100), 10)  # 100 tracks of 10 observations
    held = Tracks(point, np.tile(np.arange(10), 100), np.zeros((1000, 2)), 100)
    good = np.full(1000, 0.5)
    assert heldout.paired_z(good, good, held) == 0.0
    few_tracks = good.copy()
    few_tracks[:50] = 5.0  # five whole tracks beyond INLIER_PX
    spread = good.copy()
    spread[::20] = 5.0  # the same 50 observations, one in every second track
    z_few, z_spread = heldout.paired_z(few_tracks, good, held), heldout.paired_z(spread, good, held)
    assert z_few < 0 and z_spread < 0 and abs(z_spread) > 2 * abs(z_few)
    assert heldout.paired_z(good, spread, held) == -z_spread
    assert heldout.paired_z(np.full(1000, np.inf), good, held) == -np.inf  # every track lost


def test_the_choice_takes_the_preferred_candidate_unless_another_is_better_beyond_the_noise():
    """Candidates in the order of preference: the first is kept where the best score beats it by
    less than SIGNIFICANT_Z standard errors (chance), and given up where it loses clearly."""
    point = np.repeat(np.arange(200), 5)
    held = Tracks(point, np.tile(np.arange(5), 200), np.zeros((1000, 2)), 200)
    figures = {"observations_kept": 900, "reprojection_error_px_after": 0.5}
    best = np.full(1000, 0.5)
    by_chance, clearly = best.copy(), best.copy()
    by_chance[[0, 7, 400]] = 5.0  # three observations in three tracks
    clearly[::5] = 5.0  # one observation in every track
    for preferred, expected in ((by_chance, "preferred"), (clearly, "best")):
        errors = {"preferred": preferred, "best": best}
        candidates = {name: (figures, heldout.score(None, None, held, e)) for name, e in errors.items()}
        assert heldout.better(candidates["best"][1], candidates["preferred"][1])
        chosen, record = heldout.choose(candidates, "held_out", errors, held)
        assert chosen == expected == record["by_held_out"] and record["best_score"] == "best"
        assert record["z_against_best"]["best"] == 0.0
        assert (record["z_against_best"]["preferred"] > -heldout.SIGNIFICANT_Z) == (expected == "preferred")
    assert heldout.choose(candidates, "held_out")[0] == "best"  # without the errors: the best score
