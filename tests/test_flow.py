"""Optical flow: direction convention, accuracy on known motion, consistency mask, cache."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from flowcam_cli import flow
from flowcam_cli.errors import CheckpointError, ConfigError

from conftest import sliding_frames


def test_dis_recovers_a_known_translation_with_the_documented_sign():
    a, b = sliding_frames(2, 3.0, width=128, height=96)  # content moves 3 px left from a to b
    f = flow.DISFlow("medium")(a, b)
    inner = f[8:-8, 8:-16]
    assert np.median(inner[..., 0]) == pytest.approx(-3.0, abs=0.1)
    assert np.median(inner[..., 1]) == pytest.approx(0.0, abs=0.1)
    epe = np.sqrt(((inner - np.array([-3.0, 0.0])) ** 2).sum(-1)).mean()
    assert epe < 0.3


def test_pair_flows_are_forward_and_backward_with_masks():
    frames = sliding_frames(4, 4.0, width=128, height=96)
    pf = flow.pair_flows(frames, flow.DISFlow("medium"))
    assert pf.forward_px.shape == (3, 96, 128, 2) and pf.forward_valid.shape == (3, 96, 128)
    assert np.median(pf.forward_px[..., 0]) == pytest.approx(-4.0, abs=0.15)
    assert np.median(pf.backward_px[..., 0]) == pytest.approx(4.0, abs=0.15)
    # content leaving the view: forward flow of a's leftmost columns points outside b
    assert pf.forward_valid[:, 20:-20, :2].mean() < 0.2
    assert pf.forward_valid[:, 10:-10, 10:-10].mean() > 0.95


def test_pair_flows_in_threads_match_one_thread_exactly():
    frames = sliding_frames(6, 3.0, width=128, height=96)
    threads_before = cv2.getNumThreads()
    calls = []
    one = flow.pair_flows(frames, flow.DISFlow("medium"), workers=1)
    many = flow.pair_flows(frames, flow.DISFlow("medium"), workers=3, on_pair=lambda: calls.append(1))
    assert np.array_equal(one.forward_px, many.forward_px) and np.array_equal(one.backward_px, many.backward_px)
    assert np.array_equal(one.forward_valid, many.forward_valid)
    assert len(calls) == 5  # progress once per pair
    assert cv2.getNumThreads() == threads_before  # OpenCV's threading is restored


class _FailingFlow:
    """Zero flow that fails on its third solve; copies share the call count."""

    name = "failing"

    def __init__(self, calls, lock=None):
        import threading

        self.calls, self.lock = calls, lock or threading.Lock()

    def copy(self):
        return _FailingFlow(self.calls, self.lock)

    def __call__(self, image_a, image_b):
        with self.lock:  # this solve's number, counted once (two threads appending before either
            self.calls.append(1)  # read the count skipped the third)
            number = len(self.calls)
        time.sleep(0.01)
        if number == 3:
            raise KeyboardInterrupt  # as Ctrl-C would arrive
        return np.zeros((*image_a.shape[:2], 2), np.float32)


def test_pair_flows_stop_soon_after_an_interrupt():
    frames = sliding_frames(41, 1.0, width=32, height=24)
    calls = []
    with pytest.raises(KeyboardInterrupt):
        flow.pair_flows(frames, _FailingFlow(calls), workers=2)
    assert len(calls) < 10  # the 40 queued pairs (80 solves) were dropped, not all solved first


def test_consistency_mask_flags_inconsistent_flow():
    height, width = 40, 50
    forward = np.full((height, width, 2), (2.0, 0.0), np.float32)
    backward = np.full((height, width, 2), (-2.0, 0.0), np.float32)
    assert flow.consistency_mask(forward, backward)[:, :-3].all()
    backward[10:20, 10:20] = (5.0, 5.0)  # an occlusion-like disagreement
    mask = flow.consistency_mask(forward, backward)
    assert not mask[12:18, 9:16].any()
    assert mask[30:, :-3].all()


def test_consistency_mask_decides_the_edge_exactly():
    """A step lands inside when x + step <= size - 0.5, decided on the exact sum: a step of
    5.5 + 2^-20 from row 733 of 739 rounds onto the edge (738.5) in float32 but lies past it."""
    height, width = 739, 4
    step = np.float32(5.5) + np.float32(2.0**-20)
    assert np.float32(733) + step == np.float32(738.5)  # a float32 sum would call row 733 inside
    forward = np.zeros((height, width, 2), np.float32)
    forward[..., 1] = step
    backward = -forward
    mask = flow.consistency_mask(forward, backward)
    assert mask[:733].all() and not mask[733:].any()
    at = flow.consistent_at(forward, backward, np.array([[1, 732], [1, 733]]))
    assert at.tolist() == [True, False]


def test_consistent_at_every_pixel_is_the_whole_image_check():
    """`consistent_at` on every pixel gives `consistency_mask`'s booleans exactly (the frames'
    depth uses the whole-image check where its map is at the working size)."""
    rng = np.random.default_rng(5)
    height, width = 30, 41
    rows, cols = np.mgrid[0:height, 0:width]
    forward = np.stack([3 * np.sin(cols / 7.0) + 1.3, 2 * np.cos(rows / 5.0) - 0.7], -1).astype(np.float32)
    backward = (-forward + rng.normal(size=(height, width, 2)) * 0.5).astype(np.float32)
    every = np.c_[cols.ravel(), rows.ravel()]
    whole = flow.consistency_mask(forward, backward)
    assert 0.2 < whole.mean() < 0.95  # both kinds of pixel occur
    assert np.array_equal(flow.consistent_at(forward, backward, every), whole.ravel())


def test_cache_round_trip(tmp_path):
    frames = sliding_frames(3, 2.0)
    pf = flow.pair_flows(frames, flow.DISFlow("fast"))
    pf.save(tmp_path / "flow.npz")
    back = flow.PairFlow.load(tmp_path / "flow.npz")
    assert np.abs(back.forward_px - pf.forward_px).max() < 0.02
    assert np.array_equal(back.backward_valid, pf.backward_valid)
    assert back.method == "dis"


def test_the_flow_of_a_picture_inside_bars_is_the_flow_of_the_picture_alone(tmp_path):
    """Black bars around the picture: the flow stage solves the picture as if the keyframes were
    cropped to it (bars pull DIS's flow near the picture's edges towards their zero), and outside
    it the flow is invalid (in the bars it is consistent, zero both ways, and means nothing)."""
    from flowcam_cli.arrays import DiskArray

    frames = sliding_frames(4, 2.0)
    barred = [np.pad(f, ((20, 20), (0, 0), (0, 0))) for f in frames]
    stacks = {}
    for name, images in (("plain", frames), ("barred", barred)):
        stacks[name] = DiskArray.create(tmp_path / f"{name}.npy", (len(images), *images[0].shape), np.uint8)
        for k, image in enumerate(images):
            stacks[name].write(k, image)
    for name in "abc":
        (tmp_path / name).mkdir()
    plain = flow.compute_flow_set(stacks["plain"], flow.DISFlow("medium"), tmp_path / "a")
    picture = (0, 20, 96, 92)
    inside = flow.compute_flow_set(stacks["barred"], flow.DISFlow("medium"), tmp_path / "b", picture=picture)
    whole = flow.compute_flow_set(stacks["barred"], flow.DISFlow("medium"), tmp_path / "c")
    for k in range(3):
        field, valid = inside.one_way(k)
        ref_field, ref_valid = plain.one_way(k)
        assert np.array_equal(field[20:92], ref_field) and np.array_equal(valid[20:92], ref_valid)
        assert not valid[:20].any() and not valid[92:].any()
        assert whole.one_way(k)[1][:20].mean() > 0.9  # without the picture the bars pass the check
    assert inside.consistent_fraction == plain.consistent_fraction  # of the picture's pixels


def test_raft_needs_weights_and_unknown_methods_fail(tmp_path):
    with pytest.raises(ConfigError, match="flow-weights"):
        flow.make_flow_estimator("raft")
    with pytest.raises(CheckpointError):
        flow.make_flow_estimator("raft", weights=tmp_path / "missing.pth")
    with pytest.raises(ConfigError):
        flow.make_flow_estimator("farneback")


def _ground_truth_flow(seq, a, b):
    """Flow a → b implied by the renderer's depth and poses, and where it is visible in b."""
    import torch

    from flowcam_cli import geometry

    intrinsics = torch.tensor(seq.intrinsics)
    world = torch.tensor(seq.world_from_cam)
    depth = torch.tensor(seq.depth, dtype=torch.float64)
    b_from_a = geometry.relative(world[b], world[a])
    gt = geometry.pose_induced_flow(depth[a], intrinsics, b_from_a).numpy()
    points = geometry.transform_points(b_from_a, geometry.unproject_depth(depth[a], intrinsics).reshape(-1, 3))
    pixels, z = geometry.project_points(points, intrinsics)
    height, width = seq.depth.shape[1:]
    pixels, z = pixels.numpy().reshape(height, width, 2), z.numpy().reshape(height, width)
    inside = (pixels[..., 0] > 0) & (pixels[..., 0] < width) & (pixels[..., 1] > 0) & (pixels[..., 1] < height)
    col = np.clip(pixels[..., 0].astype(int), 0, width - 1)
    row = np.clip(pixels[..., 1].astype(int), 0, height - 1)
    visible = inside & (np.abs(seq.depth[b][row, col] - z) < 0.02 * z)
    return gt, visible


@pytest.mark.parametrize("kind", ["orbit", "forward", "pan"])
def test_dis_agrees_with_the_renderers_ground_truth_flow(kind):
    from flowcam_cli.training import synthetic

    seq = synthetic.render_sequence(kind, "room", n_frames=4, width=256, height=192, seed=2)
    gt, visible = _ground_truth_flow(seq, 0, 3)
    assert visible.mean() > 0.7
    estimate = flow.DISFlow("medium")(seq.images[0], seq.images[3])
    epe = np.sqrt(((estimate - gt) ** 2).sum(-1))[visible]
    # measured: mean end-point error 0.34 px (orbit, 11 px mean motion), 0.25 (forward), 0.15 (pan)
    assert np.sqrt((gt**2).sum(-1))[visible].mean() > 4.0  # the motion is not trivial
    assert epe.mean() < 0.6 and np.median(epe) < 0.3
