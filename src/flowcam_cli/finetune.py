"""Test-time adaptation (FlowCam §3.5): fine-tune the network's weights on one video.

The encoder, radiance field and confidence MLP are trained on random sub-clips of the video's
own keyframes with the training losses (`flowcam_cli.training.clip_losses`); there are no free
pose or scene variables. Afterwards inference runs again with the adapted weights.
"""

from __future__ import annotations

import random
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch

from .errors import ConfigError
from .model import ClipInputs, FlowCamModel
from .training.losses import LossWeights, TrainConfig, TrainingClip, clip_losses


@dataclass
class FinetuneOptions:
    """Budget and sizes of the adaptation."""

    steps: int | None = 200  # optimisation steps (None: only the time budget)
    time_s: float | None = None  # wall-clock budget in seconds (None: only the steps)
    lr: float = 5e-5  # Adam learning rate (lower than training: small, careful updates)
    clip_frames: int = 6  # keyframes per sub-clip
    rays_per_frame: int = 64
    pose_grid: int = 16
    checkpoint_every: int = 50
    seed: int = 0


@dataclass
class AdaptState:
    step: int = 0
    optimizer: dict | None = None
    losses: list | None = None
    seconds: float = 0.0


class ClipSource:
    """Sub-clips of a whole clip held in memory (what `adapt` draws from; the commands pass
    `network.NetworkClips`, which reads them from disk)."""

    def __init__(self, clip: ClipInputs):
        self.whole = clip
        self.frames = clip.images.shape[0]

    def sub_clip(self, start: int, end: int) -> ClipInputs:
        return self.whole.subset(slice(start, end))


STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


def adapt(
    model: FlowCamModel,
    clip,
    *,
    options: FinetuneOptions = FinetuneOptions(),
    state: AdaptState | None = None,
    reporter=None,
    save: Callable[[FlowCamModel, AdaptState], None] | None = None,
) -> tuple[FlowCamModel, dict]:
    """Fine-tune `model` in place on sub-clips of `clip` (a ClipInputs of all keyframes with the
    intrinsics set, or anything with `frames` and `sub_clip(start, end)`).

    `state` resumes an earlier run (step count, optimizer, loss history); `save(model, state)` is
    called every `checkpoint_every` steps and at the end (also after Ctrl-C, SIGTERM or SIGHUP,
    which stop the loop cleanly: ``interrupted`` is then the signal's number). Returns the
    model in eval mode and a record of the run."""
    source = ClipSource(clip) if isinstance(clip, ClipInputs) else clip
    frames = source.frames
    if frames < 3:
        raise ConfigError("fine-tuning needs at least 3 keyframes")
    if options.steps is None and options.time_s is None:
        raise ConfigError("give a fine-tuning budget: --steps and/or --time")
    length = min(options.clip_frames, frames)
    state = state or AdaptState()
    state.losses = list(state.losses or [])
    config = TrainConfig(rays_per_frame=options.rays_per_frame, pose_grid=options.pose_grid, losses=LossWeights())
    rng = random.Random(options.seed + state.step)
    generator = torch.Generator().manual_seed(options.seed + state.step)
    optimizer = torch.optim.Adam(model.parameters(), lr=options.lr)
    if state.optimizer is not None:
        optimizer.load_state_dict(state.optimizer)

    interrupted = {"flag": False, "signal": None}

    def on_signal(signum, frame):
        interrupted["flag"] = True
        interrupted["signal"] = signum

    previous = {}
    for number in STOP_SIGNALS:
        try:
            previous[number] = signal.signal(number, on_signal)
        except ValueError:  # not the main thread (a worker of some engine): no graceful stop
            pass
    started = time.perf_counter()  # for the running total in `state.seconds` (reset at each save)
    budget_start = started  # for --time: never reset
    target = None if options.steps is None else options.steps
    first_step = state.step
    earlier_seconds = state.seconds
    model.train()
    stage = reporter.stage("finetune", total=target) if reporter is not None else None
    advance = stage.__enter__() if stage is not None else (lambda n=1: None)
    try:
        while not interrupted["flag"]:
            if target is not None and state.step >= target:
                break
            if options.time_s is not None and time.perf_counter() - budget_start >= options.time_s:
                break
            start = rng.randrange(0, frames - length + 1)
            sub = TrainingClip(source.sub_clip(start, start + length))
            loss, parts = clip_losses(model, sub, config, generator=generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            if torch.isfinite(grad_norm):
                optimizer.step()
            state.step += 1
            parts["loss"] = float(loss.detach())
            state.losses.append(parts)
            advance(1)
            if save is not None and state.step % options.checkpoint_every == 0:
                state.optimizer = optimizer.state_dict()
                state.seconds += time.perf_counter() - started
                started = time.perf_counter()
                save(model, state)
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        if stage is not None:
            stage.__exit__(None, None, None)
        state.optimizer = optimizer.state_dict()
        state.seconds += time.perf_counter() - started
        model.eval()
        if save is not None:
            save(model, state)
    this_run = state.losses[first_step:]
    window = max(1, min(10, len(this_run) // 2))  # the first and last steps, never the same ones
    info = {
        "steps": state.step,
        "steps_this_run": state.step - first_step,
        "seconds": round(state.seconds - earlier_seconds, 2),  # this run
        "seconds_total": round(state.seconds, 2),
        "interrupted": interrupted["flag"],
        "interrupted_by": interrupted["signal"],
        "loss_first": sum(p["loss"] for p in this_run[:window]) / window if this_run else None,
        "loss_last": sum(p["loss"] for p in this_run[-window:]) / window if len(this_run) >= 2 else None,
        "loss_window": window,
        "options": asdict(options),
    }
    return model, info
