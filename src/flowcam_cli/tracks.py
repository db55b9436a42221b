"""Stage 4, tracks: point tracks from chained optical flow (the appearance-based matches
between keyframes are `matching.py`'s).

Pixels are followed through the keyframes by chaining forward-backward-consistent flow: a track
ends where the flow fails the consistency test or leaves the image, new tracks start on a grid
where the image is not covered. Where flow fails between two consecutive keyframes (a jump or a
cut: `broken_pairs`), the reconstruction re-localises with feature matches instead.

Nothing here depends on the network: `finetune` reuses this stage as it is. The result (`Tracks`,
in work/tracks/) is compact: 16 bytes per observation.

Pixel positions use the project convention (centres at +0.5), which is also COLMAP's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import video
from .arrays import DiskArray
from .errors import InputError
from .flow import FlowSet

VERSION = 1
MIN_TRACK_LENGTH = 2
TRACK_CELLS = 1024  # new tracks start on a grid of about this many square cells per image
BROKEN_FLOW_FRACTION = 0.2  # a keyframe pair with fewer consistent flow pixels has no usable flow


@dataclass
class Tracks:
    """Observations of point tracks: point (obs,), frame (obs,), xy (obs, 2) pixels."""

    point: np.ndarray
    frame: np.ndarray
    xy: np.ndarray
    count: int

    def lengths(self) -> np.ndarray:
        return np.bincount(self.point, minlength=self.count)

    def keep(self, ok: np.ndarray) -> Tracks:
        """The tracks where `ok` (count,) holds, renumbered."""
        keep_obs = ok[self.point]
        remap = np.cumsum(ok) - 1
        return Tracks(remap[self.point[keep_obs]], self.frame[keep_obs], self.xy[keep_obs], int(ok.sum()))

    def save(self, path: Path) -> None:
        np.savez(path, point=self.point.astype(np.int32), frame=self.frame.astype(np.int32),
                 xy=self.xy.astype(np.float32), count=np.int64(self.count))

    @staticmethod
    def load(path: Path) -> Tracks:
        with np.load(path) as data:
            return Tracks(data["point"].astype(np.int64), data["frame"].astype(np.int64),
                          data["xy"].astype(np.float64), int(data["count"]))


def build_tracks(flows: FlowSet, *, spacing_px: float, min_length: int = MIN_TRACK_LENGTH,
                 on_frame=None) -> Tracks:
    """Follow pixels through all keyframes with the forward flow (see the module docstring),
    reading one pair at a time. New tracks start on a grid of `spacing_px` in every cell that
    no live track occupies, at pixels whose forward flow is consistent. Deterministic."""
    frames = flows.pairs + 1
    width, height = flows.size
    cols, rows = max(1, int(width // spacing_px)), max(1, int(height // spacing_px))
    cell_w, cell_h = width / cols, height / rows
    grid_x, grid_y = np.meshgrid((np.arange(cols) + 0.5) * cell_w, (np.arange(rows) + 0.5) * cell_h)
    grid = np.stack([grid_x.ravel(), grid_y.ravel()], -1)
    forward_px = DiskArray(flows.folder / "forward_px.npy")
    forward_valid = DiskArray(flows.folder / "forward_valid.npy")

    point_obs, frame_obs, xy_obs = [], [], []
    live_xy = np.zeros((0, 2))
    live_id = np.zeros(0, dtype=np.int64)
    next_id = 0
    for frame in range(frames):
        last = frame == frames - 1
        valid = None if last else forward_valid[frame]
        # 1. start tracks in empty cells (not in the last frame: they could not continue)
        if not last:
            occupied = np.zeros(rows * cols, bool)
            if len(live_xy):
                cell = (np.clip((live_xy[:, 1] // cell_h).astype(int), 0, rows - 1) * cols
                        + np.clip((live_xy[:, 0] // cell_w).astype(int), 0, cols - 1))
                occupied[cell] = True
            seeds = grid[~occupied]
            seeds = seeds[valid[seeds[:, 1].astype(int), seeds[:, 0].astype(int)]]
            live_xy = np.concatenate([live_xy, seeds])
            live_id = np.concatenate([live_id, np.arange(next_id, next_id + len(seeds))])
            next_id += len(seeds)
        # 2. record the observations of this frame
        point_obs.append(live_id.astype(np.int32))
        frame_obs.append(np.full(len(live_id), frame, np.int32))
        xy_obs.append(live_xy.astype(np.float32))
        if on_frame is not None:
            on_frame()
        if last or not len(live_xy):
            continue
        # 3. move the live tracks to the next frame where the flow is consistent
        col = np.clip(live_xy[:, 0].astype(int), 0, width - 1)
        row = np.clip(live_xy[:, 1].astype(int), 0, height - 1)
        keep = valid[row, col]
        # (both tried, both with more drift: averaging with the backward flow at the target, and
        # starting tracks at cell corners instead of their centres; see the CHANGELOG)
        moved = live_xy + video.sample_bilinear(forward_px[frame].astype(np.float32), live_xy)
        inside = (moved[:, 0] > 0) & (moved[:, 0] < width) & (moved[:, 1] > 0) & (moved[:, 1] < height)
        keep &= inside
        live_xy, live_id = moved[keep], live_id[keep]

    point = np.concatenate(point_obs).astype(np.int64)
    frame = np.concatenate(frame_obs).astype(np.int64)
    xy = np.concatenate(xy_obs).reshape(-1, 2).astype(np.float64)
    lengths = np.bincount(point, minlength=next_id)
    keep = lengths[point] >= min_length
    remap = np.cumsum(lengths >= min_length) - 1
    return Tracks(remap[point[keep]], frame[keep], xy[keep], int((lengths >= min_length).sum()))


def _by_track(tracks: Tracks) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The observations sorted by track, then frame: point, frame, xy and whether each is its
    track's first."""
    order = np.lexsort((tracks.frame, tracks.point))
    point, frame, xy = tracks.point[order], tracks.frame[order], tracks.xy[order]
    first = np.ones(len(point), bool)
    first[1:] = point[1:] != point[:-1]
    return point, frame, xy, first


def split_unconfident(tracks: Tracks, confidence: np.ndarray, size: tuple[int, int],
                      share: float) -> tuple[Tracks, int]:
    """Flow tracks cut where the network trusts the flow least: `confidence` (pair, rows, cols)
    is its trust in the match from keyframe i + 1 back to i on a grid over keyframe i + 1 (of
    `size`, width and height). Of each pair's track steps from i to i + 1, the `share` in the
    least trusted cells are cut (the track ends at i, a new one starts at i + 1): the weights
    rank matches within a pair (the pose solve normalises them), so the cut is relative too.
    Returns the tracks (those left shorter than MIN_TRACK_LENGTH dropped) and the steps cut."""
    point, frame, xy, first = _by_track(tracks)
    step = np.zeros(len(point), bool)
    step[1:] = ~first[1:] & (frame[1:] == frame[:-1] + 1)
    at = np.flatnonzero(step)
    rows, cols = confidence.shape[1:]
    col = np.clip((xy[at, 0] * cols / size[0]).astype(int), 0, cols - 1)
    row = np.clip((xy[at, 1] * rows / size[1]).astype(int), 0, rows - 1)
    trust = confidence[frame[at] - 1, row, col].astype(np.float32)
    pair = frame[at] - 1
    bar = np.full(len(confidence), -np.inf, np.float32)
    for p in np.unique(pair):
        bar[p] = np.quantile(trust[pair == p], share)
    cut = np.zeros(len(point), bool)
    cut[at] = trust < bar[pair]
    return _pieces(first | cut, frame, xy), int(cut.sum())


def split_by_span(tracks: Tracks, span: int) -> Tracks:
    """Tracks cut into pieces of at most `span` consecutive keyframes, counted from each track's
    first keyframe (pieces shorter than MIN_TRACK_LENGTH dropped). Chained flow drifts a little
    with every step, so a long track's late observations need not be the same scene point."""
    _, frame, xy, first = _by_track(tracks)
    since = frame - frame[first][np.cumsum(first) - 1]
    crossed = np.zeros(len(frame), bool)
    crossed[1:] = since[1:] // span != since[:-1] // span
    return _pieces(first | crossed, frame, xy)


def split_at_pairs(tracks: Tracks, pairs: list[int]) -> Tracks:
    """Tracks cut where they step from keyframe i to i + 1 for each i in `pairs` (the broken
    pairs: the few flow pixels that pass the consistency test across a cut are chance, and a track
    through them would join two unrelated parts of the video). Pieces shorter than
    MIN_TRACK_LENGTH are dropped."""
    if not len(pairs):
        return tracks
    _, frame, xy, first = _by_track(tracks)
    broken_before = np.zeros(int(max(frame.max(initial=0), max(pairs))) + 2, np.int64)  # broken pairs i < k
    broken_before[np.asarray(pairs) + 1] = 1
    broken_before = np.cumsum(broken_before)
    crossed = np.zeros(len(frame), bool)
    crossed[1:] = broken_before[frame[1:]] > broken_before[frame[:-1]]
    return _pieces(first | crossed, frame, xy)


def connected_pieces(point: np.ndarray, frame: np.ndarray, frames: int, min_shared: int) -> list[list[int]]:
    """The keyframes (0..frames-1) grouped into pieces that hold together: two keyframes are
    joined when at least `min_shared` points are seen in both, consecutively along the points'
    observations (point (obs,), frame (obs,)), and joins are transitive. Pieces are sorted by
    size, largest first (ties: the earlier first); keyframes that no point joins to another form
    pieces of their own."""
    order = np.lexsort((frame, point))
    point, frame = point[order], frame[order]
    step = (point[1:] == point[:-1]) & (frame[1:] != frame[:-1])
    edges = np.stack([frame[:-1][step], frame[1:][step]], 1)
    parent = np.arange(frames)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    if len(edges):
        pair_ids, counts = np.unique(edges[:, 0] * frames + edges[:, 1], return_counts=True)
        for key in pair_ids[counts >= min_shared]:
            a, b = root(int(key // frames)), root(int(key % frames))
            if a != b:
                parent[max(a, b)] = min(a, b)
    groups: dict[int, list[int]] = {}
    for i in range(frames):
        groups.setdefault(root(i), []).append(i)
    return sorted(groups.values(), key=lambda g: (-len(g), g[0]))


def _pieces(starts: np.ndarray, frame: np.ndarray, xy: np.ndarray) -> Tracks:
    """Observations sorted by track and frame, a new track at each `starts`; those shorter than
    MIN_TRACK_LENGTH dropped."""
    new_id = np.cumsum(starts) - 1
    lengths = np.bincount(new_id)
    return Tracks(new_id, frame, xy, len(lengths)).keep(lengths >= MIN_TRACK_LENGTH)


def track_colors(tracks: Tracks, images: DiskArray) -> np.ndarray:
    """Colour (point, 3) uint8 of each track at its first observation (one image read at a time)."""
    order = np.argsort(tracks.point, kind="stable")
    first = order[np.searchsorted(tracks.point[order], np.arange(tracks.count))]
    xy, frames = tracks.xy[first], tracks.frame[first]
    colors = np.zeros((tracks.count, 3), np.uint8)
    height, width = images.frame_shape[:2]
    col = np.clip(xy[:, 0].astype(int), 0, width - 1)
    row = np.clip(xy[:, 1].astype(int), 0, height - 1)
    for f in np.unique(frames):
        sel = frames == f
        colors[sel] = images[int(f)][row[sel], col[sel]]
    return colors


def track_spacing(size: tuple[int, int]) -> float:
    width, height = size
    return max(4.0, math.sqrt(width * height / TRACK_CELLS))


def broken_pairs(flows: FlowSet) -> list[int]:
    """Keyframe pairs i (joining i and i + 1) whose flow is mostly inconsistent: a jump or cut."""
    return [i for i, c in enumerate(flows.consistent_fraction) if c < BROKEN_FLOW_FRACTION]


def run_tracks(flows: FlowSet, folder: Path, reporter) -> Tracks:
    """The stage: flow tracks over all keyframes, saved."""
    with reporter.stage("tracks", total=flows.pairs + 1) as advance:
        tracks = build_tracks(flows, spacing_px=track_spacing(flows.size), on_frame=lambda: advance(1))
    tracks.save(folder / "tracks.npz")
    return tracks


def load_tracks(folder: Path) -> Tracks:
    try:
        return Tracks.load(folder / "tracks.npz")
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"the tracks in {folder} are unreadable ({exc})", "rerun 'flowcam poses'") from None
