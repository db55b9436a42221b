"""Test-time adaptation: lowers the loss, resumes, survives interruption, explains bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal

import pytest
import torch
from typer.testing import CliRunner

from flowcam_cli import pipeline, training

from flowcam_cli.training import synthetic
from flowcam_cli.cli import app
from flowcam_cli.errors import ConfigError, InputError
from flowcam_cli.finetune import AdaptState, FinetuneOptions, adapt
from flowcam_cli.model import FlowCamModel, ModelConfig, load_checkpoint

runner = CliRunner()
TINY = ModelConfig(widths=(8, 8, 16, 16), feature_dim=16, mlp_width=16, samples=8, pose_grid=8, confidence_width=16)


def files_of(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture
def scene(small_scene, tmp_path):
    out = tmp_path / "scene"
    shutil.copytree(small_scene[0], out)
    return out


def test_a_few_steps_lower_the_loss_on_the_scene():
    seq = synthetic.render_sequence("orbit", "room", n_frames=8, width=64, height=48, seed=5)
    clip = training.make_clip(seq.images, seq.intrinsics)
    torch.manual_seed(0)
    model = FlowCamModel(TINY)
    config = training.TrainConfig(rays_per_frame=32, pose_grid=8)

    def loss():
        torch.manual_seed(7)
        return float(training.clip_losses(model, clip, config, generator=torch.Generator().manual_seed(7))[0].detach())

    before = loss()
    model, info = adapt(model, clip.inputs, options=FinetuneOptions(steps=30, lr=3e-3, clip_frames=4, rays_per_frame=32,
                                                                      pose_grid=8))
    assert not model.training and info["steps"] == 30 and not info["interrupted"]
    assert loss() < 0.85 * before


def test_finetune_rewrites_the_result_and_keeps_the_previous_numbers(scene):
    before = json.loads((scene / "summary.json").read_text())
    result = runner.invoke(app, ["finetune", str(scene), "--steps", "3", "--checkpoint-every", "2"])
    assert result.exit_code == 0, result.output
    after = json.loads((scene / "summary.json").read_text())
    assert after["command"] == "finetune"
    assert after["previous"]["refinement"] == before["refinement"]
    assert after["finetune"]["steps"] == 3 and len(after["finetune"]["losses"]) == 3
    assert (scene / "finetune" / "checkpoint.pt").is_file()
    assert (scene / "sparse" / "0" / "images.bin").is_file()
    assert sorted(p.name for p in (scene / "images").iterdir()) == sorted(
        f"frame_{i:06d}.png" for i in before["keyframes"]["indices"])
    assert load_checkpoint(scene / "finetune" / "checkpoint.pt").step == 3


def test_resume_continues_from_the_saved_step(scene):
    pipeline.run_finetune(scene, pipeline.FinetuneCommand(steps=2, checkpoint_every=1))
    summary = pipeline.run_finetune(scene, pipeline.FinetuneCommand(steps=4, checkpoint_every=1, resume=True))
    assert summary["finetune"]["steps"] == 4 and summary["finetune"]["steps_this_run"] == 2
    assert len(summary["finetune"]["losses"]) == 4
    with pytest.raises(ConfigError, match="already at step 4"):
        pipeline.run_finetune(scene, pipeline.FinetuneCommand(steps=4, resume=True))


def test_interrupted_finetune_leaves_the_results_unchanged(scene, monkeypatch):
    before = files_of(scene)
    original = training.clip_losses
    calls = {"n": 0}

    def interrupting(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C during the second step
        return original(*args, **kwargs)

    monkeypatch.setattr("flowcam_cli.finetune.clip_losses", interrupting)
    summary = pipeline.run_finetune(scene, pipeline.FinetuneCommand(steps=50, checkpoint_every=100))
    assert summary["interrupted"] and summary["finetune"]["steps"] == 2
    after = files_of(scene)
    checkpoint = pipeline.FINETUNE_CHECKPOINT
    assert {k: v for k, v in after.items() if str(k) not in (checkpoint, ".flowcam.json")} == \
        {k: v for k, v in before.items() if str(k) != ".flowcam.json"}
    assert load_checkpoint(scene / checkpoint).step == 2  # saved on the way out: resumable
    assert "finetune" in json.loads((scene / ".flowcam.json").read_text())["entries"]  # and known as flowcam's
    assert not (scene / ".flowcam-partial").exists()


def test_not_a_poses_folder(tmp_path):
    (tmp_path / "other").mkdir()
    result = runner.invoke(app, ["finetune", str(tmp_path / "other")])
    assert result.exit_code == 1 and "not written by 'flowcam poses'" in result.output


def test_a_result_without_its_work_area_is_refused_clearly(scene):
    shutil.rmtree(scene / "work")
    with pytest.raises(InputError, match="work is missing"):
        pipeline.run_finetune(scene, pipeline.FinetuneCommand(steps=1))


def test_duration_parsing():
    assert pipeline.parse_duration("90s") == 90
    assert pipeline.parse_duration("10m") == 600
    assert pipeline.parse_duration("1h30m") == 5400
    assert pipeline.parse_duration("45") == 45
    with pytest.raises(ConfigError):
        pipeline.parse_duration("soon")
    assert AdaptState().step == 0


def test_time_budget_stops_and_a_second_run_starts_from_the_base_model(scene):
    import time

    tick = time.perf_counter()
    first = pipeline.run_finetune(scene, pipeline.FinetuneCommand(steps=None, time="2s", checkpoint_every=1))
    assert time.perf_counter() - tick < 60  # --time alone ends the run (checkpoints do not reset it)
    assert first["finetune"]["steps"] >= 1 and first["finetune"]["base_model"] is None
    second = pipeline.run_finetune(scene, pipeline.FinetuneCommand(steps=2))
    assert second["finetune"]["steps"] == 2 and second["finetune"]["base_model"] is None


def test_poses_with_inline_finetuning_keeps_the_adapted_weights(small_scene, tmp_path):
    _, folder, _ = small_scene
    out = tmp_path / "inline"
    summary = pipeline.run_poses(folder / "video.mp4", out, pipeline.PosesOptions(finetune_steps=2, refine="none"))
    assert summary["finetune"]["steps"] == 2
    assert load_checkpoint(out / pipeline.FINETUNE_CHECKPOINT).step == 2
