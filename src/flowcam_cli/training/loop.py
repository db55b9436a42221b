"""The training loop of the FlowCam network: clips from synthetic scenes and video folders, the
dynamic frame skip for clips, validation on held-out synthetic clips, checkpoints, resume,
Ctrl-C that saves, and DistributedDataParallel when run under torchrun (``WORLD_SIZE`` > 1).
"""

from __future__ import annotations

import math
import os
import random
import shutil
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from .. import video
from ..errors import ConfigError, InputError
from ..evaluation import evaluate_trajectory
from ..keyframes import select_keyframes
from ..model import ClipInputs, FlowCamModel, ModelConfig, checkpoint_step, load_checkpoint, save_checkpoint
from . import synthetic
from .losses import TrainConfig, TrainingClip, clip_losses, make_clip

# the trajectory kinds training renders and validates on: all but static, as before the curve was added (a
# benchmark kind for now), so that a seed gives the training stream it gave
TRAINING_KINDS = ("forward", "orbit", "pan", "shake", "handheld")


def _choose_window(images_gray: list[np.ndarray], frames: int, target: float, rng: random.Random) -> list[int] | None:
    positions = select_keyframes(images_gray, target_fraction=target, min_keyframes=2).positions
    if len(positions) < frames:
        return None
    start = rng.randrange(0, len(positions) - frames + 1)
    return positions[start : start + frames]


def augment_photometric(images: np.ndarray, rng: random.Random) -> np.ndarray:
    """A clip's (frame, height, width, 3) uint8 frames as a real camera might have taken them:
    one response per clip (gamma, gain, offset, colour balance), an exposure that drifts from
    frame to frame, sensor noise and, half the time, JPEG compression. The geometry is untouched,
    so the ground truth still holds; the flow is computed on the augmented frames."""
    x = images.astype(np.float32) / 255.0
    gamma = rng.uniform(0.7, 1.4)
    gain = rng.uniform(0.75, 1.25) * np.array([rng.uniform(0.9, 1.1) for _ in range(3)], np.float32)
    offset = rng.uniform(-0.06, 0.06)
    drift = np.cumsum([0.0] + [rng.gauss(0.0, 0.03) for _ in range(len(x) - 1)])
    exposure = np.exp(drift - drift.mean()).astype(np.float32)[:, None, None, None]
    x = np.clip(x, 0.0, 1.0) ** gamma * gain * exposure + offset
    noise = rng.uniform(0.0, 0.02)
    if noise > 0:
        x = x + np.random.default_rng(rng.getrandbits(32)).normal(0.0, noise, x.shape).astype(np.float32)
    out = (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if rng.random() < 0.5:
        quality = rng.randint(40, 95)
        out = np.stack([video.jpeg_roundtrip(f, quality) for f in out])
    return out


class SyntheticClips:
    """Endless clips from random synthetic scenes and trajectories (TRAINING_KINDS)."""

    def __init__(self, config: TrainConfig, seed: int):
        self.config = config
        self.rng = random.Random(seed)
        self.scene_seed = seed * 1_000_003
        self._queue: list[TrainingClip] = []

    def _render(self) -> None:
        cfg = self.config
        kinds = list(TRAINING_KINDS)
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
                images = seq.images[window]
                if cfg.augment:
                    images = augment_photometric(images, self.rng)
                self._queue.append(make_clip(
                    images, seq.intrinsics, depth=seq.depth[window],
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


# -- validation -------------------------------------------------------------------------------


def validation_sequences(config: TrainConfig, count_per_kind: int = 1, frames: int = 12) -> list[tuple[str, TrainingClip]]:
    """Fixed held-out synthetic clips (seeds never used by training) with ground truth."""
    out = []
    for k, kind in enumerate(TRAINING_KINDS):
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


def learning_rate(config: TrainConfig, step: int) -> float:
    """Adam's learning rate at `step` (0-based) of a run of `config.steps`: constant, or a cosine
    from `lr` down to `lr_final` (resumed runs continue the same curve)."""
    if config.lr_final is None:
        return config.lr
    t = min(max(step / max(config.steps, 1), 0.0), 1.0)
    return config.lr_final + 0.5 * (config.lr - config.lr_final) * (1.0 + math.cos(math.pi * t))


def kept_checkpoint(out: Path, step: int) -> Path:
    """Where `--keep-every` keeps the checkpoint of `step`: beside `out`, named by its step."""
    return out.with_name(f"{out.stem}.step{step:06d}{out.suffix}")


def check_out(out: Path, config: TrainConfig, *, resume: bool, overwrite: bool) -> None:
    """Refuse, before any training, to write over a file flowcam did not write or a checkpoint the
    user did not ask to replace: `out` and, with `keep_every`, the step checkpoints beside it.
    `resume` continues `out` (and may rewrite its later step checkpoints: the same run's),
    `overwrite` starts over and replaces flowcam checkpoints, never anything else."""
    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder", "give the checkpoint's file name, e.g. --out flowcam.pt")
    targets = [] if resume else [out]
    if config.keep_every > 0:
        targets += [kept_checkpoint(out, s) for s in range(config.keep_every, config.steps + 1, config.keep_every)]
    for path in targets:
        if not path.exists():
            continue
        step = checkpoint_step(path)
        if step is None:
            raise ConfigError(f"{path} exists and is not a flowcam checkpoint: flowcam never writes over it",
                              "choose another --out")
        if not (overwrite or resume):
            raise ConfigError(f"{path} exists (a flowcam checkpoint at step {step})",
                              "--resume continues it, --overwrite starts over and replaces it, or choose another --out")


def train(out: Path, config: TrainConfig, *, data: Path | None = None, model_config: ModelConfig | None = None,
          resume: bool = False, overwrite: bool = False, init: Path | None = None, imagenet_weights: Path | None = None,
          device: str = "cpu",
          on_step: Callable[[int, dict], None] | None = None, on_validate: Callable[[int, dict], None] | None = None,
          stop: Callable[[], bool] | None = None) -> TrainResult:
    """Train and write checkpoints to `out` (a .pt path; `out` is also the resume point).

    Ctrl-C (SIGINT) finishes the current step, saves a checkpoint and returns with
    ``interrupted=True``. Under torchrun each rank draws different clips; rank 0 writes. An
    existing `out` is continued with `resume`, replaced with `overwrite` (`check_out`)."""
    out = Path(out)
    check_out(out, config, resume=resume, overwrite=overwrite)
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
            lr = learning_rate(config, step)
            for group in optimizer.param_groups:
                group["lr"] = lr
            clip = sources[step % len(sources)].next()
            clip = _to_device(clip, torch_device)
            loss, parts = objective(clip, generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            if torch.isfinite(grad_norm):
                optimizer.step()
            step += 1
            parts.update(loss=float(loss.detach()), step=step, grad_norm=float(grad_norm), lr=lr)
            history.append(parts)
            if on_step is not None and rank == 0:
                on_step(step, parts)
            if validation_clips and config.validate_every and step % config.validate_every == 0:
                validation = validate(model, validation_clips)
                if on_validate is not None:
                    on_validate(step, validation)
            keep = config.keep_every > 0 and step % config.keep_every == 0
            if keep or step % config.checkpoint_every == 0:
                save()
                if keep and rank == 0:
                    shutil.copyfile(out, kept_checkpoint(out, step))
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
