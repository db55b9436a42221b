"""Feature matches: SIFT verified by the essential matrix recovers a wide-baseline pose by PnP;
retrieval pairs revisits whatever the block size."""

from __future__ import annotations

import numpy as np

from flowcam_cli import flow, matching


def _verified_matches(image_a, image_b, intrinsics):
    """matching.py's verified SIFT matches between two images, as matched pixels xy_a, xy_b."""
    a, b = matching.extract_features(image_a), matching.extract_features(image_b)
    m = matching.verify(a.xy, b.xy, matching.keypoint_matches(a, b), intrinsics, (image_a.shape[1], image_a.shape[0]))
    return a.xy[m[:, 0]].astype(np.float64), b.xy[m[:, 1]].astype(np.float64)


def test_sift_matches_and_pnp_recover_a_wide_baseline_pose():
    """Where flow fails (a jump), feature matches + the first view's depth give the pose."""
    import torch

    from flowcam_cli import geometry
    from flowcam_cli.training import synthetic

    seq = synthetic.render_sequence("orbit", "room", n_frames=24, width=256, height=192, seed=2, motion_scale=2.0)
    a, b = 0, 12  # a wide jump: tens of pixels of motion
    xy_a, xy_b = _verified_matches(seq.images[a], seq.images[b], seq.intrinsics)
    assert len(xy_a) >= 30
    rows = np.clip((xy_a[:, 1]).astype(int), 0, 191)
    cols = np.clip((xy_a[:, 0]).astype(int), 0, 255)
    rays = np.c_[xy_a, np.ones(len(xy_a))] @ np.linalg.inv(seq.intrinsics).T
    points = rays * seq.depth[a][rows, cols][:, None]
    b_from_a, inliers = flow.pose_from_matches(points, xy_b, seq.intrinsics)
    truth = geometry.relative(torch.tensor(seq.world_from_cam[b]), torch.tensor(seq.world_from_cam[a])).numpy()
    assert b_from_a is not None and len(inliers) >= 20
    angle = np.degrees(np.arccos(np.clip((np.trace(b_from_a[:3, :3].T @ truth[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 1.0
    assert np.linalg.norm(b_from_a[:3, 3] - truth[:3, 3]) < 0.05 * np.linalg.norm(truth[:3, 3]) + 0.02
    empty = _verified_matches(np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64, 3), np.uint8), seq.intrinsics)
    assert len(empty[0]) == 0


def test_retrieval_pairs_revisits_and_does_not_depend_on_how_many_rows_are_scored_at_once(monkeypatch):
    """Candidate pairs: every pair up to SEQUENTIAL apart, the quadratic overlap (i, i + 2^k) and
    each keyframe's most similar ones beyond LOCAL; a revisit (keyframe 29 looks like 1) is found,
    scored in blocks or at once."""
    rng = np.random.default_rng(3)
    bow = rng.random((30, 16)).astype(np.float32)
    bow[29] = bow[1] + 1e-3
    bow /= np.linalg.norm(bow, axis=1, keepdims=True)
    at_once = matching.candidate_pairs(30, bow, retrieved=2)
    assert matching.candidate_pairs(30, bow, retrieved=2, rows=7) == at_once
    assert (1, 29) in at_once and (0, 2) in at_once and (0, 16) in at_once and (0, 3) not in at_once
    # neighbours: the feature-only global mapper (COLMAP's own answer) needs its strongest pairs
    assert all((i, i + 1) in at_once and (i, i + 2) in at_once for i in range(28))
    assert (0, 1) not in matching.candidate_pairs(30, None, sequential=0)
    assert all(b - a >= matching.LOCAL for a, b in set(at_once) - set(matching.candidate_pairs(30, None)))


def test_keypoints_are_one_per_position_so_no_3d_point_is_written_twice():
    """OpenCV's SIFT repeats a keypoint for every dominant orientation; matched on both sides,
    such a pair became two 3D points with the same position and separate observations. With
    `every_orientation` each orientation keeps its (RootSIFT) descriptor, owned by its position's
    keypoint, the strongest there."""
    import cv2

    from flowcam_cli.training import synthetic

    image = synthetic.render_sequence("orbit", "room", n_frames=2, width=320, height=240, seed=1).images[0]
    raw, raw_desc = cv2.SIFT_create(nfeatures=matching.MAX_FEATURES, contrastThreshold=0.02).detectAndCompute(
        cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
    raw_xy = np.array([k.pt for k in raw], np.float32) + 0.5
    assert len(np.unique(raw_xy, axis=0)) < len(raw_xy)  # the image does hold repeated keypoints
    plain = matching.extract_features(image)
    assert len(np.unique(plain.xy, axis=0)) == len(plain.xy) == len(plain.descriptors) == len(np.unique(raw_xy, axis=0))
    features = matching.extract_features(image, every_orientation=True)
    xy = features.xy
    assert np.array_equal(xy, plain.xy)
    assert len(features.descriptors) == len(features.owner) == len(raw)
    assert np.array_equal(xy[features.owner], raw_xy)  # every descriptor owned by the keypoint at its place
    assert np.array_equal(features.descriptors, matching.root_sift(raw_desc))
    response = np.array([k.response for k in raw])
    strongest = [np.flatnonzero(features.owner == i)[np.argmax(response[features.owner == i])] for i in range(len(xy))]
    assert np.all(np.diff(strongest) > 0)  # keypoints in OpenCV's order of each position's strongest


def test_root_sift_compares_descriptors_by_the_hellinger_kernel():
    """RootSIFT's squared distance is 512² (2 − 2 Σ √(p q)) for L1-normalised p, q, up to rounding."""
    rng = np.random.default_rng(5)
    a, b = rng.integers(0, 160, (2, 50, 128))
    ra, rb = matching.root_sift(a).astype(np.float64), matching.root_sift(b).astype(np.float64)
    p, q = a / a.sum(1, keepdims=True), b / b.sum(1, keepdims=True)
    hellinger = 512 ** 2 * (2 - 2 * np.sqrt(p * q).sum(1))
    assert np.allclose(((ra - rb) ** 2).sum(1), hellinger, rtol=0.02)
    assert np.allclose((ra ** 2).sum(1), 512 ** 2, rtol=0.01)


def test_keypoint_matches_are_one_to_one_by_nearest_descriptor():
    """Two orientations of one keypoint matched to two keypoints of the other view keep only the
    nearer match; matches come out nearest first, as keypoint indices."""
    rng = np.random.default_rng(6)
    base = rng.integers(0, 256, (4, 128)).astype(np.int64)

    def near(d, step):
        out = d.copy()
        out[:step] = np.clip(out[:step] + 3, 0, 255)
        return out

    # a: keypoint 0 with two orientations (descriptors 0 and 1), keypoints 1, 2
    a = matching.KeyframeFeatures(np.zeros((3, 2), np.float32), base.astype(np.uint8), np.array([0, 0, 1, 2]), True)
    # b: keypoint 0 like a's first orientation (far), keypoint 1 like its second (near), keypoint 2 like a's keypoint 1
    b = matching.KeyframeFeatures(np.zeros((3, 2), np.float32),
                                  np.stack([near(base[0], 40), near(base[1], 2), near(base[2], 10)]).astype(np.uint8),
                                  np.array([0, 1, 2]), True)
    assert len(matching.ratio_matches(a.descriptors, b.descriptors)) == 3  # both orientations match something
    found = matching.keypoint_matches(a, b)
    assert found.tolist() == [[0, 1], [1, 2]]
    plain_a = matching.KeyframeFeatures(a.xy, a.descriptors[[0, 2, 3]], np.arange(3))  # one descriptor each
    plain_b = matching.KeyframeFeatures(b.xy, b.descriptors, np.arange(3))
    assert np.array_equal(matching.keypoint_matches(plain_a, plain_b),  # plain SIFT: the ratio test's matches as they are
                          matching.ratio_matches(plain_a.descriptors, plain_b.descriptors))


def _union_find_roots(count, first, second):
    """The reference: a union-find that hangs the larger root under the smaller."""
    parent = list(range(count))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in zip(first.tolist(), second.tolist()):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    return np.array([find(x) for x in range(count)])


def test_component_roots_are_each_components_smallest_node():
    """The whole-array union-find gives the reference's roots on random graphs, on a long chain
    whose edges run against the labels' flow (the most propagation steps), and without edges."""
    rng = np.random.default_rng(3)
    for count, edges in [(50, 30), (400, 380), (2000, 1500)]:
        first, second = rng.integers(0, count, edges), rng.integers(0, count, edges)
        assert np.array_equal(matching.component_roots(count, first, second), _union_find_roots(count, first, second))
    chain = np.arange(999, 0, -1)
    roots = matching.component_roots(1000, chain, chain - 1)
    assert np.array_equal(roots, np.zeros(1000, np.int64))
    assert np.array_equal(matching.component_roots(5, np.zeros(0, np.int64), np.zeros(0, np.int64)), np.arange(5))


def _opencv_ratio_matches(desc_a, desc_b, ratio=matching.RATIO):
    """The reference: OpenCV's brute-force two nearest neighbours and Lowe's ratio test."""
    import cv2

    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(desc_a.astype(np.float32), desc_b.astype(np.float32), k=2)
    return np.array([(m.queryIdx, m.trainIdx) for m, *rest in pairs if rest and m.distance < ratio * rest[0].distance],
                    np.int64).reshape(-1, 2)


def test_the_ratio_test_by_one_matrix_product_gives_opencvs_matches():
    """Integer descriptors make every squared distance exact in float32: the matches equal
    OpenCV's brute-force matcher's, on SIFT descriptors of two views and on random descriptors
    with exact duplicates (a tie for the nearest fails the ratio test in both)."""
    from flowcam_cli.training import synthetic

    seq = synthetic.render_sequence("orbit", "room", n_frames=2, width=320, height=240, seed=1)
    desc_a, desc_b = (matching.extract_features(image).descriptors for image in seq.images)
    assert len(desc_a) > 100 and len(desc_b) > 100
    found = matching.ratio_matches(desc_a, desc_b)
    assert len(found) > 50 and np.array_equal(found, _opencv_ratio_matches(desc_a, desc_b))
    rng = np.random.default_rng(4)
    a = rng.integers(0, 256, (300, 128)).astype(np.uint8)
    near = a[20:40].copy()
    near[:, 0] = np.where(near[:, 0] < 255, near[:, 0] + 1, near[:, 0] - 1)
    b = np.concatenate([a[:40], a[:20], near, rng.integers(0, 256, (200, 128)).astype(np.uint8)])
    found = matching.ratio_matches(a, b)
    assert np.array_equal(found, _opencv_ratio_matches(a, b))
    assert not np.isin(np.arange(20), found[:, 0]).any()  # two exact twins in b: no clear nearest
    assert np.array_equal(found[:20], np.stack([np.arange(20, 40)] * 2, 1))  # a twin and a near one: the twin
    assert matching.ratio_matches(a[:1], b).shape == (0, 2)
