"""Test-time adaptation: lowers the loss, resumes, survives interruption, explains bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from flowcam_cli import training
from flowcam_cli.cli import app
from flowcam_cli.commands.finetune import FinetuneCommand, parse_duration, run_finetune
from flowcam_cli.commands.poses import FINETUNE_CHECKPOINT
from flowcam_cli.errors import ConfigError, InputError
from flowcam_cli.finetune import AdaptState, FinetuneOptions, adapt
from flowcam_cli.model import FlowCamModel, ModelConfig, load_checkpoint
from flowcam_cli.training import synthetic

from conftest import QUICK, files_of, interrupt_at_call, poses

runner = CliRunner()
TINY = ModelConfig(widths=(8, 8, 16, 16), feature_dim=16, mlp_width=16, samples=8, pose_grid=8, confidence_width=16)


@pytest.fixture
def scene(small_result, tmp_path):
    out = tmp_path / "scene"
    shutil.copytree(small_result, out)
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


def test_finetune_rewrites_the_result_keeps_the_previous_numbers_and_reports_its_losses(scene):
    """The loss it reports compares the means of the first and last steps (a quarter of them,
    at least 1: here 2 of 4), not two single, noisy steps."""
    before = json.loads((scene / "summary.json").read_text())
    result = runner.invoke(app, ["finetune", str(scene), "--steps", "4", "--checkpoint-every", "3"])
    assert result.exit_code == 0, result.output
    after = json.loads((scene / "summary.json").read_text())
    assert after["command"] == "finetune"
    assert after["previous"]["refinement"] == before["refinement"]
    assert after["finetune"]["steps"] == 4 and len(after["finetune"]["losses"]) == 4
    assert (scene / "finetune" / "checkpoint.pt").is_file()
    assert (scene / "sparse" / "0" / "images.bin").is_file()
    assert sorted(p.name for p in (scene / "images").iterdir()) == sorted(
        f"frame_{i:06d}.png" for i in before["keyframes"]["indices"])
    assert load_checkpoint(scene / "finetune" / "checkpoint.pt").step == 4
    info = after["finetune"]
    first = np.mean([p["loss"] for p in info["losses"][:2]])
    last = np.mean([p["loss"] for p in info["losses"][-2:]])
    assert info["loss_window"] == 2 and info["loss_first"] == pytest.approx(first) and info["loss_last"] == pytest.approx(last)
    assert f"loss {first:.4f} → {last:.4f}, means of the first and last 2 steps" in result.output
    count = len(before["images"])  # the export's progress counts the images it exported again
    assert f"export: {count}/{count} (" in result.output, result.output


def test_resume_continues_from_the_saved_step(scene):
    run_finetune(scene, FinetuneCommand(steps=2, checkpoint_every=1))
    summary = run_finetune(scene, FinetuneCommand(steps=4, checkpoint_every=1, resume=True)).summary
    assert summary.finetune["steps"] == 4 and summary.finetune["steps_this_run"] == 2
    assert len(summary.finetune["losses"]) == 4
    with pytest.raises(ConfigError, match="already at step 4"):
        run_finetune(scene, FinetuneCommand(steps=4, resume=True))


def test_interrupted_finetune_leaves_the_results_unchanged(scene, monkeypatch):
    before = files_of(scene)
    interrupt_at_call(monkeypatch, "flowcam_cli.finetune.clip_losses")  # Ctrl-C during the second step
    result = run_finetune(scene, FinetuneCommand(steps=50, checkpoint_every=100))
    assert result.interrupted and result.summary is None and result.report["steps"] == 2
    after = files_of(scene)
    checkpoint = FINETUNE_CHECKPOINT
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
        run_finetune(scene, FinetuneCommand(steps=1))


def test_duration_parsing():
    assert parse_duration("90s") == 90
    assert parse_duration("10m") == 600
    assert parse_duration("1h30m") == 5400
    assert parse_duration("45") == 45
    with pytest.raises(ConfigError):
        parse_duration("soon")
    assert AdaptState().step == 0


def test_time_budget_stops_and_a_second_run_starts_from_the_base_model(scene):
    import time

    tick = time.perf_counter()
    first = run_finetune(scene, FinetuneCommand(steps=None, time="2s", checkpoint_every=1)).report
    assert time.perf_counter() - tick < 60  # --time alone ends the run (checkpoints do not reset it)
    assert first["steps"] >= 1 and first["base_model"] is None
    second = run_finetune(scene, FinetuneCommand(steps=2)).report
    assert second["steps"] == 2 and second["base_model"] is None


def test_poses_with_inline_finetuning_keeps_the_adapted_weights(small_clip, tmp_path):
    out = tmp_path / "inline"
    summary = poses(small_clip, out, **QUICK, finetune_steps=2, refine="none")
    assert summary["finetune"]["steps"] == 2
    assert load_checkpoint(out / FINETUNE_CHECKPOINT).step == 2


def test_ctrl_c_during_inline_finetuning_leaves_nothing(small_clip, tmp_path, monkeypatch):
    interrupt_at_call(monkeypatch, "flowcam_cli.finetune.clip_losses")
    out = tmp_path / "inline"
    with pytest.raises(KeyboardInterrupt):
        poses(small_clip, out, **QUICK, finetune_steps=20)
    assert not out.exists()
    assert not list(tmp_path.rglob("*checkpoint*")) and not list(tmp_path.glob(".flowcam*"))
