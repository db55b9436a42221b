"""Training the FlowCam network (what `flowcam train` runs), and the synthetic scenes it and
the tests draw on. Not needed to estimate poses; `flowcam_cli.finetune` uses only `losses`.

- `losses`: the self-supervised losses of one clip (and `make_clip`, `TrainConfig`);
- `loop`: clip sources, validation, the training loop;
- `synthetic`: the CPU ray-caster with exact ground truth.

Names of `losses` and `loop` are available here too (imported on first use).
"""

from __future__ import annotations

_LOSSES = ("LossWeights", "TrainConfig", "TrainingClip", "make_clip", "context_indices", "clip_losses")
_LOOP = ("SyntheticClips", "VideoClips", "validation_sequences", "validate", "ClipObjective", "TrainResult", "train")


def __getattr__(name: str):
    if name in _LOSSES:
        from . import losses

        return getattr(losses, name)
    if name in _LOOP:
        from . import loop

        return getattr(loop, name)
    raise AttributeError(f"module 'flowcam_cli.training' has no attribute {name!r}")
