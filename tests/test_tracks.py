"""Flow tracks: chained through the keyframes, cut where flow broke, where the network trusts it least
and by span, grouped into the pieces their points hold together."""

from __future__ import annotations

import numpy as np

from flowcam_cli.tracks import Tracks, connected_pieces, split_at_pairs, split_by_span, split_unconfident


def test_tracks_are_cut_at_broken_pairs_and_keyframes_group_into_pieces():
    # track 0 over keyframes 0-3, track 1 over 2-4; the pair 1→2 is broken
    tracks = Tracks(np.repeat([0, 1], [4, 3]), np.r_[np.arange(4), np.arange(2, 5)], np.zeros((7, 2)), 2)
    cut = split_at_pairs(tracks, [1])
    assert sorted(tuple(cut.frame[cut.point == p]) for p in range(cut.count)) == [(0, 1), (2, 3), (2, 3, 4)]
    assert split_at_pairs(tracks, []).count == 2
    # keyframes 0-1 share 3 points, 2-4 share 3 points each, 1-2 only one: two pieces, 5 alone
    point = np.r_[np.repeat([0, 1, 2], 2), np.repeat([3, 4, 5], 3), [6, 6]]
    frame = np.r_[np.tile([0, 1], 3), np.tile([2, 3, 4], 3), [1, 2]]
    assert connected_pieces(point, frame, 6, min_shared=3) == [[2, 3, 4], [0, 1], [5]]
    assert connected_pieces(point, frame, 6, min_shared=1) == [[0, 1, 2, 3, 4], [5]]


def test_flow_tracks_are_cut_where_the_network_trusts_the_flow_least():
    """Two tracks over frames 0-3 on a 2x2 confidence grid over a 100x100 image: the right half
    of frame 2 is distrusted in the pair 1→2, so the track on the right is cut there."""
    left, right = [25.0, 50.0], [75.0, 50.0]
    tracks = Tracks(np.repeat([0, 1], 4), np.tile(np.arange(4), 2), np.array([left] * 4 + [right] * 4), 2)
    confidence = np.full((3, 2, 2), 0.5, np.float16)
    confidence[1, :, 1] = 0.01  # pair 1 (keyframe 2 back to 1), right column
    cut, steps = split_unconfident(tracks, confidence, (100, 100), 0.25)
    assert steps == 1
    assert cut.count == 3  # the left track whole, the right one in two pieces (0-1 and 2-3)
    pieces = sorted(tuple(cut.frame[cut.point == p]) for p in range(cut.count))
    assert pieces == [(0, 1), (0, 1, 2, 3), (2, 3)]
    none, steps = split_unconfident(tracks, confidence, (100, 100), 0.0)
    assert steps == 0 and none.count == 2  # a share of 0 cuts nothing


def test_flow_tracks_are_cut_into_pieces_of_at_most_the_span():
    """A track over keyframes 0-6 and one over 2-4, span 3: pieces 0-2, 3-5 (6 alone is dropped)
    and 2-4 whole."""
    tracks = Tracks(np.repeat([0, 1], [7, 3]), np.r_[np.arange(7), np.arange(2, 5)], np.zeros((10, 2)), 2)
    pieces = split_by_span(tracks, 3)
    assert sorted(tuple(pieces.frame[pieces.point == p]) for p in range(pieces.count)) == [(0, 1, 2), (2, 3, 4), (3, 4, 5)]
