"""The training loop: checkpoints, resume, Ctrl-C, validation, and DistributedDataParallel."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from flowcam_cli import training
from flowcam_cli.errors import ConfigError
from flowcam_cli.model import ModelConfig, load_checkpoint

from conftest import interrupt_at_call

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


def test_cosine_learning_rate_and_kept_checkpoints_survive_a_resume(tmp_path):
    out = tmp_path / "model.pt"
    config = tiny_config(steps=4, lr=1e-3, lr_final=1e-4, keep_every=2, checkpoint_every=100)
    done = []
    training.train(out, config, model_config=TINY, on_step=lambda step, parts: done.append(step),
                   stop=lambda: len(done) >= 2)  # stopped half way ...
    result = training.train(out, config, resume=True)  # ... and resumed to the end of the same curve
    lrs = [h["lr"] for h in result.history]
    expected = [1e-4 + 0.45e-3 * (1 + np.cos(np.pi * s / 4)) for s in range(4)]
    assert np.allclose(lrs, expected), lrs  # 1e-3 at step 0, falling to the midpoint, not restarted
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] < 3e-4
    assert [load_checkpoint(training.loop.kept_checkpoint(out, s)).step for s in (2, 4)] == [2, 4]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt", "model.step000002.pt", "model.step000004.pt"]
    assert all(h["lr"] == pytest.approx(3e-4) for h in training.train(tmp_path / "c.pt", tiny_config(steps=2),
                                                                       model_config=TINY).history)


def test_an_existing_checkpoint_is_continued_or_replaced_only_when_asked_and_a_foreign_file_never(tmp_path):
    out = tmp_path / "model.pt"
    training.train(out, tiny_config(steps=2), model_config=TINY)
    before = out.read_bytes()
    with pytest.raises(ConfigError, match=r"a flowcam checkpoint at step 2.*--resume continues it, --overwrite"):
        training.train(out, tiny_config(steps=2), model_config=TINY)
    assert out.read_bytes() == before  # nothing trained, nothing written
    assert load_checkpoint(training.train(out, tiny_config(steps=1), model_config=TINY, overwrite=True).checkpoint
                           ).step == 1  # started over
    foreign = tmp_path / "notes.pt"
    foreign.write_text("a user's file")
    kept = tmp_path / "run.step000002.pt"
    kept.write_text("another user's file, where --keep-every would put step 2")
    for path, config in ((foreign, tiny_config(steps=1)), (tmp_path / "run.pt", tiny_config(steps=2, keep_every=2))):
        for overwrite in (False, True):
            with pytest.raises(ConfigError, match="is not a flowcam checkpoint: flowcam never writes over it"):
                training.train(path, config, model_config=TINY, overwrite=overwrite)
    assert foreign.read_text() == "a user's file" and kept.read_text().startswith("another user's")
    assert not (tmp_path / "run.pt").exists()
    with pytest.raises(ConfigError, match="is a folder"):
        training.train(tmp_path, tiny_config(), model_config=TINY)


def test_photometric_augmentation_changes_colours_not_geometry():
    import random

    from flowcam_cli.training import synthetic
    from flowcam_cli.training.loop import augment_photometric

    seq = synthetic.render_sequence("orbit", "room", n_frames=4, width=64, height=48, seed=3)
    a = augment_photometric(seq.images, random.Random(1))
    assert a.shape == seq.images.shape and a.dtype == np.uint8
    assert np.abs(a.astype(float) - seq.images).mean() > 2.0  # the colours did change
    assert np.array_equal(a, augment_photometric(seq.images, random.Random(1)))  # reproducible from the seed
    # the geometry did not: each frame's edges stay where they were (gradients correlate strongly)
    for before, after in zip(seq.images, a):
        g0, g1 = (np.abs(np.diff(x.astype(float).mean(-1), axis=1)).ravel() for x in (before, after))
        assert np.corrcoef(g0, g1)[0, 1] > 0.6
    clips = training.SyntheticClips(tiny_config(augment=True), seed=2)
    plain = training.SyntheticClips(tiny_config(augment=False), seed=2)
    assert not np.array_equal(clips.next().inputs.images.numpy(), plain.next().inputs.images.numpy())


def test_resume_without_a_checkpoint_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="no checkpoint"):
        training.train(tmp_path / "none.pt", tiny_config(), model_config=TINY, resume=True)


def test_ctrl_c_saves_and_stops(tmp_path, monkeypatch):
    interrupt_at_call(monkeypatch, "flowcam_cli.training.loop.clip_losses")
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
