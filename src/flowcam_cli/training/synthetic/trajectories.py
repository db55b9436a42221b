"""Camera paths through a scene (forward, orbit, pan, shake, handheld, curve, static), a rendered sequence
(optionally with rotational motion blur and a rolling shutter),
and its ground truth written in the layout of the shared test sequences
(`flowcam_cli.training.synthetic`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowcam_cli.errors import ConfigError, ExportError

from .rendering import render_views
from .scenes import Scene, _look_at, _rot_x, _rot_y, _rot_z, _rotation_ypr, _se3, intrinsics_from_fov, make_scene

TRAJECTORY_KINDS = ("forward", "orbit", "pan", "shake", "static", "handheld", "curve")
CURVE_LEAD = 0.3  # the share of a `curve` clip walked on the straight before the turn


@dataclass
class SyntheticSequence:
    """A rendered sequence with exact ground truth.

    images: (frame, height, width, 3) uint8 RGB.
    depth: (frame, height, width) float32 z-depth, > 0 everywhere.
    world_from_cam: (frame, 4, 4) float64, OpenCV camera axes.
    intrinsics: (3, 3) float64 pixels at (height, width).
    kind, scene, seed, fps, supersample, motion_scale, shutter, readout: how it was made
    (`render_sequence`).
    """

    images: np.ndarray
    depth: np.ndarray
    world_from_cam: np.ndarray
    intrinsics: np.ndarray
    kind: str
    scene: str
    seed: int
    fps: float
    supersample: int = 1
    motion_scale: float = 1.0
    shutter: float = 0.0
    readout: float = 0.0

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])



# ----------------------------------------------------------------------------------------------
# Trajectories
# ----------------------------------------------------------------------------------------------


def _free_position(scene: Scene, rng: np.random.Generator, shrink: float) -> np.ndarray:
    """A random camera position in the free rectangle (shrunk by `shrink`), outside keep-out."""
    half = scene.free_half - shrink
    for _ in range(1000):
        xz = rng.uniform(-half, half)
        if np.hypot(*xz) >= scene.keep_out + 0.8:
            break
    return scene.center * [1, 0, 1] + np.array([xz[0], scene.eye_height, xz[1]])


def _stadium(scene: Scene) -> tuple[np.ndarray, float]:
    """Dense closed polyline (point, 2) of the walking loop around the centre (relative xz): two
    long straight sides along z joined by half circles, with a gentle lateral sway; and the length
    of one straight side. It starts at the beginning of the side x = +radius, heading +z."""
    hx, hz = scene.free_half
    radius = float(np.clip(hx - 0.5, scene.keep_out + 0.6, 2.0))
    half = max(hz - 0.5 - radius, 0.5)
    u = np.linspace(0.0, 1.0, 6001)[:-1] * (4 * half + 2 * np.pi * radius)
    a, b = 2 * half, 2 * half + np.pi * radius
    xz = np.empty((u.size, 2))
    s1, s2, s3 = u < a, (u >= a) & (u < b), (u >= b) & (u < a + b)
    s4 = u >= a + b
    xz[s1] = np.stack([np.full(s1.sum(), radius), -half + u[s1]], 1)
    ang = (u[s2] - a) / radius
    xz[s2] = np.stack([radius * np.cos(ang), half + radius * np.sin(ang)], 1)
    xz[s3] = np.stack([np.full(s3.sum(), -radius), half - (u[s3] - b)], 1)
    ang = (u[s4] - a - b) / radius + np.pi
    xz[s4] = np.stack([radius * np.cos(ang), -half + radius * np.sin(ang)], 1)
    tangent = np.roll(xz, -1, axis=0) - np.roll(xz, 1, axis=0)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], 1) / np.linalg.norm(tangent, axis=1, keepdims=True)
    return xz + 0.1 * np.sin(2 * np.pi * u / 10.0)[:, None] * normal, 2 * half


def _loop(scene: Scene):
    """The walking loop (`_stadium`) as a function of arc length (wrapping), its total length and
    the length of one straight side."""
    curve, straight = _stadium(scene)
    closed = np.concatenate([curve, curve[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    total = arc[-1]

    def at(u):
        u = np.mod(u, total)
        return np.stack([np.interp(u, arc, closed[:, 0]), np.interp(u, arc, closed[:, 1])], axis=1)

    return at, total, straight


def _walk(scene: Scene, at, u: np.ndarray, direction: float, rng: np.random.Generator) -> np.ndarray:
    """Poses walking along the loop at arc lengths `u`, looking 1 m ahead, with a small vertical
    bob and roll."""
    n = len(u)
    k = np.arange(n, dtype=np.float64)
    xz = at(u)
    ahead = at(u + direction * 1.0) - xz
    yaw = np.unwrap(np.arctan2(ahead[:, 0], ahead[:, 1]))
    phase = rng.uniform(0, 2 * np.pi, 3)
    y = scene.eye_height + 0.012 * np.sin(2 * np.pi * k / 7.5 + phase[0])
    pitch = -0.16 + 0.015 * np.sin(2 * np.pi * k / 30 + phase[1])
    roll = 0.006 * np.sin(2 * np.pi * k / 15 + phase[2])
    out = []
    for i in range(n):
        eye = scene.center * [1, 0, 1] + np.array([xz[i, 0], y[i], xz[i, 1]])
        out.append(_se3(_rotation_ypr(yaw[i], pitch[i], roll[i]), eye))
    return np.stack(out)


def _forward(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Walk forward, looking ahead, round a loop whose long sides are gently curving (so clips of
    the default length are mostly straight walking); small vertical bob and roll."""
    at, total, straight = _loop(scene)
    direction = rng.choice([-1.0, 1.0])
    start = rng.uniform(0.0, 0.5) if direction > 0 else straight - rng.uniform(0.0, 0.5)
    start += rng.choice([0.0, total / 2])  # either long side
    u = start + direction * 0.1 * scale * np.arange(n, dtype=np.float64)  # 1.5 m/s at 15 fps
    return _walk(scene, at, u, direction, rng)


def _curve(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Walk forward as `_forward` does, but into one of the loop's half circles: the first
    CURVE_LEAD of the clip on the straight, then the turn (130–170° over 60 frames at
    motion_scale 1, up to about 4° a frame), left or right — the curving drive of held-out video,
    which a straight walk does not test."""
    at, total, straight = _loop(scene)
    direction = rng.choice([-1.0, 1.0])
    entry = straight if direction > 0 else total / 2  # where the walk enters a half circle
    step = 0.1 * scale
    start = entry - direction * CURVE_LEAD * step * max(n - 1, 1) + rng.choice([0.0, total / 2])
    u = start + direction * step * np.arange(n, dtype=np.float64)
    return _walk(scene, at, u, direction, rng)


def _orbit(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Circle the central object, always looking at its centre."""
    lo = scene.keep_out + 0.7
    hi = max(lo, float(scene.free_half.min()) - 0.15)
    radius = rng.uniform(lo, hi)
    step = math.radians(1.5) * scale * rng.choice([-1.0, 1.0])
    k = np.arange(n, dtype=np.float64)
    angle = rng.uniform(0, 2 * np.pi) + step * k
    y = scene.eye_height + 0.1 * np.sin(2 * np.pi * k / 90 + rng.uniform(0, 2 * np.pi))
    out = []
    for i in range(n):
        eye = scene.center + np.array([radius * math.sin(angle[i]), 0.0, radius * math.cos(angle[i])])
        eye[1] = y[i]
        out.append(_se3(_look_at(eye, scene.center), eye))
    return np.stack(out)


def _heading_to_center(scene: Scene, eye: np.ndarray) -> float:
    d = scene.center - eye
    return math.atan2(d[0], d[2])


def _pan(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Turn on the spot (mostly yaw, never reversing) with a little sway of the position."""
    p0 = _free_position(scene, rng, 0.6)
    rate = math.radians(2.0) * scale * rng.choice([-1.0, 1.0])
    k = np.arange(n, dtype=np.float64)
    yaw = rng.uniform(0, 2 * np.pi) + rate * (k + 0.3 * 60 / (2 * np.pi) * np.sin(2 * np.pi * k / 60))
    pitch = -0.08 + 0.05 * np.sin(2 * np.pi * k / 70 + rng.uniform(0, 2 * np.pi))
    sway = 0.06 * scale
    out = []
    for i in range(n):
        w = 2 * np.pi * k[i] / 100
        eye = p0 + sway * np.array([math.cos(w) - 1, 0.2 * math.sin(2 * w), math.sin(w)])
        out.append(_se3(_rotation_ypr(yaw[i], pitch[i]), eye))
    return np.stack(out)


def _ou(rng: np.random.Generator, n: int, dim: int, sigma: float, theta: float) -> np.ndarray:
    """(n, dim) Ornstein-Uhlenbeck random walk starting at 0."""
    out = np.zeros((n, dim))
    for i in range(1, n):
        out[i] = (1 - theta) * out[i - 1] + sigma * rng.standard_normal(dim)
    return out


def _shake(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Hand-held: random-walk jitter of position and rotation around a slowly drifting view."""
    p0 = _free_position(scene, rng, 0.6)
    k = np.arange(n, dtype=np.float64)
    ph = rng.uniform(0, 2 * np.pi, 5)
    drift = 0.15 * np.stack([np.sin(2 * np.pi * k / 150 + ph[0]), 0.3 * np.sin(2 * np.pi * k / 110 + ph[1]),
                             np.sin(2 * np.pi * k / 190 + ph[2])], axis=1)
    jitter_t = _ou(rng, n, 3, 0.004 * scale, 0.15)
    jitter_r = _ou(rng, n, 3, math.radians(0.4) * scale, 0.15)
    yaw0 = _heading_to_center(scene, p0) + rng.uniform(-0.5, 0.5)
    out = []
    for i in range(n):
        yaw = yaw0 + 0.15 * math.sin(2 * np.pi * k[i] / 200 + ph[3])
        pitch = -0.1 + 0.03 * math.sin(2 * np.pi * k[i] / 130 + ph[4])
        rotation = _rotation_ypr(yaw, pitch) @ _rot_x(jitter_r[i, 0]) @ _rot_y(jitter_r[i, 1]) @ _rot_z(jitter_r[i, 2])
        out.append(_se3(rotation, p0 + drift[i] + jitter_t[i]))
    return np.stack(out)


def _handheld(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """A hand-held phone carried on a slow walk (1.5 cm a frame, about 0.45 m/s at 30 fps) round
    the room's loop while its holder looks around: quick head turns of 30–140° (raised-cosine
    speed, up to about 16° a frame at motion_scale 1) to new directions relative to the walk,
    held a few frames with a slow drift; some pitch and roll; the camera 8 cm in front of the
    pivot it turns about (so turning moves it too); hand tremor on top. Its rotation is that of
    real hand-held video that defeats flow: a median of about 4° a frame and well over 1 000° in
    all over 370 frames."""
    curve, _ = _stadium(scene)
    closed = np.concatenate([curve, curve[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    k = np.arange(n, dtype=np.float64)
    u = np.mod(rng.uniform(0, arc[-1]) + 0.015 * k, arc[-1])
    xz = np.stack([np.interp(u, arc, closed[:, 0]), np.interp(u, arc, closed[:, 1])], axis=1)
    ahead = np.stack([np.interp(np.mod(u + 0.5, arc[-1]), arc, closed[:, c]) for c in (0, 1)], axis=1) - xz
    heading = np.unwrap(np.arctan2(ahead[:, 0], ahead[:, 1]))
    look = np.zeros(n)  # the head's yaw relative to the walk
    target, i = 0.0, 0
    while i < n:
        hold = int(rng.integers(2, 10))
        look[i:i + hold] = target + np.radians(0.6) * np.arange(min(hold, n - i)) * rng.choice([-1.0, 1.0])
        i += hold
        if i >= n:
            break
        start = look[i - 1]
        turn = np.radians(rng.uniform(30.0, 140.0)) * rng.choice([-1.0, 1.0])
        if abs(start + turn) > np.radians(160.0):
            turn = -turn
        frames = max(2, int(round(abs(np.degrees(turn)) / rng.uniform(3.5, 9.5) / scale)))
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, frames + 1) / frames)  # raised-cosine speed
        look[i:i + frames] = (start + turn * ramp)[: max(0, n - i)]
        target = start + turn
        i += frames
    phase = rng.uniform(0, 2 * np.pi, 2)
    pitch = np.radians(-8.0 + 12.0 * np.sin(2 * np.pi * k / 90 + phase[0]))
    roll = np.radians(3.0 * np.sin(2 * np.pi * k / 70 + phase[1]))
    tremor = _ou(rng, n, 3, math.radians(0.25) * scale, 0.2)
    out = []
    for f in range(n):
        rotation = (_rotation_ypr(heading[f] + look[f], pitch[f], roll[f])
                    @ _rot_x(tremor[f, 0]) @ _rot_y(tremor[f, 1]) @ _rot_z(tremor[f, 2]))
        pivot = scene.center * [1, 0, 1] + np.array([xz[f, 0], scene.eye_height, xz[f, 1]])
        out.append(_se3(rotation, pivot + rotation @ np.array([0.0, 0.0, 0.08])))
    return np.stack(out)


def _static(scene: Scene, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """No motion at all: n identical poses looking roughly at the centre."""
    p0 = _free_position(scene, rng, 0.6)
    pose = _se3(_rotation_ypr(_heading_to_center(scene, p0) + rng.uniform(-0.4, 0.4), -0.1), p0)
    return np.repeat(pose[None], n, axis=0)


_TRAJECTORIES = {"forward": _forward, "orbit": _orbit, "pan": _pan, "shake": _shake, "static": _static,
                 "handheld": _handheld, "curve": _curve}


def make_trajectory(scene: Scene, kind: str = "orbit", *, n_frames: int = 60, motion_scale: float = 1.0,
                    seed: int = 0) -> np.ndarray:
    """world_from_cam (frame, 4, 4) float64 of a camera path of `kind` through `scene`.

    Default magnitudes give a few pixels (up to ~15) of flow per frame at 256 px width;
    `motion_scale` multiplies the per-frame motion. Paths stay in the scene's free region, so
    they never leave the room / go below the ground or pass through objects, for any length."""
    if kind not in _TRAJECTORIES:
        raise ConfigError(f"unknown synthetic trajectory {kind!r}", f"choose one of {', '.join(TRAJECTORY_KINDS)}")
    if n_frames < 1:
        raise ConfigError(f"n_frames must be >= 1, got {n_frames}")
    rng = np.random.default_rng([int(seed), 7 + TRAJECTORY_KINDS.index(kind)])
    return _TRAJECTORIES[kind](scene, int(n_frames), float(motion_scale), rng)


def render_sequence(kind: str = "orbit", scene: str = "room", *, n_frames: int = 60, width: int = 256,
                    height: int = 192, fov_deg: float = 60.0, seed: int = 0, motion_scale: float = 1.0,
                    fps: float = 15.0, supersample: int = 1, shutter: float = 0.0,
                    readout: float = 0.0) -> SyntheticSequence:
    """Render a random scene (`scene`, `seed`) seen along a trajectory of `kind`.

    fov_deg is the horizontal field of view. shutter > 0: each frame is exposed for that share
    of the frame interval, centred on its pose, and blurred by the camera's rotation over it
    (`rotational_blur`; translation's share of the blur is left out). readout > 0: a rolling
    shutter whose rows are read out top to bottom over that share of the frame interval, the
    middle row at the frame's pose (`rolling_shutter`; rotation only, like the blur). Returns a
    SyntheticSequence with images (frame, height, width, 3) uint8, z-depth (frame, height, width)
    float32 (of the frame's pose: neither blurred nor rolled), world_from_cam (frame, 4, 4) and
    intrinsics (3, 3)."""
    description = make_scene(scene, seed)
    world_from_cam = make_trajectory(description, kind, n_frames=n_frames, motion_scale=motion_scale, seed=seed)
    intrinsics = intrinsics_from_fov(width, height, fov_deg)
    turn = shutter + readout  # the most of a frame interval any row's view is turned by, both ways together
    margin = _blur_margin(world_from_cam, intrinsics, turn, (width, height)) if turn > 0 else 0
    wide = intrinsics.copy()
    wide[:2, 2] += margin
    images, depth = render_views(description, world_from_cam, wide, width + 2 * margin, height + 2 * margin,
                                 supersample=supersample)
    if shutter > 0:
        images = rotational_blur(images, world_from_cam, wide, shutter)
    if readout > 0:
        images = rolling_shutter(images, world_from_cam, wide, readout, rows=(margin, margin + height))
    crop = (slice(None), slice(margin, margin + height), slice(margin, margin + width))
    return SyntheticSequence(np.ascontiguousarray(images[crop]), np.ascontiguousarray(depth[crop]), world_from_cam,
                             intrinsics, kind, scene, int(seed), float(fps), int(supersample), float(motion_scale),
                             float(shutter), float(readout))


def _relative_rotations(world_from_cam: np.ndarray) -> np.ndarray:
    """(frame, 2, 3) axis-angle of the camera's rotation to the previous and to the next frame,
    in its own axes (zero at the ends)."""
    import cv2

    n = len(world_from_cam)
    out = np.zeros((n, 2, 3))
    for f in range(n):
        for side, other in enumerate((f - 1, f + 1)):
            if 0 <= other < n:
                relative = world_from_cam[f, :3, :3].T @ world_from_cam[other, :3, :3]
                out[f, side] = cv2.Rodrigues(relative)[0].ravel()
    return out


def _blur_margin(world_from_cam: np.ndarray, intrinsics: np.ndarray, shutter: float, size: tuple[int, int]) -> int:
    """Pixels to render beyond each side so the blur's streaks near the border are rendered, not
    made up: the farthest any pixel moves in half an exposure, with a little to spare."""
    angle = np.linalg.norm(_relative_rotations(world_from_cam), axis=2).max(initial=0.0) * shutter / 2
    reach = float(np.hypot(*size)) / 2  # the roll's lever arm at the corners
    return int(np.ceil(np.tan(angle) * intrinsics[0, 0] + angle * reach)) + 2


def rotational_blur(images: np.ndarray, world_from_cam: np.ndarray, intrinsics: np.ndarray,
                    shutter: float) -> np.ndarray:
    """Motion blur of a rotating camera: each frame averaged over the views it would see while
    turning from half an exposure (`shutter` of the frame interval) before its pose to half
    after, toward the previous and next frames' rotations. Pure rotation maps a view onto another
    by the homography K R K^-1, so each sample is a warp of the sharp frame; samples are spaced at
    most 1.5 px apart at the image's corners. Translation's parallax is not blurred."""
    import cv2

    k = np.asarray(intrinsics, np.float64)
    k_inv = np.linalg.inv(k)
    height, width = images.shape[1:3]
    reach = float(np.hypot(width, height)) / 2 + k[0, 0]
    out = np.empty_like(images)
    for f, (before, after) in enumerate(_relative_rotations(world_from_cam)):
        steps = max(2, int(np.ceil(max(np.linalg.norm(before), np.linalg.norm(after)) * shutter / 2 * reach / 1.5)))
        total = np.zeros(images.shape[1:], np.float64)
        samples = 0
        for vector in (before, after):
            for t in np.linspace(0.0, shutter / 2, steps + 1)[1:]:
                rotation = cv2.Rodrigues(vector * t)[0]  # this frame's camera → the camera t frames away
                warp = k @ rotation @ k_inv  # a pixel of the turned view → where this frame saw it
                total += cv2.warpPerspective(images[f], warp, (width, height),
                                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                             borderMode=cv2.BORDER_REPLICATE)
                samples += 1
        total += images[f]
        out[f] = np.clip(np.round(total / (samples + 1)), 0, 255).astype(np.uint8)
    return out


def rolling_shutter_maps(world_from_cam: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int],
                         readout: float, rows: tuple[int, int] | None = None) -> np.ndarray:
    """(frame, height, width, 2) float32 source pixels of a rolling shutter: the pixel (x, y) of
    frame f, read `readout` of the frame interval after the first row of `rows` (default: the
    image's) times the row's share of them, minus half of it (so the middle row is read at the
    frame's pose), sees what the sharp frame sees at the returned pixel — the camera turned
    toward the next frame's rotation (rows below the middle) or the previous one's (above), as
    `rotational_blur` turns it. Rotation only: the translation within a readout is left out."""
    import cv2

    width, height = size
    first, last = rows if rows is not None else (0, height)
    k = np.asarray(intrinsics, np.float64)
    k_inv = np.linalg.inv(k)
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    bearings = np.stack([xs, ys, np.ones_like(xs)], axis=-1) @ k_inv.T  # (height, width, 3)
    t = ((np.arange(height) - first) / max(last - 1 - first, 1) - 0.5) * readout  # frames after the pose
    out = np.empty((len(world_from_cam), height, width, 2), np.float32)
    for f, (before, after) in enumerate(_relative_rotations(world_from_cam)):
        rotations = np.stack([cv2.Rodrigues((after if dt >= 0 else before) * abs(dt))[0] for dt in t])
        seen = np.einsum("yij,yxj->yxi", k @ rotations, bearings)  # the row's camera → this frame's pixels
        out[f] = (seen[..., :2] / seen[..., 2:]).astype(np.float32)
    return out


def rolling_shutter(images: np.ndarray, world_from_cam: np.ndarray, intrinsics: np.ndarray, readout: float,
                    rows: tuple[int, int] | None = None) -> np.ndarray:
    """The frames as a rolling shutter reads them while the camera turns (`rolling_shutter_maps`),
    each a per-row warp of the frame (bilinear; the border repeated, as the blur does)."""
    import cv2

    height, width = images.shape[1:3]
    maps = rolling_shutter_maps(world_from_cam, intrinsics, (width, height), readout, rows)
    return np.stack([cv2.remap(image, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                     for image, m in zip(images, maps)])


# ----------------------------------------------------------------------------------------------
# Writing the ground-truth layout
# ----------------------------------------------------------------------------------------------


def _quat_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Hamilton unit quaternion (x, y, z, w) with w >= 0 of a rotation matrix (Shepperd)."""
    m = rotation
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def write_sequence(seq: SyntheticSequence, out_dir: str | Path, *, video: bool = True,
                   video_name: str = "video.mp4", overwrite: bool = False) -> Path:
    """Write `seq` in the layout of the shared real test sequences and return `out_dir`.

    out_dir/frames/NNNNNN.png (RGB), depth/NNNNNN.npy (float32 z-depth), gt_poses.txt (TUM
    `index tx ty tz qx qy qz qw`, camera-to-world, OpenCV axes), intrinsics.txt
    (`fx fy cx cy width height`), frame_map.txt (`index name time_s`), SOURCE.md, and with
    `video` an mp4 (`mp4v`, at seq.fps) whose decoded frame k is frames/k.

    Refuses (ExportError) to write into a folder that already holds frames unless `overwrite`,
    which then removes only the stale frames/ and depth/ files this function names; and refuses a
    video of odd width or height (mp4v would silently crop it)."""
    from flowcam_cli import video as video_io  # image and video files

    n, height, width = seq.images.shape[:3]
    if video and (width % 2 or height % 2):
        raise ExportError(f"the mp4v video of a {width}x{height} sequence would be cropped to an even size",
                          "render at an even width and height, or pass video=False")
    out = Path(out_dir)
    frames_dir, depth_dir = out / "frames", out / "depth"
    if frames_dir.is_dir() and any(frames_dir.iterdir()):
        if not overwrite:
            raise ExportError(f"{frames_dir} already holds frames", "choose an empty folder or pass overwrite=True")
        for old in [*frames_dir.glob("[0-9]" * 6 + ".png"), *depth_dir.glob("[0-9]" * 6 + ".npy")]:
            old.unlink()
    frames_dir.mkdir(parents=True, exist_ok=True)
    depth_dir.mkdir(parents=True, exist_ok=True)

    for i in range(n):
        name = f"{i:06d}.png"
        try:
            video_io.write_image(frames_dir / name, seq.images[i])
        except OSError as exc:
            raise ExportError(f"could not write {frames_dir / name} ({exc})", "check the folder is writable") from None
        np.save(depth_dir / f"{i:06d}.npy", seq.depth[i].astype(np.float32))

    lines = []
    for i, m in enumerate(seq.world_from_cam):
        t = m[:3, 3]
        q = _quat_xyzw(m[:3, :3])
        lines.append(f"{i} " + " ".join(f"{v:.9f}" for v in (*t, *q)))
    (out / "gt_poses.txt").write_text("\n".join(lines) + "\n")
    k = seq.intrinsics
    (out / "intrinsics.txt").write_text(f"{k[0, 0]:.6f} {k[1, 1]:.6f} {k[0, 2]:.6f} {k[1, 2]:.6f} {width} {height}\n")
    frame_map = ["# index name time_s"] + [f"{i} {i:06d}.png {i / seq.fps:.6f}" for i in range(n)]
    (out / "frame_map.txt").write_text("\n".join(frame_map) + "\n")
    fov_deg = math.degrees(2.0 * math.atan(0.5 * width / k[0, 0]))
    (out / "SOURCE.md").write_text(
        "# Synthetic sequence\n\n"
        f"Rendered by `flowcam_cli.synthetic.render_sequence({seq.kind!r}, {seq.scene!r}, n_frames={n}, "
        f"width={width}, height={height}, fov_deg={fov_deg:.6g}, seed={seq.seed}, fps={seq.fps:g}, "
        f"motion_scale={seq.motion_scale:g}, supersample={seq.supersample}, shutter={seq.shutter:g}"
        + (f", readout={seq.readout:g}" if seq.readout else "") + ")`.\n\n"
        "Exact ground truth, generated by flowcam-cli (no third-party data). gt_poses.txt: "
        "camera-to-world, OpenCV camera axes; the world frame has y pointing down (gravity) and is in "
        "metres. depth/NNNNNN.npy: float32 z-depth (camera-frame z, not ray distance) of the "
        "pixel-centre rays, > 0 everywhere.\n"
    )

    if video:
        path = out / video_name
        video_io.write_video(path, seq.images, seq.fps)
    return out

