"""Stage 4b, feature matches: a second, appearance-based view of the scene beside the flow tracks.

Optical flow only ever joins consecutive keyframes. Here every keyframe gets SIFT keypoints
(OpenCV, at the working size; one descriptor per position, or RootSIFT for every orientation),
and pairs of keyframes, neighbours and beyond, are matched and verified geometrically, so that
a jump between two frames, a revisited place or the end of a 360° orbit meeting its start are
seen:

- candidate pairs: COLMAP-style sequential matching (every pair up to SEQUENTIAL keyframes
  apart: the feature-only global mapper, COLMAP's own answer, needs its strongest pairs),
  quadratic overlap beyond (i with i + 4, i + 8, …), and appearance retrieval — a vocabulary of
  SIFT words learnt from the video's own descriptors (k-means; nothing is downloaded), tf-idf
  histograms, the most similar keyframes of each;
- verification: Lowe's ratio test (0.8), then robust estimation (OpenCV's USAC, MAGSAC++) of
  the essential matrix (known intrinsics) or the fundamental matrix (unknown), MAX_ERROR_PX from
  the model, kept with at least MIN_INLIERS inliers making up MIN_INLIER_RATIO of the matches;
- feature tracks: the verified matches chained across keyframes (union-find on keypoints), a
  keypoint seen twice in one keyframe splitting its track.

The result (`FeatureMatches`, in work/matches/) holds the keypoints, the verified pairs, their
inlier matches and the feature tracks, which the reconstruction adjusts together with the flow tracks.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .arrays import DiskArray
from .runtime import available_cores
from .tracks import Tracks
from .workspace import tuning

VERSION = 3  # 2: one keypoint per position; 3: neighbours matched too (SEQUENTIAL)
MAX_FEATURES = 1536  # SIFT keypoints per keyframe
RATIO = 0.8  # Lowe's ratio test
MAX_ERROR_PX = 2.0  # RANSAC: epipolar error of an inlier at the working size
MIN_INLIERS = 20
MIN_INLIER_RATIO = 0.25
VOCABULARY_WORDS = 256
SEQUENTIAL = 2  # every pair of keyframes at most this far apart is matched
RETRIEVED = 4  # most similar keyframes (beyond the sequential ones) matched per keyframe
SIMILARITY_ROWS = 512  # retrieval scores this many keyframes against all at once
LOCAL = 3  # retrieval looks beyond keyframes this close in the sequence (the sequential pairs hold them)


@dataclass
class KeyframeFeatures:
    """SIFT of one keyframe: keypoints (n, 2), one per position, in the project's pixel convention
    (centres at +0.5); descriptors (d, 128) uint8 — one per keypoint (d = n), or with
    `every_orientation` RootSIFT, one per keypoint and dominant orientation (d >= n) — and for
    each descriptor its keypoint (`owner`, (d,))."""

    xy: np.ndarray
    descriptors: np.ndarray
    owner: np.ndarray
    every_orientation: bool = False


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelović & Zisserman, CVPR 2012), as COLMAP stores it: each descriptor
    L1-normalised, its square root taken, scaled by 512 and rounded to uint8; Euclidean distance
    between these compares the descriptors by the Hellinger kernel, which matches better than
    plain SIFT."""
    d = np.asarray(descriptors, np.float64)
    d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-12)) * 512
    return np.clip(np.round(d), 0, 255).astype(np.uint8)


def extract_features(image: np.ndarray, max_features: int = MAX_FEATURES,
                     every_orientation: bool = False) -> KeyframeFeatures:
    """SIFT of an RGB image. Keypoints are one per position: OpenCV repeats a keypoint for each of
    its dominant orientations, and two keypoints at one place matched to two at another would
    become two identical 3D points, their observations counted twice by any later adjustment. The
    position's strongest keypoint decides its order and, by default, is its one descriptor (plain
    SIFT). `every_orientation`: every orientation keeps its descriptor, as RootSIFT, so that a
    point matches whichever of its orientations another view saw (as COLMAP's keypoints do)."""
    sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=0.02)  # more features in low texture
    keys, desc = sift.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
    if desc is None or not keys:
        return KeyframeFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8), np.zeros(0, np.int64))
    xy = np.array([k.pt for k in keys], np.float32) + 0.5
    order = np.argsort(-np.array([k.response for k in keys]), kind="stable")
    _, first, position = np.unique(xy[order], axis=0, return_index=True, return_inverse=True)
    keep = np.sort(order[first])  # each position's strongest keypoint, in OpenCV's order
    if not every_orientation:
        return KeyframeFeatures(xy[keep], np.clip(np.round(desc[keep]), 0, 255).astype(np.uint8),
                                np.arange(len(keep)))
    rank = np.empty(len(keep), np.int64)
    rank[np.argsort(order[first], kind="stable")] = np.arange(len(keep))  # unique position -> kept index
    owner = np.empty(len(keys), np.int64)
    owner[order] = rank[position.ravel()]
    return KeyframeFeatures(xy[keep], root_sift(desc), owner, True)


def vocabulary(descriptors: list[np.ndarray], words: int = VOCABULARY_WORDS, sample: int = 30_000,
               seed: int = 0) -> np.ndarray:
    """k-means centres (words, 128) float32 of a deterministic sample of the video's descriptors."""
    pool = np.concatenate([d for d in descriptors if len(d)]) if descriptors else np.zeros((0, 128), np.uint8)
    if len(pool) == 0:
        return np.zeros((0, 128), np.float32)
    rng = np.random.default_rng(seed)
    if len(pool) > sample:
        pool = pool[np.sort(rng.choice(len(pool), sample, replace=False))]
    words = int(min(words, max(2, len(pool) // 20)))
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 1.0)
    _, _, centres = cv2.kmeans(pool.astype(np.float32), words, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return centres


def bag_of_words(descriptors: list[np.ndarray], centres: np.ndarray) -> np.ndarray:
    """tf-idf word histograms (frame, words), L2-normalised."""
    frames = len(descriptors)
    hist = np.zeros((frames, len(centres)), np.float32)
    if len(centres) == 0:
        return hist
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    for f, d in enumerate(descriptors):
        if len(d):
            words = np.array([m.trainIdx for m in matcher.match(d.astype(np.float32), centres)])
            hist[f] = np.bincount(words, minlength=len(centres))
    document_frequency = (hist > 0).sum(0)
    idf = np.log((frames + 1) / (document_frequency + 1)).astype(np.float32)
    weighted = hist * idf
    return weighted / np.maximum(np.linalg.norm(weighted, axis=1, keepdims=True), 1e-12)


def candidate_pairs(frames: int, bow: np.ndarray | None, retrieved: int = RETRIEVED,
                    rows: int = SIMILARITY_ROWS, sequential: int = SEQUENTIAL) -> list[tuple[int, int]]:
    """Every pair at most `sequential` keyframes apart, quadratic sequential overlap (i, i + 2^k,
    k >= 1) and, from the bag-of-words similarity, the `retrieved` most similar keyframes of each
    beyond LOCAL of it, scored `rows` keyframes at a time; each pair once, (a < b)."""
    pairs = {(i, i + k) for i in range(frames) for k in range(1, sequential + 1) if i + k < frames}
    for i in range(frames):
        k = 2
        while i + k < frames:
            pairs.add((i, i + k))
            k *= 2
    if bow is not None and retrieved > 0 and frames > LOCAL + 1:
        index = np.arange(frames)
        for first in range(0, frames, rows):  # rows at a time: memory linear in the keyframes
            similarity = bow[first:first + rows] @ bow.T
            for i, row in enumerate(similarity, first):
                scores = np.where(np.abs(index - i) >= LOCAL, row, -np.inf)
                for j in np.argsort(-scores)[:retrieved]:
                    if np.isfinite(scores[j]) and scores[j] > 0:
                        pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def ratio_matches(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = RATIO) -> np.ndarray:
    """Matches (m, 2) whose nearest neighbour is clearly nearer than the second (Lowe), in
    desc_a's order. Brute force by one matrix product: the descriptors are integers (uint8), so
    every squared distance |a|² + |b|² − 2 a·b is an integer below 2^24, exact in float32 in any
    order of summation — the same distances, nearest neighbours and matches as OpenCV's brute-force
    matcher (a tie for the nearest fails the ratio test either way), about four times faster."""
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int64)
    a, b = desc_a.astype(np.float32), desc_b.astype(np.float32)
    squared = (b * b).sum(1)[None, :] - 2 * (a @ b.T)  # + |a|², which orders no row, added below
    rows = np.arange(len(a))
    nearest = squared.argmin(1)
    first = squared[rows, nearest].copy()
    squared[rows, nearest] = np.inf
    norms = (a * a).sum(1)
    d1, d2 = (np.sqrt(np.maximum(v + norms, 0)).astype(np.float64) for v in (first, squared.min(1)))
    good = d1 < ratio * d2  # in double, as OpenCV's float distances compare in Python
    return np.stack([rows[good], nearest[good]], 1).astype(np.int64)


def keypoint_matches(a: KeyframeFeatures, b: KeyframeFeatures, ratio: float = RATIO) -> np.ndarray:
    """Keypoint matches (m, 2) between two keyframes: the ratio test (`ratio_matches`) on their
    descriptors. With a descriptor per orientation, each match is taken to its keypoints and made
    one-to-one: of several matches that share a keypoint on either side only the one with the
    nearest descriptors is kept; nearest first (ties: in a's order)."""
    m = ratio_matches(a.descriptors, b.descriptors, ratio)
    if not len(m) or not (a.every_orientation or b.every_orientation):
        return m
    distance = ((a.descriptors[m[:, 0]].astype(np.int32) - b.descriptors[m[:, 1]].astype(np.int32)) ** 2).sum(1)
    m = np.stack([a.owner[m[:, 0]], b.owner[m[:, 1]]], 1)[np.argsort(distance, kind="stable")]
    for side in (0, 1):
        _, first = np.unique(m[:, side], return_index=True)
        m = m[np.sort(first)]
    return m


def verify(xy_a: np.ndarray, xy_b: np.ndarray, matches: np.ndarray, intrinsics: np.ndarray | None,
           size: tuple[int, int]) -> np.ndarray:
    """The inlier matches of a RANSAC essential (intrinsics given) or fundamental matrix fit, or
    none when too few agree (see the module docstring)."""
    if len(matches) < MIN_INLIERS:
        return np.zeros((0, 2), np.int64)
    pa = xy_a[matches[:, 0]].astype(np.float64) - 0.5  # OpenCV's pixel centres are at integers
    pb = xy_b[matches[:, 1]].astype(np.float64) - 0.5
    try:
        if intrinsics is not None:
            _, mask = cv2.findEssentialMat(pa, pb, intrinsics, method=cv2.USAC_MAGSAC, prob=0.999,
                                           threshold=MAX_ERROR_PX)
        else:
            _, mask = cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, MAX_ERROR_PX, 0.999)
    except cv2.error:
        return np.zeros((0, 2), np.int64)
    if mask is None:
        return np.zeros((0, 2), np.int64)
    inliers = matches[mask.ravel().astype(bool)]
    if len(inliers) < MIN_INLIERS or len(inliers) < MIN_INLIER_RATIO * len(matches):
        return np.zeros((0, 2), np.int64)
    return inliers


def feature_tracks(keypoints: list[np.ndarray], pairs: list[tuple[int, int]], matches: list[np.ndarray]) -> Tracks:
    """Chain verified matches into tracks (union-find over (keyframe, keypoint)); a track that
    would hold two keypoints of one keyframe is cut to its first."""
    return track_nodes(keypoints, pairs, matches)[0]


def component_roots(count: int, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Per node of a graph on `count` nodes with edges (first[k], second[k]): the smallest node of
    its connected component (what a union-find that hangs the larger root under the smaller
    gives), by minimum-label propagation along the edges with pointer jumping, in whole arrays."""
    label = np.arange(count, dtype=np.int64)
    while True:
        low = np.minimum(label[first], label[second])
        new = label.copy()
        for ends in (first, second, label[first], label[second]):  # the nodes and their labels' nodes
            np.minimum.at(new, ends, low)
        while True:
            jumped = new[new]
            if np.array_equal(jumped, new):
                break
            new = jumped
        if np.array_equal(new, label):
            return label
        label = new


def track_nodes(keypoints: list[np.ndarray], pairs: list[tuple[int, int]],
                matches: list[np.ndarray]) -> tuple[Tracks, np.ndarray]:
    """`feature_tracks`, and per observation its keypoint as an index into all keyframes'
    keypoints in order (keyframe 0's first)."""
    offsets = np.concatenate([[0], np.cumsum([len(k) for k in keypoints])]).astype(np.int64)
    ends = [(offsets[a] + m[:, 0], offsets[b] + m[:, 1]) for (a, b), m in zip(pairs, matches)]
    first = np.concatenate([e[0] for e in ends]) if ends else np.zeros(0, np.int64)
    second = np.concatenate([e[1] for e in ends]) if ends else np.zeros(0, np.int64)
    used = np.zeros(offsets[-1], bool)
    used[first] = used[second] = True
    nodes = np.flatnonzero(used)
    if not len(nodes):
        return Tracks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), 0), np.zeros(0, np.int64)
    roots = component_roots(int(offsets[-1]), first, second)[nodes]
    frame = np.searchsorted(offsets, nodes, side="right") - 1
    order = np.lexsort((frame, roots))
    roots, frame, nodes = roots[order], frame[order], nodes[order]
    first_in_frame = np.ones(len(nodes), bool)
    first_in_frame[1:] = ~((roots[1:] == roots[:-1]) & (frame[1:] == frame[:-1]))
    roots, frame, nodes = roots[first_in_frame], frame[first_in_frame], nodes[first_in_frame]
    _, point, counts = np.unique(roots, return_inverse=True, return_counts=True)
    keep = counts[point] >= 2
    remap = np.cumsum(counts >= 2) - 1
    xy = np.concatenate(keypoints)[nodes[keep]].astype(np.float64)
    return Tracks(remap[point[keep]], frame[keep].astype(np.int64), xy, int((counts >= 2).sum())), nodes[keep]


@dataclass
class FeatureMatches:
    """The stage's result: verified pairs with their inlier matches, and the feature tracks."""

    keypoints: list[np.ndarray]  # (n, 2) SIFT keypoints of each keyframe, pixels at the working size
    pairs: list[tuple[int, int]]
    matches: list[np.ndarray]  # (m, 2) keypoint indices per verified pair
    tracks: Tracks
    stats: dict = field(default_factory=dict)

    def save(self, folder: Path) -> None:
        np.savez(folder / "keypoints.npz", count=len(self.keypoints),
                 **{f"k{i}": k for i, k in enumerate(self.keypoints)})
        np.savez(folder / "verified.npz", pairs=np.array(self.pairs, np.int64).reshape(-1, 2),
                 **{f"m{k}": m.astype(np.int32) for k, m in enumerate(self.matches)})
        self.tracks.save(folder / "feature_tracks.npz")
        (folder / "matches.json").write_text(json.dumps({"version": VERSION, **self.stats}, indent=1))

    @staticmethod
    def load(folder: Path) -> FeatureMatches:
        with np.load(folder / "verified.npz") as data:
            pairs = [tuple(int(v) for v in p) for p in data["pairs"]]
            matches = [data[f"m{k}"].astype(np.int64) for k in range(len(pairs))]
        with np.load(folder / "keypoints.npz") as data:
            keypoints = [data[f"k{i}"] for i in range(int(data["count"]))]
        stats = json.loads((folder / "matches.json").read_text())
        stats.pop("version", None)
        return FeatureMatches(keypoints, pairs, matches, Tracks.load(folder / "feature_tracks.npz"), stats)


@dataclass(frozen=True)
class MatchingOptions:
    """Whether keyframes are matched by appearance (`flowcam poses --[no-]feature-matches`), and
    how many features and retrieved pairs per keyframe."""

    feature_matches: bool = True  # SIFT matches between keyframes (neighbours, jumps, loops); off: flow only
    max_features: int = tuning(MAX_FEATURES)
    # RootSIFT, a descriptor per orientation (COLMAP's way): measured, and off (it helps COLMAP's
    # own answer, not the end result everywhere; benchmarks/README.md "RootSIFT over every orientation")
    every_orientation: bool = tuning(False)
    sequential: int = tuning(SEQUENTIAL)
    retrieved: int = tuning(RETRIEVED)

    def check(self) -> None:
        pass  # nothing a flag can get wrong


def run_matching(images: DiskArray, intrinsics: np.ndarray | None, folder: Path, reporter,
                 options: MatchingOptions = MatchingOptions(), workers: int | None = None) -> FeatureMatches:
    """The stage: features of every keyframe, candidate pairs, verified matches, feature tracks
    (`intrinsics`: known ones at the working size, for the essential matrix; None: unknown)."""
    from threadpoolctl import threadpool_limits

    max_features, retrieved = options.max_features, options.retrieved
    frames = len(images)
    size = (images.frame_shape[1], images.frame_shape[0])
    sift = []
    pool = ThreadPoolExecutor(max(1, workers or available_cores()), thread_name_prefix="match")
    try:  # OpenCV and numpy release the GIL: one keyframe, then one pair, per thread (BLAS on one)
        with reporter.stage("features", total=frames) as advance:
            for features in pool.map(lambda f: extract_features(images[f], max_features, options.every_orientation),
                                      range(frames)):
                sift.append(features)
                advance(1)
        keypoints = [f.xy for f in sift]
        words = [f.descriptors for f in sift]
        bow = bag_of_words(words, vocabulary(words)) if frames > LOCAL + 1 else None
        candidates = candidate_pairs(frames, bow, retrieved, sequential=options.sequential)

        def check(pair):
            a, b = pair
            cv2.setRNGSeed(a * 100_003 + b)  # OpenCV's RNG is per thread: seed per pair, whatever thread runs it
            return verify(keypoints[a], keypoints[b], keypoint_matches(sift[a], sift[b]), intrinsics, size)

        pairs, verified = [], []
        with reporter.stage("matching", total=len(candidates)) as advance, threadpool_limits(1, user_api="blas"):
            for pair, inliers in zip(candidates, pool.map(check, candidates)):
                if len(inliers):
                    pairs.append(pair)
                    verified.append(inliers)
                advance(1)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    tracks = feature_tracks(keypoints, pairs, verified)
    far = [(a, b) for a, b in pairs if b - a > 8]
    stats = {"keypoints_per_keyframe": float(np.mean([len(k) for k in keypoints])) if keypoints else 0.0,
             "candidate_pairs": len(candidates), "verified_pairs": len(pairs), "verified_far_pairs": len(far),
             "feature_tracks": tracks.count, "feature_observations": int(len(tracks.point)),
             "thresholds": {"ratio": RATIO, "ransac_px": MAX_ERROR_PX, "min_inliers": MIN_INLIERS,
                            "min_inlier_ratio": MIN_INLIER_RATIO,
                            "model": "essential (intrinsics known)" if intrinsics is not None else "fundamental"}}
    result = FeatureMatches(keypoints, pairs, verified, tracks, stats)
    result.save(folder)
    return result
