"""The FlowCam network: encoder, pixelNeRF radiance field, flow confidence, field-of-view head.

One module, longer than most: the network's parts are read together (their shapes meet).
One clip forward pass (FlowCam, Smith et al. 2023):

1. the encoder turns RGB + flow channels into pixel-aligned features per frame;
2. the single-view radiance field renders, for evenly spaced pixels of every frame, the expected
   surface point in that frame's own camera;
3. the backward optical flow pairs each pixel of frame t with a pixel of frame t-1, giving 3D
   correspondences (scene flow) between the two cameras;
4. the confidence MLP weighs each correspondence;
5. weighted Procrustes gives ``cam_{t-1}_from_cam_t`` in closed form; chaining gives the
   trajectory with frame 0 at the identity.

The poses are functions of depth, flow and weights — never free parameters — so the losses
(`flowcam_cli.training`) train everything end to end.

Shapes use the vocabulary ``frame``, ``pair``, ``point``, ``sample``, ``height``, ``width``.
Images are float in [0, 1], (frame, 3, height, width). Intrinsics are (3, 3) in pixels of the
images the model sees. Depth is z-depth. The sampling is in z, so the expected z-depth is the
compositing of the sample z values (never a distance along the ray).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import DEFAULT_CHECKPOINT, geometry
from .errors import CheckpointError, ConfigError

CHECKPOINT_FORMAT = "flowcam-cli/checkpoint"
CHECKPOINT_VERSION = 1
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ModelConfig:
    """Sizes of the network; stored inside every checkpoint."""

    encoder: str = "small"  # "small" (trains on a CPU) or "resnet34" (pixelNeRF's backbone)
    widths: tuple[int, ...] = (32, 48, 64, 96)  # small encoder: channels at 1/2, 1/4, 1/8, 1/16
    feature_dim: int = 64  # pixel-aligned feature size
    mlp_width: int = 64  # radiance-field MLP (paper: 6 layers, 64 wide, first four conditioned)
    mlp_layers: int = 6
    conditioned_layers: int = 4
    samples: int = 32  # samples per ray, log-spaced in z between near and far
    near: float = 0.3
    far: float = 60.0
    pe_frequencies: int = 6  # positional-encoding octaves of the sample coordinates
    confidence_width: int = 64
    pose_grid: int = 32  # evenly spaced pixels along the long side for the pose solve
    fov_range_deg: tuple[float, float] = (20.0, 120.0)  # horizontal field of view the head predicts

    @staticmethod
    def from_dict(values: dict) -> ModelConfig:
        known = {f.name for f in fields(ModelConfig)}
        unknown = set(values) - known
        if unknown:
            raise CheckpointError(f"checkpoint config has unknown fields {sorted(unknown)}", "made by a newer flowcam?")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return ModelConfig(**values)


# -- encoders ---------------------------------------------------------------------------------

FLOW_CHANNELS = 6  # flow to previous and next keyframe (2 + 2) and their validity masks (1 + 1)


def flow_channels(
    flow_to_prev: Tensor, flow_to_next: Tensor, valid_to_prev: Tensor, valid_to_next: Tensor
) -> Tensor:
    """(frame, height, width, 2) flows in pixels and (frame, height, width) masks → the encoder's
    extra input (frame, 6, height, width). Flow is divided by the image diagonal / 10, so 10 %
    of the diagonal reads as 1."""
    height, width = flow_to_prev.shape[1:3]
    scale = 10.0 / math.hypot(height, width)
    return torch.cat(
        [
            flow_to_prev.permute(0, 3, 1, 2) * scale,
            flow_to_next.permute(0, 3, 1, 2) * scale,
            valid_to_prev[:, None].to(flow_to_prev.dtype),
            valid_to_next[:, None].to(flow_to_prev.dtype),
        ],
        dim=1,
    )


def _norm(channels: int) -> nn.Module:
    return nn.GroupNorm(min(8, channels), channels)  # independent of the batch: no BatchNorm surprises


def _block_layers(c_in: int, c_out: int, stride: int, norm) -> tuple:
    """A residual block's layers: two 3x3 convolutions with their norms, and the skip's 1x1
    projection with its norm where the shape changes (else None). Both blocks below are built
    from it; they keep their own parameter names (the shipped and torchvision checkpoints')."""
    conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
    norm1 = norm(c_out)
    conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
    norm2 = norm(c_out)
    skip = (nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), norm(c_out))
            if stride != 1 or c_in != c_out else None)
    return conv1, norm1, conv2, norm2, skip


class _ResBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1, self.norm1, self.conv2, self.norm2, skip = _block_layers(c_in, c_out, stride, _norm)
        self.skip = skip if skip is not None else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.skip(x))


class SmallEncoder(nn.Module):
    """A four-scale residual CNN whose scales are upsampled to 1/2 resolution and fused."""

    def __init__(self, in_channels: int, widths: tuple[int, ...], feature_dim: int):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(in_channels, widths[0], 5, 2, 2, bias=False), _norm(widths[0]), nn.ReLU())
        self.stages = nn.ModuleList(
            [_ResBlock(widths[i], widths[i + 1], 2) for i in range(len(widths) - 1)]
        )
        self.refine = _ResBlock(widths[0], widths[0], 1)
        self.fuse = nn.Conv2d(sum(widths), feature_dim, 1)
        self.global_dim = widths[-1]

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(frame, in, height, width) → features (frame, feature_dim, ~height/2, ~width/2) and the
        coarsest map (frame, widths[-1], ...) for global heads."""
        y = self.refine(self.stem(x))
        maps = [y]
        for stage in self.stages:
            maps.append(stage(maps[-1]))
        size = maps[0].shape[-2:]
        up = [maps[0]] + [F.interpolate(m, size=size, mode="bilinear", align_corners=False) for m in maps[1:]]
        return self.fuse(torch.cat(up, 1)), maps[-1]


class _FrozenBatchNorm(nn.Module):
    """BatchNorm with fixed statistics (ImageNet weights), same state-dict keys as torchvision."""

    def __init__(self, channels: int):
        super().__init__()
        self.register_buffer("weight", torch.ones(channels))
        self.register_buffer("bias", torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: Tensor) -> Tensor:
        scale = self.weight * (self.running_var + 1e-5).rsqrt()
        return x * scale[None, :, None, None] + (self.bias - self.running_mean * scale)[None, :, None, None]


class _BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1, self.bn1, self.conv2, self.bn2, self.downsample = _block_layers(c_in, c_out, stride,
                                                                                   _FrozenBatchNorm)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNet34Encoder(nn.Module):
    """pixelNeRF's backbone: ResNet34 conv1 … layer3 upsampled to 1/2 resolution and fused.

    Parameter names match torchvision's ``resnet34`` so `load_imagenet_backbone` can read its
    ImageNet weights from a local file; the extra flow channels of conv1 start at zero."""

    def __init__(self, in_channels: int, feature_dim: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = _FrozenBatchNorm(64)
        blocks = (3, 4, 6)
        widths = (64, 128, 256)
        c_in = 64
        for i, (count, c_out) in enumerate(zip(blocks, widths)):
            stride = 1 if i == 0 else 2
            layer = [_BasicBlock(c_in, c_out, stride)] + [_BasicBlock(c_out, c_out, 1) for _ in range(count - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
            c_in = c_out
        self.fuse = nn.Conv2d(64 + 64 + 128 + 256, feature_dim, 1)
        self.global_dim = 256

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        c1 = F.relu(self.bn1(self.conv1(x)))
        l1 = self.layer1(F.max_pool2d(c1, 3, 2, 1))
        l2 = self.layer2(l1)
        l3 = self.layer3(l2)
        size = c1.shape[-2:]
        up = [c1] + [F.interpolate(m, size=size, mode="bilinear", align_corners=False) for m in (l1, l2, l3)]
        return self.fuse(torch.cat(up, 1)), l3

    def load_imagenet_backbone(self, path: str | Path) -> None:
        """Load torchvision resnet34 ImageNet weights (a local .pth) into conv1…layer3."""
        try:
            state = torch.load(Path(path), map_location="cpu", weights_only=True)
        except Exception as exc:
            raise CheckpointError(f"cannot read ImageNet weights {path}: {exc}") from None
        if not isinstance(state, dict):
            raise CheckpointError(f"{path} is not a state dict")
        wanted = {k for k in self.state_dict() if not k.startswith("fuse.")}
        picked = {k: v for k, v in state.items() if k in wanted}
        missing = sorted(wanted - set(picked))
        if missing:
            raise CheckpointError(f"{path} is not a torchvision resnet34 state dict", f"missing {missing[:4]}…")
        conv1 = self.conv1.weight.detach().clone()
        conv1.zero_()
        conv1[:, :3] = picked["conv1.weight"]
        picked["conv1.weight"] = conv1
        own = self.state_dict()
        own.update(picked)
        self.load_state_dict(own)


# -- radiance field ---------------------------------------------------------------------------


def positional_encoding(x: Tensor, octaves: int) -> Tensor:
    """(..., d) → (..., d * (2 * octaves + 1))."""
    freqs = (2.0 ** torch.arange(octaves, dtype=x.dtype, device=x.device)) * math.pi
    angles = x[..., None] * freqs
    return torch.cat([x, torch.sin(angles).flatten(-2), torch.cos(angles).flatten(-2)], -1)


class RadianceField(nn.Module):
    """pixelNeRF MLP with additive conditioning: density and colour of points seen by context views.

    A point is described in a context camera by (x/z, y/z, normalised log z); the context's
    feature and colour at the point's projection are added to the first `conditioned_layers`
    hidden states. With several contexts, hidden states are averaged (over the contexts that see
    the point) after the conditioned layers."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        width = config.mlp_width
        self.config = config
        self.inp = nn.Linear(3 * (2 * config.pe_frequencies + 1), width)
        self.cond = nn.ModuleList(nn.Linear(config.feature_dim + 3, width) for _ in range(config.conditioned_layers))
        self.layers = nn.ModuleList(nn.Linear(width, width) for _ in range(config.mlp_layers - 1))
        self.out = nn.Linear(width, 4)

    def coordinates(self, points: Tensor) -> Tensor:
        z = points[..., 2:3].clamp_min(1e-4)
        log_range = math.log(self.config.far) - math.log(self.config.near)
        s = (torch.log(z) - math.log(self.config.near)) / log_range * 2 - 1
        return positional_encoding(torch.cat([points[..., :2] / z, s], -1), self.config.pe_frequencies)

    def conditioned(self, points: Tensor, condition: Tensor) -> Tensor:
        """points (..., sample, 3) in the context camera; condition (..., [sample or 1], feature+3).

        relu(W (h + A c) + b) is computed as relu(W h + (W A c + b)): the conditioning term is
        formed at the condition's shape (once per ray for a single view), not per sample. The sum
        and the relu work in place on the product (the same numbers, autograd included: neither
        the product nor the sum is kept for the backward pass), so each layer writes one
        (ray, sample, width) tensor, not three: this memory traffic, not the products, was most
        of a render's time."""
        return self._condition(self.inp(self.coordinates(points)), condition)

    def along_rays(self, directions: Tensor, z: Tensor, condition: Tensor) -> Tensor:
        """`conditioned` for the points directions[:, None] * z[..., None] of rays (ray, 3) whose
        directions have z = 1 (a view rendered in its own camera): x/z and y/z are then the
        ray's own, and only the log depth varies along it, so the input layer is a term per ray
        plus a term per sample, not a product per (ray, sample). z: (ray, sample), or (1, sample)
        where every ray has the same samples; condition (ray, 1, feature+3). The same numbers up
        to float rounding (the input layer's sum is split in two)."""
        octaves = self.config.pe_frequencies
        weight = self.inp.weight  # columns: (x, y, s), then sin and cos of each coordinate's octaves
        sin = [range(3 + d * octaves, 3 + (d + 1) * octaves) for d in range(3)]
        cos = [range(3 + (3 + d) * octaves, 3 + (4 + d) * octaves) for d in range(3)]
        on_ray = [0, 1, *sin[0], *sin[1], *cos[0], *cos[1]]
        on_depth = [2, *sin[2], *cos[2]]
        per_ray = F.linear(positional_encoding(directions[:, :2], octaves), weight[:, on_ray], self.inp.bias)
        log_range = math.log(self.config.far) - math.log(self.config.near)
        s = (torch.log(z.clamp_min(1e-4)) - math.log(self.config.near)) / log_range * 2 - 1
        per_sample = F.linear(positional_encoding(s[..., None], octaves), weight[:, on_depth])
        return self._condition(per_ray[:, None, :] + per_sample, condition)

    def _condition(self, h: Tensor, condition: Tensor) -> Tensor:
        for i in range(self.config.conditioned_layers):
            layer = self.layers[i]
            shift = F.linear(self.cond[i](condition), layer.weight, layer.bias)
            h = torch.matmul(h, layer.weight.t())
            h += shift
            h.relu_()
        return h

    def head(self, h: Tensor) -> tuple[Tensor, Tensor]:
        for layer in self.layers[self.config.conditioned_layers :]:
            h = layer(h).relu_()
        raw = self.out(h)
        return F.softplus(raw[..., 0] - 1.0), torch.sigmoid(raw[..., 1:])


@dataclass
class RenderOutput:
    """Per ray: colour (..., 3), expected surface point (..., 3) in the ray's camera, z-depth (...),
    opacity before the far plane (...)."""

    rgb: Tensor
    surface: Tensor
    depth: Tensor
    opacity: Tensor


def sample_depths(config: ModelConfig, rays: int, *, jitter: bool, like: Tensor) -> Tensor:
    """(rays, sample) z values log-spaced in [near, far]; stratified jitter when training. The last
    sample sits at `far` and absorbs whatever the ray has not hit (a background)."""
    edges = torch.linspace(math.log(config.near), math.log(config.far), config.samples, dtype=like.dtype, device=like.device)
    lo, hi = edges[:-1], edges[1:]
    u = torch.rand(rays, config.samples - 1, dtype=like.dtype, device=like.device) if jitter else torch.full(
        (rays, config.samples - 1), 0.5, dtype=like.dtype, device=like.device
    )
    z = torch.exp(lo + (hi - lo) * u)
    return torch.cat([z, torch.full((rays, 1), config.far, dtype=like.dtype, device=like.device)], -1)


def composite(sigma: Tensor, rgb: Tensor, z: Tensor, points: Tensor, ray_length: Tensor) -> RenderOutput:
    """Alpha compositing along rays. sigma (ray, sample), rgb (ray, sample, 3), z (ray, sample),
    points (ray, sample, 3), ray_length (ray,): distance per unit of z (|K⁻¹ p|)."""
    delta = torch.cat([z[:, 1:] - z[:, :-1], torch.full_like(z[:, :1], 1e10)], -1) * ray_length[:, None]
    alpha = 1.0 - torch.exp(-sigma * delta)
    alpha = torch.cat([alpha[:, :-1], torch.ones_like(alpha[:, :1])], -1)  # the far sample is opaque
    transmittance = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1] + 1e-10], -1), -1)
    weights = transmittance * alpha
    return RenderOutput(
        rgb=(weights[..., None] * rgb).sum(1),
        surface=(weights[..., None] * points).sum(1),
        depth=(weights * z).sum(1),
        opacity=weights[:, :-1].sum(1),
    )


def lookup(maps: Tensor, pixels: Tensor, image_size: tuple[int, int], mode: str = "bilinear") -> Tensor:
    """Bilinear lookup of maps (frame, C, h', w') that cover an image of (height, width) at
    pixels (frame, point, 2) given in that image's pixels (x, y; centres at +0.5)
    → (frame, point, C). Outside the image: border values."""
    height, width = image_size
    grid = torch.stack([pixels[..., 0] / width * 2 - 1, pixels[..., 1] / height * 2 - 1], -1)
    out = F.grid_sample(maps, grid[:, :, None], mode=mode, padding_mode="border", align_corners=False)
    return out[..., 0].permute(0, 2, 1)


# -- the network ------------------------------------------------------------------------------


@dataclass
class ClipInputs:
    """What the network sees of a clip (all tensors on one device, one dtype)."""

    images: Tensor  # (frame, 3, height, width) in [0, 1]
    flow_to_prev: Tensor  # (frame, height, width, 2) px; frame t → t-1 (zeros for frame 0)
    flow_to_next: Tensor  # (frame, height, width, 2) px; frame t → t+1 (zeros for the last)
    valid_to_prev: Tensor  # (frame, height, width) bool, forward-backward consistent
    valid_to_next: Tensor
    intrinsics: Tensor  # (3, 3) px at (height, width)

    @property
    def size(self) -> tuple[int, int]:
        return self.images.shape[-2], self.images.shape[-1]

    @staticmethod
    def from_pair_flow(images: Tensor, forward_px: Tensor, backward_px: Tensor, forward_valid: Tensor,
                       backward_valid: Tensor, intrinsics: Tensor) -> ClipInputs:
        """Build from per-pair flows (pair i joins frames i and i+1, see `flowcam_cli.flow`)."""
        zeros = torch.zeros_like(forward_px[:1])
        false = torch.zeros_like(forward_valid[:1])
        return ClipInputs(
            images=images,
            flow_to_prev=torch.cat([zeros, backward_px]),
            flow_to_next=torch.cat([forward_px, zeros]),
            valid_to_prev=torch.cat([false, backward_valid]),
            valid_to_next=torch.cat([forward_valid, false]),
            intrinsics=intrinsics,
        )

    def subset(self, frames: slice) -> ClipInputs:
        """A sub-clip; flows at its ends that point outside it are zeroed."""
        out = ClipInputs(
            self.images[frames], self.flow_to_prev[frames].clone(), self.flow_to_next[frames].clone(),
            self.valid_to_prev[frames].clone(), self.valid_to_next[frames].clone(), self.intrinsics,
        )
        out.flow_to_prev[0] = 0
        out.valid_to_prev[0] = False
        out.flow_to_next[-1] = 0
        out.valid_to_next[-1] = False
        return out


@dataclass
class PoseEstimate:
    """Output of the pose solve of a clip."""

    cam_prev_from_cam: Tensor  # (pair, 4, 4): cam_{t-1} from cam_t, t = 1 … frame-1
    world_from_cam: Tensor  # (frame, 4, 4), frame 0 = identity
    pixels: Tensor  # (point, 2) evenly spaced pixels of frame t used in the solve
    matched: Tensor  # (pair, point, 2) their flow-matched pixels in frame t-1
    surface: Tensor  # (pair, point, 3) surface points of frame t (in cam_t)
    surface_prev: Tensor  # (pair, point, 3) surface points of frame t-1 at the matches (in cam_{t-1})
    weights: Tensor  # (pair, point) in [0, 1]: confidence × flow validity
    flow_valid: Tensor  # (pair, point) bool: forward-backward consistent, inside frame t-1
    valid: Tensor  # (pair,) bool: the solve was well posed
    confidence: Tensor | None = None  # (pair, point) the confidence MLP's trust alone (None: not used)


def grid_pixels(size: tuple[int, int], long_side: int, *, like: Tensor) -> Tensor:
    """Evenly spaced pixel centres covering an image of (height, width): (point, 2) as (x, y)."""
    height, width = size
    cols = max(2, round(long_side * width / max(height, width)))
    rows = max(2, round(long_side * height / max(height, width)))
    xs = (torch.arange(cols, dtype=like.dtype, device=like.device) + 0.5) * width / cols
    ys = (torch.arange(rows, dtype=like.dtype, device=like.device) + 0.5) * height / rows
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([x.flatten(), y.flatten()], -1)


class FlowCamModel(nn.Module):
    """Encoder + radiance field + confidence MLP + field-of-view head."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config = config or ModelConfig()
        in_channels = 3 + FLOW_CHANNELS
        if config.encoder == "small":
            self.encoder = SmallEncoder(in_channels, config.widths, config.feature_dim)
        elif config.encoder == "resnet34":
            self.encoder = ResNet34Encoder(in_channels, config.feature_dim)
        else:
            raise CheckpointError(f"unknown encoder {config.encoder!r}", "use 'small' or 'resnet34'")
        self.field = RadianceField(config)
        w = config.confidence_width
        self.confidence = nn.Sequential(
            nn.Linear(2 * config.feature_dim + 2, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU(), nn.Linear(w, 1)
        )
        g = self.encoder.global_dim
        self.fov_head = nn.Sequential(nn.Linear(g, 64), nn.ReLU(), nn.Linear(64, 1))
        self.register_buffer("rgb_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # -- encoding ---------------------------------------------------------------------------
    def encode(self, clip: ClipInputs, chunk: int = 4) -> tuple[Tensor, Tensor]:
        """Pixel-aligned features (frame, feature_dim, h/2, w/2) and the coarse global map.

        Without gradients the frames go through the encoder `chunk` at a time (every layer is
        per frame), so the activations of a whole window are never in memory at once."""
        x = torch.cat(
            [
                (clip.images - self.rgb_mean) / self.rgb_std,
                flow_channels(clip.flow_to_prev, clip.flow_to_next, clip.valid_to_prev, clip.valid_to_next),
            ],
            1,
        )
        if torch.is_grad_enabled() or x.shape[0] <= chunk:
            return self.encoder(x)
        parts = [self.encoder(x[i : i + chunk]) for i in range(0, x.shape[0], chunk)]
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])

    def predict_fov_deg(self, coarse: Tensor) -> Tensor:
        """Horizontal field of view (frame,) in degrees from the coarse maps (frame, C, h, w)."""
        lo, hi = self.config.fov_range_deg
        return lo + (hi - lo) * torch.sigmoid(self.fov_head(coarse.mean((-2, -1)))[..., 0])

    # -- rendering --------------------------------------------------------------------------
    def render_single(self, features: Tensor, images: Tensor, pixels: Tensor, intrinsics: Tensor, *,
                      jitter: bool = False, chunk: int = 512) -> RenderOutput:
        """Render pixels (frame, point, 2) of each frame from its own features (single-view
        pixelNeRF) in its own camera. Chunked over rays, so memory stays bounded (512 a chunk: faster
        here than 1024, the same numbers; benchmarks/README.md "Time within the stages")."""
        frames, points = pixels.shape[:2]
        size = images.shape[-2:]
        condition = torch.cat([lookup(features, pixels, size), lookup(images, pixels, size)], -1)
        directions = _ray_directions(pixels, intrinsics)  # (frame, point, 3) with z = 1
        flat_dir = directions.reshape(-1, 3)
        flat_cond = condition.reshape(-1, condition.shape[-1])
        outputs = []
        for start in range(0, flat_dir.shape[0], chunk):
            d = flat_dir[start : start + chunk]
            z = sample_depths(self.config, d.shape[0], jitter=jitter, like=d)
            pts = d[:, None, :] * z[..., None]
            h = self.field.along_rays(d, z if jitter else z[:1], flat_cond[start : start + chunk, None, :])
            sigma, rgb = self.field.head(h)
            outputs.append(composite(sigma, rgb, z, pts, d.norm(dim=-1)))
        return _stack_renders(outputs, (frames, points))

    def render_multi(self, features: Tensor, images: Tensor, context_from_target: Tensor, pixels: Tensor,
                     intrinsics: Tensor, *, context_intrinsics: Tensor | None = None, jitter: bool = False,
                     chunk: int = 1024) -> RenderOutput:
        """Render pixels (target, point, 2) of target cameras from several context views.

        features/images: of the contexts (context, ...); context_from_target (target, context, 4, 4);
        intrinsics: the targets'; context_intrinsics: the contexts' at the size of `images`
        (default: the same)."""
        context_intrinsics = intrinsics if context_intrinsics is None else context_intrinsics
        targets, points = pixels.shape[:2]
        contexts = features.shape[0]
        size = images.shape[-2:]
        directions = _ray_directions(pixels, intrinsics)
        outputs = []
        flat_dir = directions.reshape(-1, 3)
        target_of_ray = torch.arange(targets, device=pixels.device).repeat_interleave(points)
        for start in range(0, flat_dir.shape[0], chunk):
            d = flat_dir[start : start + chunk]
            owner = target_of_ray[start : start + chunk]
            z = sample_depths(self.config, d.shape[0], jitter=jitter, like=d)
            pts = d[:, None, :] * z[..., None]  # (ray, sample, 3) in the target camera
            hidden, seen = 0.0, 0.0
            for c in range(contexts):
                transform = context_from_target[owner, c]  # (ray, 4, 4)
                pts_c = pts @ transform[:, :3, :3].transpose(-1, -2) + transform[:, None, :3, 3]
                pix, depth_c = geometry.project_points(pts_c, context_intrinsics)
                inside = (
                    (depth_c > 1e-3) & (pix[..., 0] >= 0) & (pix[..., 0] <= size[1]) & (pix[..., 1] >= 0) & (pix[..., 1] <= size[0])
                ).to(d.dtype)
                flat_pix = pix.reshape(1, -1, 2)
                cond = torch.cat(
                    [lookup(features[c : c + 1], flat_pix, size), lookup(images[c : c + 1], flat_pix, size)], -1
                ).reshape(pts.shape[0], pts.shape[1], -1)
                h = self.field.conditioned(pts_c, cond)
                hidden = hidden + h * inside[..., None]
                seen = seen + inside
            hidden = hidden / seen.clamp_min(1.0)[..., None]
            sigma, rgb = self.field.head(hidden)
            sigma = sigma * (seen > 0).to(sigma.dtype)  # space no context sees is empty
            outputs.append(composite(sigma, rgb, z, pts, d.norm(dim=-1)))
        return _stack_renders(outputs, (targets, points))

    # -- poses ------------------------------------------------------------------------------
    def flow_confidence(self, features: Tensor, size, pixels: Tensor, matched: Tensor) -> Tensor:
        """Confidence (pair, point) in [0, 1] of correspondences pixels (pair, point, 2) in frame
        t ↔ matched (pair, point, 2) in frame t-1."""
        feat_t = lookup(features[1:], pixels, size)
        feat_prev = lookup(features[:-1], matched, size)
        height, width = size
        motion = (matched - pixels) / math.hypot(height, width) * 10.0
        logits = self.confidence(torch.cat([feat_t, feat_prev, motion], -1))[..., 0]
        return torch.sigmoid(logits)

    def estimate_poses(self, clip: ClipInputs, features: Tensor, *, jitter: bool = False,
                       use_confidence: bool = True, intrinsics: Tensor | None = None,
                       grid: int | None = None) -> PoseEstimate:
        """Weighted Procrustes between consecutive frames on evenly spaced pixels (deterministic).

        `intrinsics` overrides the clip's (the focal sweep); `grid` the config's pose_grid."""
        intrinsics = clip.intrinsics if intrinsics is None else intrinsics
        size = clip.size
        frames = clip.images.shape[0]
        grid = grid_pixels(size, grid or self.config.pose_grid, like=clip.images)  # (point, 2)
        pixels = grid.expand(frames - 1, -1, -1)
        flow = lookup(clip.flow_to_prev[1:].permute(0, 3, 1, 2), pixels, size)  # (pair, point, 2)
        matched = pixels + flow
        valid = lookup(clip.valid_to_prev[1:, None].to(grid.dtype), pixels, size, mode="nearest")[..., 0] > 0.5
        height, width = size
        inside = (matched[..., 0] > 0) & (matched[..., 0] < width) & (matched[..., 1] > 0) & (matched[..., 1] < height)
        valid = valid & inside
        current = self.render_single(features[1:], clip.images[1:], pixels, intrinsics, jitter=jitter)
        previous = self.render_single(features[:-1], clip.images[:-1], matched, intrinsics, jitter=jitter)
        confidence = self.flow_confidence(features, size, pixels, matched) if use_confidence else None
        weights = valid.to(grid.dtype) if confidence is None else confidence * valid.to(confidence.dtype)
        prev_from_cam, ok = geometry.weighted_procrustes(
            current.surface, previous.surface, weights, raise_on_degenerate=False
        )
        return PoseEstimate(
            cam_prev_from_cam=prev_from_cam,
            world_from_cam=geometry.chain_relative(prev_from_cam),
            pixels=grid,
            matched=matched,
            surface=current.surface,
            surface_prev=previous.surface,
            weights=weights,
            flow_valid=valid,
            valid=ok,
            confidence=confidence,
        )


def induced_flow_residual(estimate: PoseEstimate, intrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Pose-induced flow minus optical flow at the pose-solve pixels: frame t's surface moved by
    ``cam_{t-1}_from_cam_t`` and projected into frame t-1, against the flow match.
    Returns the residual (pair, point, 2) in pixels and where it is meaningful (pair, point)."""
    moved = geometry.transform_points(estimate.cam_prev_from_cam, estimate.surface)
    projected, z = geometry.project_points(moved, intrinsics)
    return projected - estimate.matched, estimate.flow_valid & (z > 1e-3)


def _ray_directions(pixels: Tensor, intrinsics: Tensor) -> Tensor:
    """Pixels (..., 2) → camera-frame directions (..., 3) with z = 1."""
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    x = (pixels[..., 0] - cx) / fx
    y = (pixels[..., 1] - cy) / fy
    return torch.stack([x, y, torch.ones_like(x)], -1)


def _stack_renders(outputs: list[RenderOutput], shape: tuple[int, ...]) -> RenderOutput:
    cat = {f.name: torch.cat([getattr(o, f.name) for o in outputs]) for f in fields(RenderOutput)}
    return RenderOutput(**{k: v.reshape(*shape, *v.shape[1:]) for k, v in cat.items()})


# -- checkpoints ------------------------------------------------------------------------------


@dataclass
class Checkpoint:
    """A model with what was recorded about its training."""

    model: FlowCamModel
    step: int = 0
    metadata: dict = field(default_factory=dict)
    optimizer_state: dict | None = None


def save_checkpoint(path: Path, model: FlowCamModel, *, step: int = 0, metadata: dict | None = None,
                    optimizer_state: dict | None = None, half: bool = False) -> None:
    """Write atomically (temporary file, then rename). `half` stores float weights as float16
    (for the shipped model: half the size, loads back as float32)."""
    state = {k: (v.half() if half and v.is_floating_point() else v).cpu() for k, v in model.state_dict().items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": asdict(model.config),
        "state_dict": state,
        "step": step,
        "metadata": metadata or {},
    }
    if optimizer_state is not None:
        payload["optimizer"] = optimizer_state
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def checkpoint_step(path: str | Path) -> int | None:
    """The step of the flowcam checkpoint at `path`, or None where no flowcam checkpoint is there
    (a missing file, another program's, a damaged one). Reads the payload memory-mapped where it
    can, without building the network."""
    for mmap in (True, False):
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
        except Exception:
            continue
        if isinstance(payload, dict) and payload.get("format") == CHECKPOINT_FORMAT:
            return int(payload.get("step", 0))
        return None
    return None


def load_checkpoint(path: str | Path | None = None, *, device: str | torch.device = "cpu") -> Checkpoint:
    """Load a checkpoint (the shipped default when `path` is None) onto `device`, strictly: any
    missing or unexpected key is a CheckpointError naming them."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        hint = "reinstall flowcam-cli" if path == DEFAULT_CHECKPOINT else "check the --model path"
        raise CheckpointError(f"model checkpoint not found: {path}", hint)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a flowcam-cli checkpoint")
    if payload.get("version", 0) > CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {payload['version']}, this flowcam reads up to {CHECKPOINT_VERSION}",
            "upgrade flowcam-cli",
        )
    try:
        model = FlowCamModel(ModelConfig.from_dict(payload["config"]))
        state = {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
    except (KeyError, TypeError, AttributeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {path} is damaged or incomplete ({exc.__class__.__name__}: {exc})") from None
    own = set(model.state_dict())
    missing, unexpected = sorted(own - set(state)), sorted(set(state) - own)
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint {path} does not match the network: {len(missing)} missing keys "
            f"{missing[:5]}, {len(unexpected)} unexpected keys {unexpected[:5]}",
            "was it written by another version of flowcam-cli?",
        )
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {path} does not match the network: {str(exc).splitlines()[0]}") from None
    model.to(device).eval()
    return Checkpoint(model, int(payload.get("step", 0)), payload.get("metadata", {}), payload.get("optimizer"))


def resolve_device(name: str = "auto") -> torch.device:
    """'auto' → CUDA when available, else CPU; otherwise the named device (checked)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"--device {name!r} is not a device", "use auto, cpu, cuda or cuda:N") from None
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {name!r} is not supported", "use auto, cpu, cuda or cuda:N")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for but no CUDA device is available", "use --device cpu")
    return device
