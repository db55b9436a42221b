"""The network applied to the keyframes (torch): clips at its resolution, the focal-length
sweep, and the windowed feed-forward pass. The stage around them is `inference`.

The network runs at its training resolution (128 px long side for the shipped model) in
windows of `window` keyframes sharing `overlap` keyframes; windows are chained by a Sim(3) fit
on the shared cameras (FlowCam's long-video scheme). Only one window is in memory at a time.
Unknown focal lengths are found by a sweep of field-of-view candidates, seeded by the network's
FOV regressor and scored by the pose-induced flow error on the keyframe pairs with the most
motion, then refined by a golden-section search (bundle adjustment refines it further).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from . import geometry, video
from .arrays import DiskArray
from .errors import GeometryError
from .flow import FlowSet, PairFlow
from .keyframes import window_starts
from .memory import release_memory
from .model import ClipInputs, FlowCamModel, induced_flow_residual


def model_resolution(checkpoint) -> int:
    """The long side the network was trained at (it runs at that size)."""
    train = checkpoint.metadata.get("train_config") or {}
    return int(max(train.get("width", 128), train.get("height", 96)))


def clip_tensors(images: np.ndarray, flows: PairFlow, intrinsics: np.ndarray, device) -> ClipInputs:
    """Numpy keyframes (frame, height, width, 3) uint8 and flows → the network's clip on `device`."""
    return ClipInputs.from_pair_flow(
        images=torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div(255.0).to(device),
        forward_px=torch.from_numpy(flows.forward_px).to(device),
        backward_px=torch.from_numpy(flows.backward_px).to(device),
        forward_valid=torch.from_numpy(flows.forward_valid).to(device),
        backward_valid=torch.from_numpy(flows.backward_valid).to(device),
        intrinsics=torch.from_numpy(np.asarray(intrinsics, np.float32)).to(device),
    )


class NetworkClips:
    """Windows of the keyframes (on disk at the working size) as the network's clips, at the
    checkpoint's resolution, with the working-size intrinsics scaled along. The resized frames
    and flows are kept in memory when they take less than `cache_bytes` (most videos), else
    read and resized per window."""

    def __init__(self, images: DiskArray, flows: FlowSet, checkpoint, device, cache_bytes: float = 100e6):
        self.images = images
        self.flows = flows
        self.device = device
        self.working_size = (images.frame_shape[1], images.frame_shape[0])
        self.size = video.working_size(*self.working_size, model_resolution(checkpoint))  # (width, height)
        self.frames = len(images)
        self.intrinsics: np.ndarray | None = None  # at the working size, for `sub_clip`
        width, height = self.size
        self._cached = self.frames * width * height * (3 + 2 * 8 + 2) < cache_bytes
        self._images = self._flows = None

    def _load(self) -> None:
        """Every keyframe and pair resized, on `runtime.threads()` threads (OpenCV and numpy's casts
        release the GIL)."""
        from concurrent.futures import ThreadPoolExecutor

        from .runtime import threads

        width, height = self.size
        pairs = max(self.frames - 1, 0)
        forward = np.empty((pairs, height, width, 2), np.float32)
        backward = np.empty_like(forward)
        fwd_valid = np.empty((pairs, height, width), bool)
        bwd_valid = np.empty_like(fwd_valid)

        def load_pair(k: int) -> None:
            one = self.flows.pair(k).resized(self.size)
            forward[k], backward[k] = one.forward_px[0], one.backward_px[0]
            fwd_valid[k], bwd_valid[k] = one.forward_valid[0], one.backward_valid[0]

        with ThreadPoolExecutor(threads(), thread_name_prefix="clips") as pool:
            self._images = np.stack(list(pool.map(lambda k: video.resize(self.images[k], self.size), range(self.frames))))
            list(pool.map(load_pair, range(pairs)))
        self._flows = PairFlow(forward, backward, fwd_valid, bwd_valid, self.flows.method)

    def intrinsics_at_model_size(self, intrinsics: np.ndarray | None) -> np.ndarray:
        return np.eye(3) if intrinsics is None else video.scale_intrinsics(intrinsics, self.working_size, self.size)

    def clip(self, start: int, end: int, intrinsics: np.ndarray | None) -> ClipInputs:
        """Keyframes start … end - 1; `intrinsics` at the working size (None: a placeholder)."""
        if self._cached:
            if self._images is None:
                self._load()
            pairs = slice(start, end - 1)
            images = self._images[start:end]
            f = self._flows
            flows = PairFlow(f.forward_px[pairs], f.backward_px[pairs], f.forward_valid[pairs],
                             f.backward_valid[pairs], f.method)
        else:
            images = np.stack([video.resize(im, self.size) for im in self.images[start:end]])
            flows = self.flows.window(start, end).resized(self.size)
        return clip_tensors(images, flows, self.intrinsics_at_model_size(intrinsics), self.device)

    def sub_clip(self, start: int, end: int) -> ClipInputs:
        """For fine-tuning: a clip with the intrinsics set in `intrinsics`."""
        return self.clip(start, end, self.intrinsics)


# -- intrinsics -------------------------------------------------------------------------------

FOCAL_CANDIDATES = 9  # horizontal fields of view from 25° to 120°, log-spaced, plus the regressor's
GOLDEN_STEPS = 6


def _focal_score(model: FlowCamModel, clip: ClipInputs, features, focal: float, size) -> float:
    """Mean robust pose-induced-flow residual (px) with the focal length `focal`."""
    height, width = size
    k = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]], dtype=clip.images.dtype,
                     device=clip.images.device)
    estimate = model.estimate_poses(clip, features, intrinsics=k, grid=16)
    residual, mask = induced_flow_residual(estimate, k)
    error = residual.norm(dim=-1).clamp(max=10.0)  # robust: a wrong match counts at most 10 px
    per_pair = (error * mask).sum(-1) / mask.sum(-1).clamp_min(1)
    moving = (estimate.matched - estimate.pixels).norm(dim=-1).mean(-1) > 0.5  # pairs with motion
    chosen = per_pair[moving] if moving.any() else per_pair
    return float(chosen.mean())


@torch.no_grad()
def estimate_intrinsics(model: FlowCamModel, clip: ClipInputs, reporter=None) -> tuple[np.ndarray, dict]:
    """Focal length (principal point at the centre) of `clip` at its own size, by the sweep
    described in the module docstring. Returns K (3, 3) and a record of the search."""
    height, width = clip.size
    features, coarse = model.encode(clip)
    regressed_fov = float(model.predict_fov_deg(coarse[:1])[0])

    def focal_of(fov_deg):
        return width / 2 / math.tan(math.radians(fov_deg) / 2)

    candidates = sorted({focal_of(f) for f in np.geomspace(25, 120, FOCAL_CANDIDATES)} | {focal_of(regressed_fov)})
    total = len(candidates) + 2 + GOLDEN_STEPS
    stage = reporter.stage("intrinsics", total=total) if reporter is not None else None
    advance = stage.__enter__() if stage is not None else (lambda n=1: None)
    try:
        def score(f):
            value = _focal_score(model, clip, features, f, (height, width))
            advance(1)
            return value

        scores = {f: score(f) for f in candidates}
        best = min(scores, key=scores.get)
        i = candidates.index(best)
        lo, hi = math.log(candidates[max(i - 1, 0)]), math.log(candidates[min(i + 1, len(candidates) - 1)])
        golden = (math.sqrt(5) - 1) / 2
        a, b = hi - golden * (hi - lo), lo + golden * (hi - lo)
        fa, fb = score(math.exp(a)), score(math.exp(b))
        for _ in range(GOLDEN_STEPS):
            if fa < fb:
                hi, b, fb = b, a, fa
                a = hi - golden * (hi - lo)
                fa = score(math.exp(a))
            else:
                lo, a, fa = a, b, fb
                b = lo + golden * (hi - lo)
                fb = score(math.exp(b))
        scores[math.exp(a)], scores[math.exp(b)] = fa, fb
    finally:
        if stage is not None:
            stage.__exit__(None, None, None)
    focal = min(scores, key=scores.get)  # the best focal length actually scored
    fov = math.degrees(2 * math.atan(width / 2 / focal))
    edge = i in (0, len(candidates) - 1)  # the best candidate at an end of the range: no minimum found
    ordered = sorted(scores.items())
    values = np.array([s for _, s in ordered])
    info = {
        "method": "estimated: FOV regressor + focal sweep scored by pose-induced flow error",
        "regressor_fov_deg": regressed_fov,
        "sweep_fov_deg": fov,
        "sweep_at_range_end": bool(edge),
        "sweep_pairs": int(clip.images.shape[0] - 1),
        # how much the best score stands out: near 0 = a flat sweep (the focal length is unreliable)
        "sweep_contrast": float((np.median(values) - values.min()) / max(np.median(values), 1e-9)),
        "sweep": [{"fov_deg": math.degrees(2 * math.atan(width / 2 / f)), "residual_px": s} for f, s in ordered],
    }
    return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]]), info


# -- feed-forward poses and depth -------------------------------------------------------------


@torch.no_grad()
def infer_windows(model: FlowCamModel, clips: NetworkClips, intrinsics: np.ndarray, *, window: int, overlap: int,
                  depth_size: int, reporter=None, use_confidence: bool = True) -> tuple[np.ndarray, np.ndarray, list, dict]:
    """Feed-forward poses and depth for all keyframes, window by window, windows chained by a
    Sim(3) fit on their shared keyframes. Returns world_from_cam (frame, 4, 4) float64, depth
    (frame, hd, wd) float32, the pose source per keyframe and diagnostics. `use_confidence=False`
    weighs every consistent flow match equally (the paper's ablation)."""
    frames = clips.frames
    width, height = clips.size
    starts = window_starts(frames, window, overlap)
    scale = depth_size / max(height, width)
    hd, wd = max(2, round(height * scale)), max(2, round(width * scale))
    ys = (torch.arange(hd, dtype=torch.float32) + 0.5) * height / hd
    xs = (torch.arange(wd, dtype=torch.float32) + 0.5) * width / wd
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    depth_pixels = torch.stack([gx.flatten(), gy.flatten()], -1).to(clips.device)

    world = np.zeros((frames, 4, 4))
    depth = np.zeros((frames, hd, wd), np.float32)
    done = np.zeros(frames, bool)
    grid = model_grid(clips.size, model.config.pose_grid)
    confidence = np.ones((max(frames - 1, 0), *grid), np.float16)
    pair_done = np.zeros(max(frames - 1, 0), bool)
    source = ["network"] * frames
    invalid_pairs: list[int] = []
    alignments = []
    stage = reporter.stage("model", total=frames) if reporter is not None else None
    advance = stage.__enter__() if stage is not None else (lambda n=1: None)
    try:
        for start in starts:
            end = min(start + window, frames)
            sub = clips.clip(start, end, intrinsics)
            features, _ = model.encode(sub)
            estimate = model.estimate_poses(sub, features, use_confidence=use_confidence)
            if estimate.confidence is not None:  # the network's trust in each flow match, consistent or not
                trust = estimate.confidence.reshape(end - start - 1, *grid).float().cpu().numpy()
                for k in np.flatnonzero(~pair_done[start:end - 1]):
                    confidence[start + k] = trust[k]
                pair_done[start:end - 1] = True
            rel = estimate.cam_prev_from_cam.double().cpu().numpy()
            ok = estimate.valid.cpu().numpy()
            for k in np.flatnonzero(~ok):  # an ill-posed pair: assume the motion of its neighbour
                if start + int(k) + 1 not in invalid_pairs:  # windows overlap: count each pair once
                    invalid_pairs.append(start + int(k) + 1)
                neighbours = [j for j in (k - 1, k + 1) if 0 <= j < len(ok) and ok[j]]
                rel[k] = rel[neighbours[0]] if neighbours else np.eye(4)
            local = geometry.chain_relative(torch.from_numpy(rel)).numpy()
            shared = np.flatnonzero(done[start:end])
            chained = "first" if len(shared) == 0 else "sim3"
            if len(shared) == 0:
                a_from_b = np.eye(4)
            else:
                try:
                    a_from_b = geometry.sim3_from_shared_frames(torch.from_numpy(world[start + shared]),
                                                                torch.from_numpy(local[shared])).numpy()
                except GeometryError:  # shared cameras at one place (rotation only): rigid, scale 1
                    a_from_b = world[start + shared[0]] @ np.linalg.inv(local[shared[0]])
                    chained = "rigid, scale 1 (the shared cameras did not move)"
            s = float(np.cbrt(np.linalg.det(a_from_b[:3, :3])))
            alignments.append({"start": start, "end": end, "scale": s, "chained": chained})
            placed = geometry.apply_sim3(torch.from_numpy(a_from_b), torch.from_numpy(local)).numpy()
            new = np.flatnonzero(~done[start:end])
            if len(new):
                pixels = depth_pixels.expand(len(new), -1, -1)
                rendered = model.render_single(features[new], sub.images[new], pixels, sub.intrinsics)
                z = rendered.depth.reshape(len(new), hd, wd).float().cpu().numpy() * s
                opacity = rendered.opacity.reshape(len(new), hd, wd).float().cpu().numpy()
                z[opacity < 0.5] = 0.0  # rays mostly passing the far plane hit nothing: invalid
                for j, k in enumerate(new):
                    world[start + k] = placed[k]
                    depth[start + k] = z[j]
                done[start + new] = True
                advance(len(new))
            del sub, features, estimate
            release_memory()
    finally:
        if stage is not None:
            stage.__exit__(None, None, None)
    for pair in invalid_pairs:
        source[pair] = "neighbour motion (the pose solve was ill-posed)"
    return world, depth, source, {"windows": alignments, "invalid_pairs": invalid_pairs}, confidence


def model_grid(size: tuple[int, int], long_side: int) -> tuple[int, int]:
    """(rows, cols) of the pose solve's pixel grid (`model.grid_pixels`) on an image of (width, height)."""
    width, height = size
    return max(2, round(long_side * height / max(height, width))), max(2, round(long_side * width / max(height, width)))
