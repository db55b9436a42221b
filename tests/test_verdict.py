"""The verdicts on the poses and on the depth: never good for an impossible focal length or
unadjusted poses, weak where the motion does not determine the focal length; the network's
disagreement (its poses, its depth, its focal sweep) is a note that lowers neither, and the depth is weak where an unreliable network
fills most of it."""

from __future__ import annotations

import numpy as np

from flowcam_cli import colmap, verdict
from flowcam_cli.errors import GeometryError
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.model import FlowCamModel, ModelConfig, save_checkpoint
from flowcam_cli.training import synthetic

from conftest import known_intrinsics, noisy_scene, poses, write_video


def test_a_focal_length_the_motion_does_not_determine_is_called_weak():
    """Straight-ahead motion hardly constrains the focal length (its covariance says so): the
    verdict is weak and says why; a sideways, turning camera with the same noise is not; with
    known intrinsics (no focal estimated) the check does not apply."""
    reasons = {}
    for name, motion in {"sideways": {}, "ahead": {"sideways": 0.0, "turn_deg": 0.0}}.items():
        rec = noisy_scene(np.random.default_rng(5), 0.2, **motion)
        colmap.bundle_adjust(rec, refine_focal=True, loss_scale_px=10.0, max_iterations=50)
        world, k, _, _ = colmap.read_model(rec, 8)
        for prior in (k[0, 0], None):
            stats = {"mode": "ba", "rms_px": 0.2, "focal_uncertainty": colmap.focal_uncertainty(rec, refine_extra=False)}
            result = verdict.assess(stats, rec, world, k, world, (320, 240), focal_prior=prior,
                                    indices=list(range(8)), weak=[], static=False)
            reasons[name, prior is None] = [c["reason"] for c in result.checks]
    undetermined = "determines the focal length only"
    assert any(undetermined in r for r in reasons["ahead", False]), reasons
    assert not any(undetermined in r for r in reasons["sideways", False] + reasons["ahead", True]), reasons


def test_a_focal_sweep_far_from_the_adjusted_focal_length_is_a_note_on_the_network():
    """The network's focal sweep 50 % off a focal length the motion determines well: a note
    that names the sweep, and the poses stay good (the sweep is the network's, not evidence
    about the adjusted cameras); within MAX_FOCAL_CHANGE there is no note."""
    rec = noisy_scene(np.random.default_rng(5), 0.2)
    colmap.bundle_adjust(rec, refine_focal=True, loss_scale_px=10.0, max_iterations=50)
    world, k, _, _ = colmap.read_model(rec, 8)
    stats = {"mode": "ba", "rms_px": 0.2, "focal_uncertainty": colmap.focal_uncertainty(rec, refine_extra=False)}
    common = dict(indices=list(range(8)), weak=[], static=False)
    far = verdict.assess(stats, rec, world, k, world, (320, 240), focal_prior=k[0, 0] / 1.5, **common)
    near = verdict.assess(stats, rec, world, k, world, (320, 240), focal_prior=k[0, 0] * 1.1, **common)
    assert far.overall == "good" and near.overall == "good", (far.checks, near.checks)
    assert any("+50 %" in note and "focal sweep" in note for note in far.notes), far.notes
    assert not any("focal sweep" in note for note in near.notes), near.notes


def test_an_untrained_networks_disagreement_is_a_note_that_lowers_neither_verdict(tmp_path):
    """With an untrained checkpoint the global mapper still finds the poses: the network's
    disagreement is reported as a note, no check of the poses names it, and the depth, filled
    in by that network where geometry measured nothing, says so."""
    seq = synthetic.render_sequence("orbit", "room", n_frames=20, width=128, height=96, seed=16, motion_scale=1.5)
    path = write_video(tmp_path / "clip.mp4", list(seq.images), fps=15.0)
    checkpoint = tmp_path / "untrained.pt"
    save_checkpoint(checkpoint, FlowCamModel(ModelConfig()), metadata={"train_config": {"width": 128, "height": 96}})
    out = tmp_path / "out"
    summary = poses(path, out, model=checkpoint, resolution=96, intrinsics=known_intrinsics(seq))
    notes, checks = summary["verdict"]["notes"], summary["verdict"]["checks"]
    assert any("network" in note for note in notes), summary["verdict"]
    assert not any("network" in check["reason"] for check in checks), checks
    truth = {n: seq.world_from_cam[i] for n, i in enumerate(summary["keyframes"]["indices"])}
    ate = evaluate_trajectory(read_trajectory(out), truth)["ate_pct_path"]
    assert ate < 5.0, ate  # measured: 2.3 %, the same as with the shipped model (the poses are the mapper's)
    sure = (summary["depth"]["measured_share"] >= verdict.MIN_MEASURED_SHARE
            and summary["depth"]["confident_share"] >= verdict.MIN_CONFIDENT_SHARE)
    assert summary["depth_verdict"]["overall"] == ("good" if sure else "weak")


def test_unadjusted_poses_are_weak_and_the_depth_no_better():
    rec = noisy_scene(np.random.default_rng(5), 0.2)
    world, k, _, _ = colmap.read_model(rec, 8)
    common = dict(focal_prior=None, indices=list(range(8)), weak=[], static=False)
    adjusted = verdict.assess({"mode": "ba", "rms_px": 0.2}, rec, world, k, world, (320, 240), **common)
    unadjusted = verdict.assess({"mode": "none", "rms_px": 0.2}, rec, world, k, world, (320, 240), **common)
    assert adjusted.overall == "good" and unadjusted.overall == "weak"
    assert "not adjusted" in unadjusted.checks[0]["reason"]
    assert verdict.assess_depth(unadjusted, {"measured_share": 0.9}, None).overall == "weak"
    assert verdict.assess_depth(adjusted, {"measured_share": 0.9}, None).overall == "good"


def test_the_depth_is_weak_where_an_unreliable_network_fills_most_of_it():
    """Less than MIN_MEASURED_SHARE measured by geometry: the depth's verdict rests on the network
    that fills the rest — good where its depth agrees with the points, weak where it does not or
    was not compared; a failed pose verdict fails the depth too."""
    good, failed = verdict.Verdict("good"), verdict.Verdict("failed")
    low = verdict.MIN_MEASURED_SHARE - 0.1
    assert verdict.assess_depth(good, {"measured_share": low}, 0.9).overall == "good"
    weak = verdict.assess_depth(good, {"measured_share": low}, 0.1)
    assert weak.overall == "weak" and "only 10 %" in weak.checks[0]["reason"]
    assert verdict.assess_depth(good, {}, None).overall == "weak"  # the network's depth alone, not compared
    assert verdict.assess_depth(good, {"measured_share": 0.9}, 0.1).overall == "good"
    assert verdict.assess_depth(failed, {"measured_share": 0.9}, 0.9).overall == "failed"


def test_dense_depth_confident_about_almost_nothing_is_weak():
    """Measured but hardly anywhere confident (a pan: too little parallax for a small predicted
    error) is as good as unmeasured: weak unless the network's depth describes the scene."""
    good = verdict.Verdict("good")
    unsure = {"measured_share": 0.9, "confident_share": verdict.MIN_CONFIDENT_SHARE / 2,
              "confident_predicted_error": 0.04}
    weak = verdict.assess_depth(good, unsure, 0.1)
    assert weak.overall == "weak" and "under 4 % for only 5 %" in weak.checks[0]["reason"]
    assert verdict.assess_depth(good, unsure, 0.9).overall == "good"  # the network's fill agrees with the points
    sure = {**unsure, "confident_share": 2 * verdict.MIN_CONFIDENT_SHARE}
    assert verdict.assess_depth(good, sure, 0.1).overall == "good"
    network_only = {"measured_share": 0.9, "confident_share": 0.0}  # no predicted error: not the dense depth's share
    assert verdict.assess_depth(good, network_only, 0.1).overall == "good"


def test_a_broken_focal_is_never_called_good(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=20, width=128, height=96, seed=17, motion_scale=1.5)
    path = write_video(tmp_path / "clip.mp4", list(seq.images), fps=15.0)
    try:
        summary = poses(path, tmp_path / "out", focal=12.0, resolution=64)  # ~159°: no such lens
    except GeometryError as exc:
        assert "failed" in str(exc)
        return
    assert summary["verdict"]["overall"] in ("weak", "failed"), summary["verdict"]


def test_a_camera_is_settled_only_by_the_feature_tracks_and_within_the_focal_bound():
    """`camera_settled`: the feature tracks alone set the focal length to within
    MAX_FOCAL_STD_PCT, in a usable adjustment; all tracks, a wider spread, an unusable
    adjustment or no uncertainty at all do not settle it."""
    settled = {"focal_source": "feature tracks (held while all tracks adjust)",
               "focal_uncertainty": {"focal_std_pct": verdict.MAX_FOCAL_STD_PCT / 2}}
    assert verdict.camera_settled(settled, True)
    assert not verdict.camera_settled(settled, False)
    assert not verdict.camera_settled({**settled, "focal_source": "all tracks"}, True)
    assert not verdict.camera_settled({**settled, "focal_uncertainty": {"focal_std_pct": 4.4}}, True)
    assert not verdict.camera_settled({"focal_source": settled["focal_source"]}, True)
    assert not verdict.camera_settled({**settled, "focal_uncertainty": {"focal_std_pct": None}}, True)

