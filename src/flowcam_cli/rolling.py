"""A rolling shutter undone on the observations (issue 29).

A phone reads its sensor a row at a time, the last row most of a frame interval after the first.
While the camera turns, every frame is bent, and a global-shutter model bends the whole
reconstruction to fit: the hand-held stand-in read out over 60 % of the frame interval scores
4.1 % of its path where its global-shutter twin scores 0.045 %, and COLMAP's global mapper,
which has no rolling-shutter model either, 4.1 % (benchmarks/README.md "A rolling shutter").

The model is rotation only, like the renderer's (`training.synthetic.rolling_shutter`): the row
read t frame intervals after the frame's middle row sees through the camera turned by the
angular velocity times t; an observation is moved to the pixel where the frame's own camera
(its pose is the middle row's) sees the same bearing. `readout` is the time from the first row
to the last as a share of the frame interval, negative where the sensor reads bottom to top;
`axis` "x" reads columns instead (a portrait video whose frames were turned for display). The
translation within a readout is left out. Pure functions of arrays, and of the tracks and
matches built from them.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from .matching import FeatureMatches, feature_tracks
from .tracks import Tracks


def angular_velocities(world_from_cam: np.ndarray, indices) -> np.ndarray:
    """(frame, 3) each keyframe's angular velocity in its own camera axes, radians a frame
    interval of the video: the mean of the turns to the keyframes before and after it, each over
    the frames between them (`indices`: the keyframes' frame numbers); a keyframe's velocity
    turns its camera toward the next one's; 0 where a neighbour has no pose."""
    rotation = np.asarray(world_from_cam, np.float64)[:, :3, :3]
    n = len(rotation)
    out = np.zeros((n, 3))
    if n < 2:
        return out
    # the turn from f to f + 1 in f's axes; its axis is the same in f + 1's (a rotation keeps its axis)
    steps = np.einsum("fji,fjk->fik", rotation[:-1], rotation[1:])
    turns = np.array([cv2.Rodrigues(step)[0].ravel() if np.isfinite(step).all() else np.full(3, np.nan)
                      for step in steps])
    rate = turns / np.maximum(np.diff(np.asarray(indices, np.float64)), 1.0)[:, None]
    out[:-1] += rate
    out[1:] += rate
    out[1:-1] /= 2
    return np.nan_to_num(out, nan=0.0)  # a keyframe beside one without a pose: no turn known


def gap_velocity(world_from_cam: np.ndarray, indices, index: float) -> np.ndarray:
    """(3,) the angular velocity of video frame `index` between keyframes: the turn from the
    keyframe before it to the one after it (`world_from_cam`, `indices` their frame numbers,
    increasing), per frame interval, in the first one's axes (the first or last gap beyond the
    ends; 0 where either has no pose). A frame between keyframes turns slower than they do where
    the keyframes crowd a fast turn; the gap's own rate is the one its frames share."""
    indices = np.asarray(indices, np.float64)
    if len(indices) < 2:
        return np.zeros(3)
    after = int(np.clip(np.searchsorted(indices, index, side="right"), 1, len(indices) - 1))
    rotation = np.asarray(world_from_cam, np.float64)[[after - 1, after], :3, :3]
    step = rotation[0].T @ rotation[1]
    if not np.isfinite(step).all():
        return np.zeros(3)
    return cv2.Rodrigues(step)[0].ravel() / max(indices[after] - indices[after - 1], 1.0)


def unroll(xy: np.ndarray, frame: np.ndarray, velocity: np.ndarray, intrinsics: np.ndarray,
           size: tuple[int, int], readout: float, axis: str = "y") -> np.ndarray:
    """(n, 2) the observations `xy` (pixels, of keyframes `frame`) where the frame's own camera
    sees their bearings (see the module docstring); `velocity`: `angular_velocities`."""
    xy = np.asarray(xy, np.float64)
    if readout == 0 or not len(xy):
        return xy.copy()
    width, height = size
    along = xy[:, 1] / height if axis == "y" else xy[:, 0] / width
    t = (along - 0.5) * readout  # frame intervals after the middle line
    w = np.asarray(velocity, np.float64)[np.asarray(frame)].T * t  # the turn, (3, n)
    k = np.asarray(intrinsics, np.float64)
    fx, fy, cx, cy, skew = k[0, 0], k[1, 1], k[0, 2], k[1, 2], k[0, 1]
    by = (xy[:, 1] - cy) / fy
    b = ((xy[:, 0] - cx - skew * by) / fx, by, np.ones(len(xy)))  # the bearing, z = 1

    def cross(a, c):
        return a[1] * c[2] - a[2] * c[1], a[2] * c[0] - a[0] * c[2], a[0] * c[1] - a[1] * c[0]

    # the turn to second order (a readout turns the camera by hundredths of a radian: the third
    # order moves a pixel by thousandths of one), two cross products instead of a rotation each
    once = cross(w, b)
    twice = cross(w, once)
    x, y, z = (b[i] + once[i] + twice[i] / 2 for i in range(3))
    y_pixel = y / z
    return np.stack([fx * (x / z) + skew * y_pixel + cx, fy * y_pixel + cy], axis=1)


def largest_shift_px(velocity: np.ndarray, intrinsics: np.ndarray) -> float:
    """How far a readout of the whole frame interval would move the first and last rows' pixels
    of the median keyframe (about half its turn in a frame interval, at the focal length)."""
    if not len(velocity):
        return 0.0
    focal = float(np.mean(np.diag(np.asarray(intrinsics, np.float64))[:2]))
    return float(np.median(np.linalg.norm(velocity, axis=1)) * focal / 2)


def unrolled(tracks: Tracks, velocity: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int], readout: float,
             axis: str) -> Tracks:
    """`tracks` with every observation moved by `unroll`."""
    moved = unroll(tracks.xy, tracks.frame, velocity, intrinsics, size, readout, axis)
    return Tracks(tracks.point, tracks.frame, moved, tracks.count)


def unrolled_inputs(inputs, velocity: np.ndarray, intrinsics: np.ndarray, readout: float, axis: str):
    """A `reconstruction.ReconstructionInputs` with its flow tracks and feature keypoints (and so
    the feature tracks, the mappers' matches and the held-out tracks) moved by `unroll`."""
    features = inputs.features
    if features is not None:
        keypoints = [unroll(k, np.full(len(k), i), velocity, intrinsics, inputs.size, readout, axis)
                     for i, k in enumerate(features.keypoints)]
        features = FeatureMatches(keypoints, features.pairs, features.matches,
                                  feature_tracks(keypoints, features.pairs, features.matches), features.stats)
    return replace(inputs, tracks=unrolled(inputs.tracks, velocity, intrinsics, inputs.size, readout, axis),
                   features=features)
