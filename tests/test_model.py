"""The FlowCam network with tiny random models: shapes, gradients, z-depth, determinism,
checkpoints, and that training steps lower the loss."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from flowcam_cli import training
from flowcam_cli.errors import CheckpointError
from flowcam_cli.model import FlowCamModel, ModelConfig, grid_pixels, load_checkpoint, lookup, save_checkpoint
from flowcam_cli.training import synthetic

TINY = ModelConfig(widths=(8, 8, 16, 16), feature_dim=16, mlp_width=16, samples=8, pose_grid=8, confidence_width=16)


@pytest.fixture(scope="module")
def clip():
    seq = synthetic.render_sequence("orbit", "room", n_frames=5, width=48, height=36, seed=3)
    return training.make_clip(seq.images, seq.intrinsics, depth=seq.depth, world_from_cam=seq.world_from_cam, fov_deg=60.0)


def tiny_model(seed=0, **changes):
    torch.manual_seed(seed)
    return FlowCamModel(dataclasses.replace(TINY, **changes))


def test_shapes(clip):
    model = tiny_model().eval()
    inputs = clip.inputs
    features, coarse = model.encode(inputs)
    assert features.shape == (5, 16, 18, 24)
    assert model.predict_fov_deg(coarse).shape == (5,)
    pixels = torch.rand(5, 7, 2) * torch.tensor([48.0, 36.0])
    out = model.render_single(features, inputs.images, pixels, inputs.intrinsics)
    assert out.rgb.shape == (5, 7, 3) and out.surface.shape == (5, 7, 3) and out.depth.shape == (5, 7)
    assert ((out.depth >= TINY.near) & (out.depth <= TINY.far)).all()
    estimate = model.estimate_poses(inputs, features)
    assert estimate.cam_prev_from_cam.shape == (4, 4, 4) and estimate.world_from_cam.shape == (5, 4, 4)
    assert torch.allclose(estimate.world_from_cam[0], torch.eye(4))
    context_from_target = torch.eye(4).expand(2, 3, 4, 4)
    multi = model.render_multi(features[:3], inputs.images[:3], context_from_target, pixels[:2], inputs.intrinsics)
    assert multi.rgb.shape == (2, 7, 3)


def test_chunking_does_not_change_the_result(clip):
    model = tiny_model().eval()
    features, _ = model.encode(clip.inputs)
    pixels = torch.rand(5, 30, 2) * torch.tensor([48.0, 36.0])
    whole = model.render_single(features, clip.inputs.images, pixels, clip.inputs.intrinsics, chunk=10_000)
    chunked = model.render_single(features, clip.inputs.images, pixels, clip.inputs.intrinsics, chunk=7)
    assert torch.allclose(whole.depth, chunked.depth, atol=1e-5)


def test_encoding_a_few_frames_at_a_time_gives_the_same_features(clip):
    model = tiny_model().eval()
    with torch.no_grad():
        whole, whole_coarse = model.encode(clip.inputs, chunk=100)
        parts, parts_coarse = model.encode(clip.inputs, chunk=2)
    assert parts.shape == whole.shape and parts_coarse.shape == whole_coarse.shape
    assert torch.allclose(whole, parts, atol=1e-5) and torch.allclose(whole_coarse, parts_coarse, atol=1e-5)


def test_gradients_are_finite_through_the_whole_clip_pass(clip):
    model = tiny_model().train()
    config = training.TrainConfig(rays_per_frame=16, pose_grid=8)
    loss, parts = training.clip_losses(model, clip, config, generator=torch.Generator().manual_seed(0))
    assert set(parts) >= {"flow", "rgb_single", "rgb_multi"}
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    # the pose solve is differentiable: the confidence MLP gets gradient only through Procrustes
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.confidence.parameters())


def test_the_fields_in_place_layers_are_the_additive_conditioning_and_keep_their_gradients():
    """conditioned + head (sums and relus in place) equal relu(W (h + A c) + b) layer by layer,
    the conditioning's bias included, and autograd gives the same gradients as the plain formula."""
    import torch.nn.functional as F

    field = tiny_model().field.train()
    generator = torch.Generator().manual_seed(1)
    points = torch.rand(5, 7, 3, generator=generator) + torch.tensor([0.0, 0.0, 1.0])
    condition = torch.randn(5, 1, field.cond[0].in_features, generator=generator)

    def reference():
        h = field.inp(field.coordinates(points))
        for i in range(field.config.conditioned_layers):
            layer = field.layers[i]
            h = torch.relu(F.linear(h + field.cond[i](condition), layer.weight, layer.bias))
        for layer in field.layers[field.config.conditioned_layers:]:
            h = torch.relu(layer(h))
        raw = field.out(h)
        return F.softplus(raw[..., 0] - 1.0), torch.sigmoid(raw[..., 1:])

    sigma, rgb = field.head(field.conditioned(points, condition))
    (sigma.sum() + rgb.square().sum()).backward()
    got = [p.grad.clone() for p in field.parameters()]
    field.zero_grad()
    ref_sigma, ref_rgb = reference()
    (ref_sigma.sum() + ref_rgb.square().sum()).backward()
    assert torch.allclose(sigma, ref_sigma, atol=1e-5) and torch.allclose(rgb, ref_rgb, atol=1e-5)
    assert all(torch.allclose(g, p.grad, atol=1e-5) for g, p in zip(got, field.parameters()))
    assert any(g.abs().sum() > 0 for g in got)


@pytest.mark.parametrize("jitter", [False, True])
def test_the_field_along_rays_is_the_field_at_the_rays_points(jitter):
    """along_rays (the input layer split into a term per ray and one per sample) gives what
    conditioned gives at the points d * z, with shared samples (z of one row) or jittered ones,
    gradients included; a wrong column split (x for y) would not."""
    from flowcam_cli.model import sample_depths

    field = tiny_model().field.train()
    generator = torch.Generator().manual_seed(2)
    directions = torch.cat([torch.randn(6, 2, generator=generator) * 0.4, torch.ones(6, 1)], -1)
    torch.manual_seed(3)
    z = sample_depths(field.config, 6, jitter=jitter, like=directions)
    condition = torch.randn(6, 1, field.cond[0].in_features, generator=generator)
    split = field.along_rays(directions, z if jitter else z[:1], condition)
    split.square().sum().backward()
    got = [None if p.grad is None else p.grad.clone() for p in field.parameters()]
    field.zero_grad()
    whole = field.conditioned(directions[:, None, :] * z[..., None], condition)
    whole.square().sum().backward()
    assert split.shape == whole.shape
    assert torch.allclose(split, whole, atol=1e-5)
    used = [(g, p.grad) for g, p in zip(got, field.parameters()) if p.grad is not None]
    assert len(used) > 4 and all(torch.allclose(g, h, atol=1e-4) for g, h in used)
    swapped = field.along_rays(directions[:, [1, 0, 2]], z if jitter else z[:1], condition)
    assert not torch.allclose(swapped, whole, atol=1e-3)


class _PlaneField(torch.nn.Module):
    """A stand-in radiance field: empty space, then an opaque plane at z = 2 (camera frame)."""

    def __init__(self, config):
        super().__init__()
        self.config = config

    def conditioned(self, points, condition):
        return points

    def along_rays(self, directions, z, condition):
        return directions[:, None, :] * z.expand(directions.shape[0], -1)[..., None]

    def head(self, h):
        sigma = torch.where(h[..., 2] >= 2.0, torch.full_like(h[..., 2], 1e4), torch.zeros_like(h[..., 2]))
        return sigma, torch.full(h.shape[:-1] + (3,), 0.5)


def test_depth_is_z_not_ray_distance(clip):
    model = tiny_model(samples=256, near=0.5, far=10.0).eval()
    model.field = _PlaneField(model.config)
    features, _ = model.encode(clip.inputs)
    corners = torch.tensor([[[0.5, 0.5], [47.5, 35.5], [24.0, 18.0]]])
    out = model.render_single(features[:1], clip.inputs.images[:1], corners, clip.inputs.intrinsics)
    # every pixel sees the plane at z = 2 (within the sample spacing); ray length would differ
    assert torch.allclose(out.depth, torch.full_like(out.depth, 2.0), rtol=0.02)
    assert torch.allclose(out.surface[..., 2], out.depth, atol=1e-5)
    ray_length_corner = out.surface[0, 0].norm()
    assert ray_length_corner > 2.1  # the corner ray is longer than its z-depth


def test_inference_is_deterministic(clip):
    model = tiny_model().eval()
    with torch.no_grad():
        a = model.estimate_poses(clip.inputs, model.encode(clip.inputs)[0]).world_from_cam
        b = model.estimate_poses(clip.inputs, model.encode(clip.inputs)[0]).world_from_cam
    assert torch.equal(a, b)


def test_grid_pixels_are_evenly_spaced_centres():
    grid = grid_pixels((36, 48), 8, like=torch.zeros(1))
    assert grid.shape == (6 * 8, 2)
    assert torch.allclose(grid[0], torch.tensor([3.0, 3.0]))  # cell 6x6 px, centre at 3
    assert torch.allclose(grid[-1], torch.tensor([45.0, 33.0]))


def test_lookup_reads_pixel_centres_exactly():
    image = torch.arange(12.0).reshape(1, 1, 3, 4)
    pixels = torch.tensor([[[0.5, 0.5], [3.5, 2.5], [1.5, 1.5]]])
    assert torch.allclose(lookup(image, pixels, (3, 4))[0, :, 0], torch.tensor([0.0, 11.0, 5.0]), atol=1e-5)


def test_checkpoint_round_trip(tmp_path, clip):
    model = tiny_model(seed=5).eval()
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, step=7, metadata={"note": "x"})
    loaded = load_checkpoint(path)
    assert loaded.step == 7 and loaded.metadata["note"] == "x"
    assert loaded.model.config == model.config
    assert not loaded.model.training  # loaded for inference: eval mode
    with torch.no_grad():
        a = model.estimate_poses(clip.inputs, model.encode(clip.inputs)[0]).world_from_cam
        b = loaded.model.estimate_poses(clip.inputs, loaded.model.encode(clip.inputs)[0]).world_from_cam
    assert torch.allclose(a, b, atol=1e-6)
    save_checkpoint(tmp_path / "half.pt", model, half=True)
    half = load_checkpoint(tmp_path / "half.pt")
    assert next(half.model.parameters()).dtype == torch.float32
    assert (tmp_path / "half.pt").stat().st_size < 0.7 * path.stat().st_size


def test_checkpoint_key_mismatch_is_reported(tmp_path):
    model = tiny_model()
    path = tmp_path / "model.pt"
    save_checkpoint(path, model)
    payload = torch.load(path, weights_only=True)
    del payload["state_dict"]["field.out.weight"]
    payload["state_dict"]["extra.weight"] = torch.zeros(1)
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"1 missing keys \['field.out.weight'\].*extra.weight"):
        load_checkpoint(path)


def test_not_a_checkpoint(tmp_path):
    (tmp_path / "x.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a flowcam-cli checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_training_steps_lower_the_loss_on_a_fixed_clip(clip):
    model = tiny_model(seed=1).train()
    config = training.TrainConfig(rays_per_frame=32, pose_grid=8, lr=3e-3)

    def loss_now():
        torch.manual_seed(123)
        return float(training.clip_losses(model, clip, config, generator=torch.Generator().manual_seed(0))[0].detach())

    before = loss_now()
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    for step in range(25):
        torch.manual_seed(step)
        loss, _ = training.clip_losses(model, clip, config, generator=torch.Generator().manual_seed(step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = loss_now()
    assert after < 0.8 * before, (before, after)


def test_the_shipped_models_feed_forward_poses_stay_accurate(tmp_path):
    """The shipped checkpoint, through `flowcam poses`, gives feed-forward poses (before any
    bundle adjustment) within a stated bound on a held-out synthetic clip: a broken or untrained
    checkpoint fails here (an untrained one measured 40-90 % of the path; the shipped one ~1-3 %)."""
    import numpy as np

    from flowcam_cli.evaluation import evaluate_trajectory

    from conftest import poses, write_video

    seq = synthetic.render_sequence("orbit", "room", n_frames=40, width=160, height=120, seed=90_123, motion_scale=1.5)
    path = write_video(tmp_path / "clip.mp4", list(seq.images), fps=15.0)
    k = seq.intrinsics
    summary = poses(path, tmp_path / "out", intrinsics=(k[0, 0], k[1, 1], k[0, 2], k[1, 2]), refine="none",
                    resolution=160)
    feed_forward = np.load(tmp_path / "out" / "work" / "inference" / "world_from_cam.npy")
    estimate = dict(zip(summary["keyframes"]["indices"], feed_forward))
    metrics = evaluate_trajectory(estimate, dict(enumerate(seq.world_from_cam)))
    assert metrics["ate_pct_path"] < 6.0, metrics["ate_pct_path"]
    assert metrics["rpe_rot_deg_mean"] < 2.0, metrics["rpe_rot_deg_mean"]
