"""Self-supervised training of the FlowCam network: losses, clip sampling, the training loop.

Losses (DESIGN §1.7), per clip:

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

Training data: synthetic scenes generated on the fly (`flowcam_cli.synthetic`) and/or a folder
of videos or image sequences; clips use the dynamic frame skip (`flowcam_cli.keyframes`).
Multi-GPU / multi-node: run under ``torchrun``; the loop uses DistributedDataParallel when
``WORLD_SIZE`` > 1.
"""

from __future__ import annotations

import math
import os
import random
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from . import geometry, synthetic, video
from .errors import ConfigError, InputError
from .evaluation import evaluate_trajectory
from .flow import DISFlow, pair_flows
from .keyframes import select_keyframes
from .model import (
    ClipInputs, FlowCamModel, ModelConfig, induced_flow_residual, load_checkpoint, lookup, save_checkpoint,
)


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


# -- clips ------------------------------------------------------------------------------------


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


def _choose_window(images_gray: list[np.ndarray], frames: int, target: float, rng: random.Random) -> list[int] | None:
    positions = select_keyframes(images_gray, target_fraction=target, min_keyframes=2).positions
    if len(positions) < frames:
        return None
    start = rng.randrange(0, len(positions) - frames + 1)
    return positions[start : start + frames]


class SyntheticClips:
    """Endless clips from random synthetic scenes and trajectories (all kinds but static)."""

    def __init__(self, config: TrainConfig, seed: int):
        self.config = config
        self.rng = random.Random(seed)
        self.scene_seed = seed * 1_000_003
        self._queue: list[TrainingClip] = []

    def _render(self) -> None:
        cfg = self.config
        kinds = [k for k in synthetic.TRAJECTORY_KINDS if k != "static"]
        for _ in range(10):
            self.scene_seed += 1
            fov = self.rng.uniform(*cfg.fov_range_deg)
            seq = synthetic.render_sequence(
                kind=self.rng.choice(kinds), scene=self.rng.choice(synthetic.SCENE_KINDS),
                n_frames=cfg.synthetic_frames, width=cfg.width, height=cfg.height, fov_deg=fov,
                seed=self.scene_seed, motion_scale=self.rng.uniform(*cfg.motion_scale),
            )
            gray = [video.to_gray(im) for im in seq.images]
            for _ in range(cfg.clips_per_scene):
                window = _choose_window(gray, cfg.clip_frames, self.rng.uniform(*cfg.flow_target), self.rng)
                if window is None:
                    continue
                self._queue.append(make_clip(
                    seq.images[window], seq.intrinsics, depth=seq.depth[window],
                    world_from_cam=seq.world_from_cam[window], fov_deg=fov,
                ))
            if self._queue:
                return
        raise ConfigError("could not draw training clips from synthetic scenes (too little motion?)")

    def next(self) -> TrainingClip:
        if not self._queue:
            self._render()
        return self._queue.pop(self.rng.randrange(len(self._queue)))


def _read_intrinsics_txt(folder: Path, size: tuple[int, int]) -> np.ndarray | None:
    """intrinsics.txt (fx fy cx cy width height) of a sequence folder, scaled to size (w, h)."""
    path = folder / "intrinsics.txt"
    if not path.is_file():
        return None
    try:
        fx, fy, cx, cy, w, h = map(float, path.read_text().split()[:6])
    except ValueError:
        raise InputError(f"{path} is not 'fx fy cx cy width height'") from None
    sx, sy = size[0] / w, size[1] / h
    return np.array([[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1]], np.float64)


class VideoClips:
    """Clips from a folder of videos and image sequences (each decoded once at training size)."""

    def __init__(self, root: Path, config: TrainConfig, seed: int):
        self.config = config
        self.rng = random.Random(seed)
        self.sources = []
        root = Path(root)
        if not root.exists():
            raise InputError(f"training data not found: {root}", "give a folder of videos or image sequences")
        candidates = [root] if root.is_file() else sorted(root.iterdir())
        for path in candidates:
            folder = path / "frames" if (path / "frames").is_dir() else path
            if path.is_file() and path.suffix.lower() not in video.VIDEO_EXTENSIONS:
                continue
            if path.is_dir() and not any(p.suffix.lower() in video.IMAGE_EXTENSIONS for p in folder.iterdir()):
                continue
            self.sources.append((path, folder))
        if not self.sources:
            raise InputError(f"no videos or image sequences in {root}", "give a folder of videos or frame folders")
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _load(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k not in self._cache:
            path, folder = self.sources[k]
            source = video.FrameSource(folder)
            size = (self.config.width, self.config.height)
            images = np.stack([video.resize(f.image, size) for f in source.frames()])
            intrinsics = _read_intrinsics_txt(path, size)
            if intrinsics is None:
                f = size[0] / 2 / math.tan(math.radians(self.config.default_fov_deg) / 2)
                intrinsics = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1]])
            self._cache[k] = (images, intrinsics)
        return self._cache[k]

    def next(self) -> TrainingClip:
        for _ in range(20):
            images, intrinsics = self._load(self.rng.randrange(len(self.sources)))
            gray = [video.to_gray(im) for im in images]
            window = _choose_window(gray, self.config.clip_frames, self.rng.uniform(*self.config.flow_target), self.rng)
            if window is not None:
                return make_clip(images[window], intrinsics)
        raise InputError("the training videos are too short or static for clips of this length",
                         "lower --clip-frames or add videos with camera motion")


# -- losses -----------------------------------------------------------------------------------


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


# -- validation -------------------------------------------------------------------------------


def validation_sequences(config: TrainConfig, count_per_kind: int = 1, frames: int = 12) -> list[tuple[str, TrainingClip]]:
    """Fixed held-out synthetic clips (seeds never used by training) with ground truth."""
    out = []
    for k, kind in enumerate(k for k in synthetic.TRAJECTORY_KINDS if k != "static"):
        for i in range(count_per_kind):
            seq = synthetic.render_sequence(
                kind=kind, scene=synthetic.SCENE_KINDS[(k + i) % 2], n_frames=4 * frames,
                width=config.width, height=config.height, fov_deg=60.0, seed=-(1000 + 10 * k + i) % 2**31,
                motion_scale=1.5,
            )
            gray = [video.to_gray(im) for im in seq.images]
            positions = select_keyframes(gray, target_fraction=0.03, max_frames=frames).positions
            out.append((kind, make_clip(seq.images[positions], seq.intrinsics,
                                        depth=seq.depth[positions], world_from_cam=seq.world_from_cam[positions],
                                        fov_deg=60.0)))
    return out


@torch.no_grad()
def validate(model: FlowCamModel, clips: list[tuple[str, TrainingClip]], *, use_confidence: bool = True) -> dict:
    """Feed-forward pose error on clips with ground truth: mean ATE (% of path) and relative
    rotation error (degrees), per trajectory kind and overall."""
    was_training = model.training
    model.eval()
    rows: dict[str, list[dict]] = {}
    for kind, clip in clips:
        features, _ = model.encode(clip.inputs)
        estimate = model.estimate_poses(clip.inputs, features, use_confidence=use_confidence)
        est = {i: m for i, m in enumerate(estimate.world_from_cam.double().numpy())}
        gt = {i: m for i, m in enumerate(clip.world_from_cam.double().numpy())}
        rows.setdefault(kind, []).append(evaluate_trajectory(est, gt))
    model.train(was_training)
    summary = {
        kind: {"ate_pct": float(np.mean([r["ate_pct_path"] for r in rs])),
               "rpe_rot_deg": float(np.mean([r["rpe_rot_deg_mean"] for r in rs]))}
        for kind, rs in rows.items()
    }
    summary["all"] = {key: float(np.mean([v[key] for v in summary.values()])) for key in ("ate_pct", "rpe_rot_deg")}
    return summary


# -- the loop ---------------------------------------------------------------------------------


class ClipObjective(torch.nn.Module):
    """The training loss as a module, so DistributedDataParallel can wrap its forward."""

    def __init__(self, model: FlowCamModel, config: TrainConfig):
        super().__init__()
        self.model = model
        self.config = config

    def forward(self, clip: TrainingClip, generator: torch.Generator | None = None):
        return clip_losses(self.model, clip, self.config, generator=generator)


@dataclass
class TrainResult:
    step: int
    interrupted: bool
    checkpoint: Path
    history: list[dict]
    validation: dict | None
    seconds: float


def _distributed() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    rank = torch.distributed.get_rank() if world > 1 else 0
    return rank, world


def train(out: Path, config: TrainConfig, *, data: Path | None = None, model_config: ModelConfig | None = None,
          resume: bool = False, init: Path | None = None, imagenet_weights: Path | None = None,
          device: str = "cpu",
          on_step: Callable[[int, dict], None] | None = None, on_validate: Callable[[int, dict], None] | None = None,
          stop: Callable[[], bool] | None = None) -> TrainResult:
    """Train and write checkpoints to `out` (a .pt path; `out` is also the resume point).

    Ctrl-C (SIGINT) finishes the current step, saves a checkpoint and returns with
    ``interrupted=True``. Under torchrun each rank draws different clips; rank 0 writes."""
    out = Path(out)
    rank, world = _distributed()
    if world > 1 and torch.cuda.is_available():
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    torch_device = torch.device(device)
    seed = config.seed * 7919 + rank
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)

    step = 0
    earlier_seconds = 0.0  # training wall time of the runs this one resumes
    history: list[dict] = []
    if resume and out.is_file():
        checkpoint = load_checkpoint(out, device=torch_device)
        model, step = checkpoint.model, checkpoint.step
        history = checkpoint.metadata.get("history", [])
        earlier_seconds = float(checkpoint.metadata.get("train_seconds", 0.0))
        optimizer_state = checkpoint.optimizer_state
    elif init is not None:
        model, optimizer_state = load_checkpoint(init, device=torch_device).model, None
    else:
        if resume:
            raise ConfigError(f"--resume: no checkpoint at {out} to resume from")
        model, optimizer_state = FlowCamModel(model_config or ModelConfig()), None
        if imagenet_weights is not None:
            if model.config.encoder != "resnet34":
                raise ConfigError("--imagenet-weights needs --encoder resnet34")
            model.encoder.load_imagenet_backbone(imagenet_weights)
        model.to(torch_device)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    if optimizer_state is not None:
        optimizer.load_state_dict(optimizer_state)
    objective = ClipObjective(model, config)
    if world > 1:  # gradients are averaged over the processes during backward
        objective = torch.nn.parallel.DistributedDataParallel(objective, find_unused_parameters=True)

    sources = []
    if config.synthetic:
        sources.append(SyntheticClips(config, seed=seed + 17 * step))
    if data is not None:
        sources.append(VideoClips(data, config, seed=seed + 31 * step))
    if not sources:
        raise ConfigError("nothing to train on", "give a DATA folder or keep synthetic scenes on")
    validation_clips = validation_sequences(config) if rank == 0 and config.validate_every > 0 else []

    interrupted = {"flag": False}

    def on_sigint(signum, frame):
        interrupted["flag"] = True

    previous_handler = signal.signal(signal.SIGINT, on_sigint) if rank == 0 else None
    started = time.perf_counter()
    validation = None

    def save():
        if rank == 0:
            metadata = {"train_config": asdict(config), "history": history[-2000:], "validation": validation,
                        "train_seconds": earlier_seconds + time.perf_counter() - started}
            save_checkpoint(out, model, step=step, metadata=metadata, optimizer_state=optimizer.state_dict())

    try:
        while step < config.steps and not interrupted["flag"] and not (stop and stop()):
            clip = sources[step % len(sources)].next()
            clip = _to_device(clip, torch_device)
            loss, parts = objective(clip, generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            if torch.isfinite(grad_norm):
                optimizer.step()
            step += 1
            parts.update(loss=float(loss.detach()), step=step, grad_norm=float(grad_norm))
            history.append(parts)
            if on_step is not None and rank == 0:
                on_step(step, parts)
            if validation_clips and config.validate_every and step % config.validate_every == 0:
                validation = validate(model, validation_clips)
                if on_validate is not None:
                    on_validate(step, validation)
            if step % config.checkpoint_every == 0:
                save()
    finally:
        save()
        if previous_handler is not None:
            signal.signal(signal.SIGINT, previous_handler)
    return TrainResult(step, interrupted["flag"], out, history, validation, time.perf_counter() - started)


def _to_device(clip: TrainingClip, device: torch.device) -> TrainingClip:
    if device.type == "cpu":
        return clip
    inputs = ClipInputs(**{k: getattr(clip.inputs, k).to(device) for k in clip.inputs.__dataclass_fields__})
    move = (lambda t: None if t is None else t.to(device))
    return TrainingClip(inputs, move(clip.depth), move(clip.world_from_cam), clip.fov_deg)
