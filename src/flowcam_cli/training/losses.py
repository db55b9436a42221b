"""The training losses of the FlowCam network (the paper's self-supervised losses), per clip:

- **pose-induced flow** (weight `flow`): the surface points of frame t, moved by the estimated
  ``cam_{t-1}_from_cam_t`` and projected into frame t-1, must land where the optical flow says;
  Huber in pixels, on forward-backward-consistent pixels only (never weighted by the learned
  confidence, which would let it switch itself off);
- **multi-context RGB** (weight `rgb_multi`): frames that are not contexts, re-rendered from the
  clip's first, middle and last frames with the estimated poses (L1);
- **single-context RGB** (weight `rgb_single`): each frame re-rendered from itself (keeps the
  single-view field honest, L1);
- optional, for synthetic data only: **depth** (weight `depth`, default 0 = off) — a
  scale-invariant log-depth loss against the renderer's ground truth (one scale per clip, so
  frames stay mutually consistent), and **field of view** (weight `fov`) for the FOV head.

Used by training and by test-time adaptation (`flowcam_cli.finetune`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .. import geometry
from ..flow import DISFlow, pair_flows
from ..model import ClipInputs, FlowCamModel, induced_flow_residual, lookup


@dataclass
class LossWeights:
    """Weights of the training losses (see the module docstring)."""

    flow: float = 0.05  # per pixel of Huber(δ = 1 px) flow error
    rgb_multi: float = 1.0
    rgb_single: float = 1.0
    depth: float = 0.0  # synthetic ground-truth depth, scale invariant (0 = self-supervised only)
    fov: float = 0.1  # synthetic ground-truth field of view (per 10° squared)


@dataclass
class TrainConfig:
    """Options of `flowcam train`."""

    steps: int = 2000
    lr: float = 3e-4
    lr_final: float | None = None  # cosine decay from lr to this over `steps` (None: constant lr)
    clip_frames: int = 6  # keyframes per training clip
    width: int = 128  # training resolution (synthetic scenes are rendered at it; the network runs at it)
    height: int = 96
    rays_per_frame: int = 64  # random pixels per frame for the RGB losses
    pose_grid: int = 16  # evenly spaced pixels (long side) for the pose solve while training
    flow_target: tuple[float, float] = (0.02, 0.06)  # dynamic frame skip target range (of diagonal)
    synthetic: bool = True  # draw clips from synthetic scenes
    synthetic_frames: int = 48  # frames rendered per synthetic scene
    clips_per_scene: int = 4  # clips drawn from each rendered scene before rendering another
    motion_scale: tuple[float, float] = (1.0, 2.5)  # synthetic camera speed (1 = the renderer's default)
    fov_range_deg: tuple[float, float] = (45.0, 90.0)  # synthetic cameras' horizontal FOV
    default_fov_deg: float = 60.0  # for real videos without intrinsics.txt
    checkpoint_every: int = 100
    keep_every: int = 0  # also keep a copy of the checkpoint every N steps (0 = only the latest)
    augment: bool = False  # photometric augmentation of synthetic clips (camera response, noise, JPEG)
    validate_every: int = 250
    seed: int = 0
    grad_clip: float = 1.0
    losses: LossWeights = field(default_factory=LossWeights)


@dataclass
class TrainingClip:
    """A clip ready for the network, with ground truth where it is known."""

    inputs: ClipInputs
    depth: Tensor | None = None  # (frame, height, width) z-depth
    world_from_cam: Tensor | None = None  # (frame, 4, 4)
    fov_deg: float | None = None


def make_clip(images: np.ndarray, intrinsics: np.ndarray, *, depth: np.ndarray | None = None,
              world_from_cam: np.ndarray | None = None, fov_deg: float | None = None,
              flow_fn=None) -> TrainingClip:
    """Compute flow for (frame, height, width, 3) uint8 keyframes and wrap them as tensors."""
    flows = pair_flows(list(images), flow_fn or DISFlow("medium"))
    tensors = dict(
        images=torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0,
        forward_px=torch.from_numpy(flows.forward_px),
        backward_px=torch.from_numpy(flows.backward_px),
        forward_valid=torch.from_numpy(flows.forward_valid),
        backward_valid=torch.from_numpy(flows.backward_valid),
        intrinsics=torch.from_numpy(np.asarray(intrinsics, np.float32)),
    )
    return TrainingClip(
        ClipInputs.from_pair_flow(**tensors),
        depth=None if depth is None else torch.from_numpy(np.asarray(depth, np.float32)),
        world_from_cam=None if world_from_cam is None else torch.from_numpy(np.asarray(world_from_cam, np.float32)),
        fov_deg=fov_deg,
    )


def context_indices(frames: int) -> list[int]:
    """The clip's context frames: first, middle, last."""
    return sorted({0, frames // 2, frames - 1})


def clip_losses(model: FlowCamModel, clip: TrainingClip, config: TrainConfig, *,
                generator: torch.Generator | None = None, use_confidence: bool = True) -> tuple[Tensor, dict]:
    """Total loss and its parts for one clip (the network in training mode)."""
    weights = config.losses
    inputs = clip.inputs
    frames = inputs.images.shape[0]
    height, width = inputs.size
    features, coarse = model.encode(inputs)
    estimate = model.estimate_poses(inputs, features, jitter=True, use_confidence=use_confidence,
                                    grid=config.pose_grid)
    parts: dict[str, Tensor] = {}

    # pose-induced flow against optical flow, on flow-valid pixels
    residual, mask = induced_flow_residual(estimate, inputs.intrinsics)
    error = F.huber_loss(residual, torch.zeros_like(residual), reduction="none", delta=1.0).sum(-1)
    parts["flow"] = (error * mask).sum() / mask.sum().clamp_min(1)

    # RGB at random pixels
    pixels = torch.rand(frames, config.rays_per_frame, 2, generator=generator) * torch.tensor([width, height])
    pixels = pixels.to(inputs.images)
    target_rgb = lookup(inputs.images, pixels, (height, width))
    single = model.render_single(features, inputs.images, pixels, inputs.intrinsics, jitter=True)
    parts["rgb_single"] = (single.rgb - target_rgb).abs().mean()

    contexts = context_indices(frames)
    targets = [t for t in range(frames) if t not in contexts] or list(range(frames))
    world = estimate.world_from_cam
    context_from_target = geometry.compose(
        geometry.invert(world[contexts])[None], world[targets][:, None]
    )  # (target, context, 4, 4)
    multi = model.render_multi(features[contexts], inputs.images[contexts], context_from_target,
                               pixels[targets], inputs.intrinsics, jitter=True)
    parts["rgb_multi"] = (multi.rgb - target_rgb[targets]).abs().mean()

    if weights.depth > 0 and clip.depth is not None:
        gt = lookup(clip.depth[:, None], pixels, (height, width), mode="nearest")[..., 0]
        log_ratio = torch.log(single.depth.clamp_min(1e-4)) - torch.log(gt)
        parts["depth"] = (log_ratio - log_ratio.median().detach()).abs().mean()
    if weights.fov > 0 and clip.fov_deg is not None:
        predicted = model.predict_fov_deg(coarse[:1])[0]
        parts["fov"] = ((predicted - clip.fov_deg) / 10.0) ** 2

    total = sum(getattr(weights, name) * value for name, value in parts.items())
    return total, {name: float(value.detach()) for name, value in parts.items()}


