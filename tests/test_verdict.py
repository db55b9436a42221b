"""The verdict: never good for an untrained network or an impossible focal length, weak where the
motion does not determine the focal length."""

from __future__ import annotations

import numpy as np

from flowcam_cli import colmap, verdict
from flowcam_cli.errors import GeometryError
from flowcam_cli.model import FlowCamModel, ModelConfig, save_checkpoint
from flowcam_cli.training import synthetic

from conftest import noisy_scene, poses, write_video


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


def test_an_untrained_network_is_never_called_good(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=20, width=128, height=96, seed=16, motion_scale=1.5)
    path = write_video(tmp_path / "clip.mp4", list(seq.images), fps=15.0)
    checkpoint = tmp_path / "untrained.pt"
    save_checkpoint(checkpoint, FlowCamModel(ModelConfig()), metadata={"train_config": {"width": 128, "height": 96}})
    try:
        summary = poses(path, tmp_path / "out", model=checkpoint, resolution=96)
    except GeometryError as exc:
        assert "failed" in str(exc)
        return
    assert summary["verdict"]["overall"] in ("weak", "failed"), summary["verdict"]


def test_a_broken_focal_is_never_called_good(tmp_path):
    seq = synthetic.render_sequence("orbit", "room", n_frames=20, width=128, height=96, seed=17, motion_scale=1.5)
    path = write_video(tmp_path / "clip.mp4", list(seq.images), fps=15.0)
    try:
        summary = poses(path, tmp_path / "out", focal=12.0, resolution=64)  # ~159°: no such lens
    except GeometryError as exc:
        assert "failed" in str(exc)
        return
    assert summary["verdict"]["overall"] in ("weak", "failed"), summary["verdict"]
