"""The training loop: checkpoints, resume, Ctrl-C, validation, and DistributedDataParallel."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from flowcam_cli import training
from flowcam_cli.errors import ConfigError
from flowcam_cli.model import ModelConfig, load_checkpoint

TINY = ModelConfig(widths=(8, 8, 16, 16), feature_dim=16, mlp_width=16, samples=8, pose_grid=8, confidence_width=16)


def tiny_config(**changes):
    base = dict(steps=3, width=64, height=48, clip_frames=4, rays_per_frame=16, pose_grid=8, synthetic_frames=24,
                checkpoint_every=2, validate_every=0, clips_per_scene=2)
    base.update(changes)
    return training.TrainConfig(**base)


def test_train_writes_checkpoints_and_resumes(tmp_path):
    out = tmp_path / "model.pt"
    result = training.train(out, tiny_config(), model_config=TINY)
    assert result.step == 3 and not result.interrupted
    checkpoint = load_checkpoint(out)
    assert checkpoint.step == 3 and checkpoint.optimizer_state is not None
    assert checkpoint.metadata["train_config"]["width"] == 64
    resumed = training.train(out, tiny_config(steps=5), resume=True)
    assert resumed.step == 5 and len(resumed.history) == 5
    assert load_checkpoint(out).step == 5


def test_resume_without_a_checkpoint_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="no checkpoint"):
        training.train(tmp_path / "none.pt", tiny_config(), model_config=TINY, resume=True)


def test_ctrl_c_saves_and_stops(tmp_path, monkeypatch):
    original = training.clip_losses
    calls = {"n": 0}

    def interrupting(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return original(*args, **kwargs)

    monkeypatch.setattr("flowcam_cli.training.loop.clip_losses", interrupting)
    out = tmp_path / "model.pt"
    result = training.train(out, tiny_config(steps=100, checkpoint_every=1000), model_config=TINY)
    assert result.interrupted and result.step == 2
    assert load_checkpoint(out).step == 2


def test_validation_reports_pose_error_per_kind(tmp_path):
    config = tiny_config(steps=1, validate_every=1)
    clips = training.validation_sequences(config, frames=6)
    from flowcam_cli.model import FlowCamModel

    summary = training.validate(FlowCamModel(TINY), clips)
    assert {"forward", "orbit", "pan", "shake", "all"} <= set(summary)
    assert all(np.isfinite(v["ate_pct"]) and v["rpe_rot_deg"] > 0 for v in summary.values())
    # a random network is far from the truth: validation would notice a perfect-looking bug
    assert summary["all"]["rpe_rot_deg"] > 0.05


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("torchrun") is None and not os.path.exists(os.path.join(os.path.dirname(sys.executable), "torchrun")),
                    reason="torchrun not installed")
def test_distributed_data_parallel_under_torchrun(tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(textwrap.dedent(f"""
        import torch
        from flowcam_cli import training
        from flowcam_cli.model import ModelConfig
        torch.set_num_threads(1)
        tiny = ModelConfig(widths=(8, 8, 16, 16), feature_dim=16, mlp_width=16, samples=8, pose_grid=8,
                           confidence_width=16)
        config = training.TrainConfig(steps=2, width=64, height=48, clip_frames=4, rays_per_frame=16, pose_grid=8,
                                      synthetic_frames=24, checkpoint_every=1, validate_every=0, clips_per_scene=2)
        result = training.train({str(tmp_path / 'ddp.pt')!r}, config, model_config=tiny)
        print("RANK_DONE", torch.distributed.get_rank(), result.step)
    """))
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    done = subprocess.run([torchrun, "--standalone", "--nproc-per-node", "2", str(script)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("RANK_DONE") == 2
    assert load_checkpoint(tmp_path / "ddp.pt").step == 2
