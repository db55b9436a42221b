"""Shared test helpers: small videos and image folders made on the fly with OpenCV, a
`flowcam poses` call by flag names, stubs (a Ctrl-C at the N-th call), and the `poses` results
that several test files read (session-scoped: each is computed once per test run)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SHARED_DATA = SHARED / "data"

# -- the suite in parallel (pytest-xdist, `-n auto` in pyproject.toml) ---------------------------
# Each worker process gets a share of the cores of its own (its children inherit it): the
# pipeline sizes its threads by the cores it may use (`runtime.available_cores`), so workers
# side by side do not oversubscribe the machine — two workers with two threads each ran the suite
# slower than one process (their thread pools spinning against each other). On 2 cores that is
# one core, and so one thread, a worker; the multi-threaded paths keep tests that ask for threads
# (`test_frames.py::test_two_threads_give_the_results_of_one`, and the stages' own workers=2 tests).
MAX_WORKERS = 4  # more workers than this hold more memory than they save time


def _worker_number() -> int | None:
    name = os.environ.get("PYTEST_XDIST_WORKER", "")
    return int(name[2:]) if name.startswith("gw") and name[2:].isdigit() else None


def pytest_xdist_auto_num_workers(config) -> int:
    """`-n auto`: one worker per core this process may use, at most MAX_WORKERS."""
    return max(1, min(MAX_WORKERS, len(os.sched_getaffinity(0))))


def _pin_worker() -> None:
    worker, workers = _worker_number(), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    if worker is None or workers < 2:
        return
    cores = sorted(os.sched_getaffinity(0))
    share = max(1, len(cores) // workers)
    mine = cores[(worker * share) % len(cores):][:share]
    os.sched_setaffinity(0, set(mine))


_pin_worker()


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A colourful band-limited noise image (height, width, 3) uint8, rich enough for flow."""
    rng = np.random.default_rng(seed)
    out = np.zeros((height, width, 3), np.float32)
    for sigma, weight in ((1.5, 0.35), (4.0, 0.4), (12.0, 0.25)):
        noise = rng.standard_normal((height, width, 3)).astype(np.float32)
        noise = cv2.GaussianBlur(noise, (0, 0), sigma)
        out += weight * noise / (noise.std() + 1e-6)
    return np.clip(128 + 50 * out, 0, 255).astype(np.uint8)


def sliding_frames(n: int, speed_px: float, width: int = 96, height: int = 72, seed: int = 0) -> list[np.ndarray]:
    """n RGB frames of a window sliding right over a texture at `speed_px` per frame
    (so the image content moves left: flow a → b is (-speed, 0) per frame)."""
    big = texture(height, int(width + speed_px * n + 8), seed)
    frames = []
    for i in range(n):
        shift = speed_px * i
        m = np.float32([[1, 0, -shift], [0, 1, 0]])
        frames.append(cv2.warpAffine(big, m, (width, height), flags=cv2.INTER_LINEAR))
    return frames


def write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0, fourcc: str = "mp4v") -> Path:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    assert writer.isOpened(), f"test setup: cannot write {path}"
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def write_folder(folder: Path, frames: list[np.ndarray], pattern: str = "img{:d}.png") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        cv2.imwrite(str(folder / pattern.format(i)), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    return folder


@pytest.fixture
def moving_video(tmp_path) -> Path:
    """A 24-frame mp4 sliding 3 px per frame."""
    return write_video(tmp_path / "moving.mp4", sliding_frames(24, 3.0))


def poses(video: Path, out: Path, reporter=None, **flags) -> dict:
    """`flowcam poses VIDEO --out OUT` with these flags (by their names: resolution=128,
    refine="none"), through the command module; its summary as summary.json holds it."""
    from flowcam_cli.commands.poses import PosesOptions, run_poses
    from flowcam_cli.progress import Reporter

    return run_poses(Path(video), Path(out), PosesOptions.from_flags(**flags), reporter or Reporter()).to_dict()


def files_of(folder: Path) -> dict:
    """Every file under `folder` (relative path → bytes): a folder's state, to compare."""
    return {p.relative_to(folder): p.read_bytes() for p in Path(folder).rglob("*") if p.is_file()}


def interrupt_at_call(monkeypatch, target: str, call: int = 2) -> None:
    """Replace the function at `target` ("module.name") with one that sends this process SIGINT
    (a Ctrl-C) during its `call`-th call, then does what the original does."""
    import importlib

    module_name, name = target.rsplit(".", 1)
    original = getattr(importlib.import_module(module_name), name)
    calls = {"n": 0}

    def interrupting(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == call:
            os.kill(os.getpid(), signal.SIGINT)
        return original(*args, **kwargs)

    monkeypatch.setattr(target, interrupting)


def shared_sequence(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"shared test data {path} is not present")
    return path


# -- running flowcam as a user does -------------------------------------------------------------

EXAMPLE = REPO / "examples" / "orbit_room.mp4"


def flowcam(*args, timeout=300, **kwargs) -> subprocess.CompletedProcess:
    """`flowcam ARGS...` in a child process, its output captured."""
    return subprocess.run([sys.executable, "-m", "flowcam_cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kwargs)


def start_flowcam(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "flowcam_cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for(path: Path, process: subprocess.Popen, timeout: float = 240) -> None:
    """Wait until `path` exists, while `process` runs."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def tiny_model_config():
    """A network small enough to train a few steps in a test."""
    from flowcam_cli.model import ModelConfig

    return ModelConfig(widths=(8, 8, 16, 16), feature_dim=16, mlp_width=16, samples=8, pose_grid=8,
                       confidence_width=16)


# -- results several test files read (each computed once per run) -------------------------------

SMALL_FOCAL = 110.85  # the small clip's focal length (60° across 128 px: 110.851), as a user would give it
GEOMETRY_ONLY = {"network_depth_size": 16}  # for checks of the geometry: the network's depth maps, rarely used, small
QUICK = {"resolution": 64, "focal": SMALL_FOCAL, **GEOMETRY_ONLY}  # the quickest whole run of the small clip
QUICK_FLAGS = ("--resolution", "64", "--focal", "110.85", "--network-depth-size", "16")  # the same on the command line


@pytest.fixture(scope="session")
def small_clip(tmp_path_factory) -> Path:
    """A 24-frame synthetic orbit, 128x96 (mp4v), with its ground truth beside it (frames/,
    gt_poses.txt, intrinsics.txt)."""
    from flowcam_cli.training import synthetic

    def make(folder):
        seq = synthetic.render_sequence("orbit", "room", n_frames=24, width=128, height=96, seed=3, motion_scale=1.5)
        synthetic.write_sequence(seq, folder, video_name="clip.mp4")

    return computed_once(tmp_path_factory, "small_clip", make) / "clip.mp4"


def computed_once(tmp_path_factory, name: str, make) -> Path:
    """A folder of results that every test reads and none changes, made once per test run:
    `make(folder)` fills it in the first worker that asks, while the others wait for it (a lock
    in the folder all workers' temporary folders share). Without workers, in the run's own."""
    import fcntl

    base = tmp_path_factory.getbasetemp()
    root = base.parent if _worker_number() is not None else base
    folder, done = root / name, root / f"{name}.done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            if folder.exists():  # a worker that failed while making it
                import shutil

                shutil.rmtree(folder)
            folder.mkdir()
            make(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def small_result(small_clip, tmp_path_factory) -> Path:
    """`flowcam poses` on the small clip, quick (`QUICK`: 64 px, the focal length given), every
    other stage at its default: a result to render, fine-tune, evaluate and overwrite (tests that
    change it work on a copy)."""
    return computed_once(tmp_path_factory, "small_result", lambda folder: poses(small_clip, folder / "result",
                                                                                 **QUICK)) / "result"


@pytest.fixture(scope="session")
def orbit_sequence(tmp_path_factory):
    """A 36-frame synthetic orbit, 192x144, written with its exact depth (`write_sequence`)."""
    from flowcam_cli.training import synthetic

    seq = synthetic.render_sequence("orbit", "room", n_frames=36, width=192, height=144, seed=11, motion_scale=1.5)
    return seq, computed_once(tmp_path_factory, "orbit_sequence", lambda folder: synthetic.write_sequence(seq, folder))


@pytest.fixture(scope="session")
def orbit_result(orbit_sequence, tmp_path_factory):
    """`flowcam poses` on the orbit sequence at its defaults (intrinsics unknown), with the text
    model and COLMAP's dense workspace: (folder, summary as a dict)."""
    _, folder = orbit_sequence
    out = computed_once(tmp_path_factory, "orbit_result",
                        lambda made: poses(folder / "video.mp4", made / "out", text=True, dense_depth=True)) / "out"
    return out, json.loads((out / "summary.json").read_text())


def load_model(out):
    """sparse/0 of a result, read by pycolmap."""
    import pycolmap

    return pycolmap.Reconstruction(str(out / "sparse" / "0"))


def keyframe_depth(out, summary, seq):
    """Per keyframe of a run: its written depth map, its confidence in [0, 1] (at the map's size:
    the PNG is at the image size) and the exact depth at the map's size."""
    from flowcam_cli import video

    for name, index in zip(summary["images"], summary["keyframes"]["indices"]):
        stem = name.rsplit(".", 1)[0]
        estimate = np.load(out / "depth" / f"{stem}.npy")
        confidence = cv2.imread(str(out / "depth" / f"{stem}.confidence.png"), cv2.IMREAD_UNCHANGED) / 255
        confidence = video.resize_nearest(confidence, estimate.shape[::-1])
        yield estimate, confidence, video.resize_nearest(seq.depth[index].astype(np.float32), estimate.shape[::-1])


def same_cameras(a: Path, b: Path, tolerance: float = 1e-6) -> bool:
    """Whether two results' camera centres (trajectory.tum) agree to `tolerance` of their extent."""
    from flowcam_cli.evaluation import read_trajectory

    pa, pb = read_trajectory(a), read_trajectory(b)
    if pa.keys() != pb.keys():
        return False
    ca = np.stack([pa[k][:3, 3] for k in sorted(pa)])
    cb = np.stack([pb[k][:3, 3] for k in sorted(pb)])
    return np.abs(ca - cb).max() <= tolerance * np.abs(ca).max()


def known_intrinsics(seq) -> tuple:
    """fx, fy, cx, cy of a synthetic sequence (for `intrinsics=`)."""
    k = seq.intrinsics
    return (k[0, 0], k[1, 1], k[0, 2], k[1, 2])


def ground_truth(seq, indices=None) -> dict:
    """{source frame number: world_from_cam} of a synthetic sequence (`indices`: its frames' numbers)."""
    indices = range(len(seq.world_from_cam)) if indices is None else indices
    return {i: seq.world_from_cam[n] for n, i in enumerate(indices)}


def noisy_scene(rng, noise_px: float, frames: int = 8, points: int = 400, sideways: float = 0.25,
                 turn_deg: float = 3.0):
    """A sideways-moving, turning camera over random points, observations with Gaussian noise;
    the model starts at the truth (focal 200 px at 320x240). sideways=turn_deg=0: straight ahead."""
    import math

    from flowcam_cli import colmap

    k = np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]])
    xyz = rng.uniform([-3, -2, 4], [3, 2, 9], size=(points, 3))
    world = np.stack([np.eye(4)] * frames)
    for f in range(frames):
        world[f, :3, :3] = cv2.Rodrigues(np.array([0.0, math.radians(turn_deg * f), 0.0]))[0]
        world[f, :3, 3] = [sideways * f, 0.0, 0.05 * f]
    pix = []
    for f in range(frames):
        cam = (np.linalg.inv(world[f]) @ np.c_[xyz, np.ones(points)].T)[:3].T
        pix.append(cam[:, :2] / cam[:, 2:] * 200 + [160, 120] + rng.normal(0, noise_px, (points, 2)))
    pix = np.stack(pix)  # (frame, point, 2)
    seen = ((pix > 0) & (pix < [320, 240])).all(axis=(0, 2))  # by every camera
    xyz, pix, points = xyz[seen], pix[:, seen], int(seen.sum())
    observations = (np.tile(np.arange(points), frames), np.repeat(np.arange(frames), points),
                    pix.reshape(-1, 2) + 0.5)
    camera = colmap.make_camera("simple_pinhole", (320, 240), k)
    rec = colmap.build_reconstruction(world, [f"{f}.png" for f in range(frames)], camera, observations, xyz,
                                      np.zeros((points, 3), np.uint8))
    return rec


def random_trajectory(n: int, seed: int = 0) -> dict[int, np.ndarray]:
    """A smooth-ish random walk of n cameras keyed 0..n-1."""
    import torch

    from flowcam_cli import geometry as g

    rng = np.random.default_rng(seed)
    rot = g.rotation_from_axis_angle(torch.from_numpy(np.cumsum(rng.normal(0, 0.1, (n, 3)), 0)))
    centres = torch.from_numpy(np.cumsum(rng.normal(0, 0.3, (n, 3)), 0))
    return dict(enumerate(g.make_transform(rot, centres).numpy()))


def write_colmap(model_dir: Path, traj: dict[int, np.ndarray], rng=None) -> None:
    """A COLMAP model whose image ids are shuffled against frame order."""
    import pycolmap
    import torch

    from flowcam_cli import geometry as g

    model_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[50.0, 50.0, 32.0, 24.0],
                          camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    frames = sorted(traj)
    ids = (rng or np.random.default_rng(0)).permutation(len(frames)) + 1
    for image_id, k in zip(ids, frames):
        image = pycolmap.Image(name=f"frame_{k:06d}.png", camera_id=1, image_id=int(image_id))
        cam_from_world = g.invert(torch.from_numpy(traj[k])).numpy()[:3]
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world))
    rec.write(str(model_dir))


def assert_same_trajectory(a, b, tol=1e-9):
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=tol, rtol=0)


def synthetic_clip(folder: Path, name: str, kind: str, seed: int, frames: int = 20) -> Path:
    """A synthetic clip of `kind` in the room, 128x96 at 12 fps: folder/NAME.mp4."""
    from flowcam_cli.training import synthetic

    seq = synthetic.render_sequence(kind, "room", n_frames=frames, width=128, height=96, seed=seed, motion_scale=1.5)
    return write_video(folder / f"{name}.mp4", list(seq.images), fps=12.0)
