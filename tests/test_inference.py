"""The network's stage: the focal sweep and what makes it doubtful, the flow confidence it keeps."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowcam_cli import inference, verdict
from flowcam_cli.depth import DepthMaps
from flowcam_cli.errors import GeometryError
from flowcam_cli.evaluation import evaluate_trajectory, read_trajectory
from flowcam_cli.inference import Inference
from flowcam_cli.keyframes import KeyframeSet
from flowcam_cli.progress import Reporter
from flowcam_cli.reconstruction import Reconstruction, ReconstructionInputs, ReconstructionOptions, reconstruct
from flowcam_cli.summary import focal_doubts, scene_fields

from conftest import EXAMPLE, poses


def test_too_few_keyframes_for_the_focal_length_is_said(tmp_path):
    # 4 keyframes of the 75-frame example: the flow between them breaks, the sweep has nothing to go by
    try:
        summary = poses(EXAMPLE, tmp_path / "out", resolution=128, max_frames=4)
    except GeometryError as exc:  # or the verdict stops the run: the focal length is implausible
        assert "field of view" in str(exc) and "--fov" in str(exc)
        return
    assert any("focal length" in w and "--fov" in w for w in summary["warnings"]), summary["warnings"]


def test_the_networks_flow_confidence_is_kept_and_can_cut_tracks(small_result, small_clip, tmp_path):
    summary = json.loads((small_result / "summary.json").read_text())
    confidence = np.load(small_result / "work" / "inference" / "flow_confidence.npy")
    assert confidence.shape[0] == summary["frames_total"] - 1 and confidence.shape[1:] == (24, 32)  # the pose grid
    assert ((confidence >= 0) & (confidence <= 1)).all() and confidence.std() > 0
    assert summary["refinement"]["flow_steps_cut_by_confidence"] == 0  # off by default
    inputs = ReconstructionInputs.load(small_result / "work", summary["images"], intrinsics_known=True)
    cut = reconstruct(inputs, ReconstructionOptions(flow_confidence=0.25), tmp_path, Reporter())  # the stage again
    assert cut.stats.details["flow_steps_cut_by_confidence"] > 0
    assert cut.stats.details["observations_before_cap"] < summary["refinement"]["observations_before_cap"]
    metrics = evaluate_trajectory(dict(zip(summary["keyframes"]["indices"], cut.world_from_cam)),
                                  read_trajectory(small_clip.parent))
    assert metrics["ate_pct_path"] < 2.0


def test_a_doubtful_focal_sweep_warns_unless_the_adjustment_settles_the_focal_length(orbit_result, small_clip,
                                                                                      tmp_path, monkeypatch):
    """The sweep's doubts stand where nothing settles the focal length (no adjustment: the run
    says them); where the adjustment measured it within verdict.MAX_FOCAL_STD_PCT they are
    settled, and summary.json says so (here: the orbit's stages, its sweep given a doubt)."""
    doubt = "the focal-length sweep barely preferred any value (test)"
    monkeypatch.setattr(inference, "focal_warnings", lambda *args: [doubt])
    unsettled = poses(small_clip, tmp_path / "none", resolution=64, refine="none")
    assert doubt in unsettled["warnings"] and "warnings_settled" not in unsettled["intrinsics"]
    assert unsettled["intrinsics"]["warnings"] == [doubt]

    out, written = orbit_result
    work = out / "work"
    keyframes, network = KeyframeSet.load(work / "keyframes"), Inference.load(work / "inference")
    recon, maps = Reconstruction.load(work / "reconstruction"), DepthMaps.load(work / "depth")
    assert recon.stats.focal_std_pct <= verdict.MAX_FOCAL_STD_PCT and written["intrinsics"]["warnings"] == []
    assert focal_doubts([doubt], recon.stats) == []  # the adjustment determined the focal length
    network.intrinsics_info["warnings"] = [doubt]
    fields = scene_fields(keyframes, written["settings"], network, recon, maps, written["matches"], written["images"],
                          written["written_image_size"], False, [])
    assert fields["intrinsics"]["warnings"] == [doubt] and "warnings_settled" in fields["intrinsics"]


def test_a_focal_length_or_field_of_view_alone_is_centred_on_the_picture_inside_bars():
    """A portrait picture of 720 px in a 1920x1080 frame (x 600-1320): `--fov 90` spans the
    picture's width (f = 360 px, not 960) and `--focal` centres on the picture; `--intrinsics`
    are taken as given."""
    from pathlib import Path

    from flowcam_cli.video import SourceInfo

    info = SourceInfo(Path("clip.mp4"), "video", 1920, 1080, 30.0, 100)
    picture = (600, 0, 1320, 1080)
    fov = inference.InferenceOptions(fov=90.0).given_intrinsics(info, picture)
    np.testing.assert_allclose(fov, [[360, 0, 960], [0, 360, 540], [0, 0, 1]], atol=1e-9)
    assert inference.InferenceOptions(fov=90.0).given_intrinsics(info)[0, 0] == pytest.approx(960)
    offset = inference.InferenceOptions(focal=500.0).given_intrinsics(info, (700, 0, 1320, 1080))
    assert (offset[0, 2], offset[1, 2]) == (1010, 540)
    given = inference.InferenceOptions(intrinsics=(500.0, 500.0, 900.0, 500.0)).given_intrinsics(info, picture)
    assert (given[0, 2], given[1, 2]) == (900, 500)
