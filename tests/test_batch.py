"""Long videos and many videos: runs that resume after a kill, bounded memory, `flowcam batch`
with worker processes and Ray."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import write_video
from flowcam_cli import batch, pipeline
from flowcam_cli.training import synthetic
from flowcam_cli.cli import app
from flowcam_cli.errors import ConfigError
from flowcam_cli.evaluation import read_trajectory

runner = CliRunner()


def _clip(folder: Path, name: str, kind: str, seed: int, frames: int = 20) -> Path:
    seq = synthetic.render_sequence(kind, "room", n_frames=frames, width=128, height=96, seed=seed, motion_scale=1.5)
    return write_video(folder / f"{name}.mp4", list(seq.images), fps=12.0)


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("videos")
    _clip(folder, "orbit", "orbit", 5)
    _clip(folder, "forward", "forward", 6)
    (folder / "broken.mp4").write_bytes(b"this is not a video")
    return folder


FAST = pipeline.PosesOptions(resolution=128)


def same_cameras(a: Path, b: Path, tolerance: float = 1e-6) -> bool:
    pa, pb = read_trajectory(a), read_trajectory(b)
    if pa.keys() != pb.keys():
        return False
    ca = np.stack([pa[k][:3, 3] for k in sorted(pa)])
    cb = np.stack([pb[k][:3, 3] for k in sorted(pb)])
    return np.abs(ca - cb).max() <= tolerance * np.abs(ca).max()


# -- stages that resume -----------------------------------------------------------------------


def test_a_run_killed_between_stages_resumes_to_the_same_result(videos, tmp_path):
    clip = videos / "orbit.mp4"
    whole = tmp_path / "whole"
    pipeline.run_poses(clip, whole, FAST)
    out = tmp_path / "killed"
    process = subprocess.Popen([sys.executable, "-m", "flowcam_cli", "poses", str(clip), "--out", str(out),
                                "--resolution", "128", "--quiet"], stderr=subprocess.PIPE)
    flow_done = out / ".flowcam-partial" / "work" / "flow" / "stage.json"
    deadline = time.monotonic() + 240
    while not flow_done.exists():
        assert process.poll() is None, process.stderr.read()
        assert time.monotonic() < deadline
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (out / ".flowcam.json").exists() or json.loads((out / ".flowcam.json").read_text())["status"] != "complete"
    summary = pipeline.run_poses(clip, out, pipeline.PosesOptions(resolution=128, resume=True))
    assert {"keyframes", "flow"} <= set(summary["resumed_stages"])
    assert same_cameras(whole, out)
    assert json.loads((out / "summary.json").read_text())["keyframes"] == \
        json.loads((whole / "summary.json").read_text())["keyframes"]
    for name in ("depth", "images"):  # the exports are the same files
        assert sorted(p.name for p in (out / name).iterdir()) == sorted(p.name for p in (whole / name).iterdir())


def test_resume_with_other_settings_starts_again(videos, tmp_path):
    clip = videos / "orbit.mp4"
    out = tmp_path / "out"
    partial = out / ".flowcam-partial"
    partial.mkdir(parents=True)
    (partial / "run.json").write_text(json.dumps({"settings_hash": "something else"}))
    reporter_warnings = []

    class Collect(pipeline.Reporter):
        def warn(self, message):
            reporter_warnings.append(message)

    summary = pipeline.run_poses(clip, out, pipeline.PosesOptions(resolution=128, resume=True, refine="none"), Collect())
    assert summary["resumed_stages"] == []
    assert any("other settings" in w for w in reporter_warnings)


# -- bounded memory ---------------------------------------------------------------------------


def test_max_memory_bounds_the_adjustment(videos, tmp_path):
    cap = pipeline.max_observations("1.2G")
    assert 0 < cap < pipeline.max_observations(None)
    with pytest.raises(ConfigError, match="at least"):
        pipeline.max_observations("300M")
    from flowcam_cli import reconstruction, tracks

    many = tracks.Tracks(np.repeat(np.arange(10_000), 5), np.tile(np.arange(5), 10_000),
                         np.zeros((50_000, 2)), 10_000)
    kept, share = reconstruction.bounded(many, 20_000)
    assert len(kept.point) <= 20_000 and 0.3 < share < 0.5
    assert set(np.bincount(kept.point)) == {5}  # whole tracks are kept or dropped
    assert np.bincount(kept.frame).min() > 0.8 * np.bincount(kept.frame).max()  # every keyframe keeps its share


def test_a_run_under_max_memory_stays_under_it(tmp_path):
    """A clip whose adjustment alone would outgrow the budget (observations beyond what
    --max-memory allows) is adjusted on fewer observations, and the whole run (a child process)
    peaks under the bound."""
    clip = _clip(tmp_path, "long", "orbit", 9, frames=160)
    limit = "1G"
    log, status = tmp_path / "stderr.txt", tmp_path / "status.txt"
    # the child's own peak (VmHWM of its process image, written as it exits): os.wait4's
    # ru_maxrss would also hold this test process's peak, which a vforked child inherits at exec
    own_peak = (f"import atexit, pathlib, runpy, sys; atexit.register(lambda: pathlib.Path({str(status)!r})"
                ".write_text(pathlib.Path('/proc/self/status').read_text())); sys.argv[0] = 'flowcam'; "
                "runpy.run_module('flowcam_cli', run_name='__main__')")
    with log.open("w") as stderr:
        child = subprocess.run([sys.executable, "-c", own_peak, "poses", str(clip), "--out", str(tmp_path / "out"),
                                "--stride", "1", "--max-memory", limit, "--quiet"],
                               stdout=subprocess.DEVNULL, stderr=stderr)
    assert child.returncode == 0, log.read_text()
    peak = int(re.search(r"VmHWM:\s+(\d+) kB", status.read_text()).group(1)) * 1024
    refinement = json.loads((tmp_path / "out" / "summary.json").read_text())["refinement"]
    cap = pipeline.max_observations(limit)
    assert refinement["observations_before_cap"] > cap >= refinement["observations"]
    assert peak < 2**30, f"peak {peak / 2**20:.0f} MB"


# -- batch ------------------------------------------------------------------------------------


def test_inputs_are_listed_with_unique_readable_names(tmp_path):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "clip.mp4").write_bytes(b"x")
    images = tmp_path / "frames"
    images.mkdir()
    (images / "0.png").write_bytes(b"x")
    manifest = tmp_path / "list.csv"
    manifest.write_text("path,name,fov\na/clip.mp4,first,60\nnope.mp4,,\n")
    jobs = batch.list_jobs([str(tmp_path / "a" / "clip.mp4"), str(tmp_path / "b" / "clip.mp4"), str(images),
                            str(manifest)])
    names = [j.name for j in jobs]
    assert names == ["clip", "b_clip", "frames", "first", "nope"]
    assert jobs[3].overrides == {"fov": 60.0} and jobs[4].error and "not found" in jobs[4].error
    assert [j.name for j in batch.shard_of(jobs, "2/2")] == ["b_clip", "first"]
    with pytest.raises(ConfigError):
        batch.shard_of(jobs, "3/2")
    bad = tmp_path / "bad.csv"
    bad.write_text("path,colour\nx.mp4,red\n")
    with pytest.raises(ConfigError, match="colour"):
        batch.list_jobs([str(bad)])


def test_batch_statuses_skip_what_is_done_and_report_everything(videos, tmp_path):
    root = tmp_path / "root"
    first = runner.invoke(app, ["batch", str(videos), "--out", str(root), "--resolution", "128", "--quiet", "--json"])
    assert first.exit_code == 1  # one input failed
    report = json.loads(first.output)
    statuses = {row["name"]: row["status"] for row in report["videos"]}
    assert statuses == {"orbit": "done", "forward": "done", "broken": "failed"}
    rows = {row["name"]: row for row in report["videos"]}
    assert rows["orbit"]["keyframes"] > 3 and rows["orbit"]["verdict"] and rows["orbit"]["seconds"] > 0
    assert "cannot open" in rows["broken"]["error"]
    assert (root / "logs" / "broken.log").read_text().count("error") == 1
    stamp = (root / "orbit" / "summary.json").stat().st_mtime_ns
    second = runner.invoke(app, ["batch", str(videos), "--out", str(root), "--resolution", "128", "--quiet", "--json"])
    again = {row["name"]: row for row in json.loads(second.output)["videos"]}
    assert again["orbit"]["status"] == again["forward"]["status"] == "skipped"
    assert again["broken"]["status"] == "failed" and "earlier batch" in again["broken"]["note"]
    assert (root / "orbit" / "summary.json").stat().st_mtime_ns == stamp  # not recomputed
    csv_lines = (root / "batch.csv").read_text().splitlines()
    assert csv_lines[0].startswith("name,input,status") and len(csv_lines) == 4
    retried = runner.invoke(app, ["batch", str(videos), "--out", str(root), "--resolution", "128", "--quiet",
                                  "--json", "--retry-failed"])
    assert json.loads(retried.output)["counts"] == {"skipped": 2, "failed": 1}


def test_batch_refuses_a_root_that_is_not_its_own(videos, tmp_path):
    (tmp_path / "root").mkdir()
    (tmp_path / "root" / "mine.txt").write_text("x")
    result = runner.invoke(app, ["batch", str(videos / "orbit.mp4"), "--out", str(tmp_path / "root")])
    assert result.exit_code == 2 and "not a flowcam batch folder" in result.output


@pytest.fixture(scope="module")
def reference(videos, tmp_path_factory):
    root = tmp_path_factory.mktemp("ref") / "root"
    report = batch.run_batch([str(videos / "orbit.mp4"), str(videos / "forward.mp4")], root, FAST,
                             batch.BatchOptions(jobs=1, threads=1), pipeline.Reporter())
    assert report["counts"] == {"done": 2}
    return root


def test_two_worker_processes_give_the_same_results(videos, reference, tmp_path):
    root = tmp_path / "root"
    report = batch.run_batch([str(videos / "orbit.mp4"), str(videos / "forward.mp4")], root, FAST,
                             batch.BatchOptions(jobs=2, threads=1), pipeline.Reporter())
    assert report["counts"] == {"done": 2} and report["jobs"] == 2 and report["threads_per_job"] == 1
    for name in ("orbit", "forward"):
        assert same_cameras(reference / name, root / name)
        assert report["videos"][["orbit", "forward"].index(name)]["peak_memory_mb"] > 100


def test_the_ray_engine_gives_the_same_results(videos, reference, tmp_path):
    pytest.importorskip("ray")
    root = tmp_path / "root"
    report = batch.run_batch([str(videos / "orbit.mp4"), str(videos / "forward.mp4")], root, FAST,
                             batch.BatchOptions(jobs=2, threads=1, engine="ray"), pipeline.Reporter())
    assert report["counts"] == {"done": 2}, report
    for name in ("orbit", "forward"):
        assert same_cameras(reference / name, root / name)


def _report_threads(job: dict, root: str, options: dict) -> dict:
    """A stand-in batch worker (run in a spawned process): what its BLAS and OpenMP were told."""
    import numpy  # noqa: F401  (loaded, as in a real worker, before anything could set a count)

    return {"name": job["name"], "input": job["input"], "status": "done",
            "env": {name: os.environ.get(name) for name in batch.BLAS_THREAD_VARIABLES}}


def test_batch_workers_size_blas_and_openmp_to_their_share_of_the_cores(tmp_path, monkeypatch):
    """numpy's BLAS and OpenMP size their thread pools on load, before the worker's initializer
    runs, so without the environment each of two workers used every core (measured: --jobs 2
    1.06x over --jobs 1, Ray, whose workers get it, 1.31x). A count the user set is kept, and the
    driver's environment is left as it was."""
    for name in batch.BLAS_THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "7")
    monkeypatch.setattr(batch, "_local_worker", _report_threads)
    rows = []
    jobs = [batch.Job(name=f"v{i}", input=f"v{i}.mp4") for i in range(2)]
    batch._run_local(jobs, tmp_path, {}, 2, 1, rows.append)
    assert len(rows) == 2
    for row in rows:
        assert row["env"] == {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "7"}
    assert "OMP_NUM_THREADS" not in os.environ and "OPENBLAS_NUM_THREADS" not in os.environ
    assert os.environ["MKL_NUM_THREADS"] == "7"


_BLAS_THREADS = """
import json, sys
import numpy  # noqa: F401  (BLAS sizes its pool here, before any option is read)
from threadpoolctl import threadpool_info
from flowcam_cli.pipeline import configure_threads
configure_threads(None if sys.argv[1] == "default" else int(sys.argv[1]))
print(json.dumps(sorted({pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"})))
"""


@pytest.mark.parametrize("threads, environment, expected", [
    ("1", {}, [1]),  # poses --threads 1: numpy's BLAS too, not only OpenCV, torch and Ceres
    ("default", {"OPENBLAS_NUM_THREADS": "1"}, [1]),  # the default never raises the user's count
    ("3", {"OPENBLAS_NUM_THREADS": "1"}, [3]),  # an explicit --threads is what it says
])
def test_threads_bound_numpys_blas(threads, environment, expected):
    env = {key: value for key, value in os.environ.items() if key not in batch.BLAS_THREAD_VARIABLES}
    result = subprocess.run([sys.executable, "-c", _BLAS_THREADS, threads], env={**env, **environment},
                            capture_output=True, text=True, check=True)
    assert json.loads(result.stdout) == expected
