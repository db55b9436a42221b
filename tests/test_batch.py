"""Long videos and many videos: runs that resume after a kill, bounded memory, `flowcam batch`
with worker processes and Ray."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flowcam_cli.cli import app
from flowcam_cli.commands import batch
from flowcam_cli.commands.poses import PosesOptions
from flowcam_cli.errors import ConfigError
from flowcam_cli.progress import Reporter

from conftest import QUICK, same_cameras, synthetic_clip

runner = CliRunner()


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("videos")
    synthetic_clip(folder, "orbit", "orbit", 5)
    synthetic_clip(folder, "forward", "forward", 6)
    (folder / "broken.mp4").write_bytes(b"this is not a video")
    return folder


FAST = PosesOptions.from_flags(**QUICK)
BATCH_FLAGS = ("--resolution", "64", "--focal", "110.85")  # QUICK, as far as `batch` takes its flags


# -- stages that resume -----------------------------------------------------------------------


# -- bounded memory ---------------------------------------------------------------------------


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


def test_manifest_and_flags_carry_every_frame_and_the_downscales(tmp_path, monkeypatch):
    from flowcam_cli.commands.poses import PosesOptions

    (tmp_path / "clip.mp4").write_bytes(b"x")
    manifest = tmp_path / "list.csv"
    manifest.write_text("path,frames,every,downscales\nclip.mp4,all,2,1\n")
    job, = batch.list_jobs([str(manifest)])
    assert job.overrides == {"frames": "all", "every": 2, "downscales": 1}
    options = PosesOptions.from_flags().with_flags(**job.overrides)
    assert (options.frames.frames, options.frames.every, options.export.downscales) == ("all", 2, 1)
    seen = {}

    def run_batch(inputs, out, options, batch_options, reporter):
        seen["options"] = options
        return {"counts": {}, "inputs": 0, "seconds": 0, "videos": []}

    monkeypatch.setattr("flowcam_cli.commands.batch.run_batch", run_batch)
    result = runner.invoke(app, ["batch", str(tmp_path / "clip.mp4"), "--out", str(tmp_path / "root"),
                                 "--frames", "all", "--every", "3", "--downscales", "0", "--quiet"])
    assert result.exit_code == 0, result.output
    chosen = seen["options"]
    assert (chosen.frames.frames, chosen.frames.every, chosen.export.downscales) == ("all", 3, 0)


def test_a_batch_asked_again_for_every_frame_reuses_its_stages_and_counts_every_registered_frame(small_clip,
                                                                                                   tmp_path):
    """A done result asked again with other settings is made again from the stages they leave
    unchanged (`poses --resume`), and the report's `registered` counts the frames too."""
    root = tmp_path / "root"
    first = runner.invoke(app, ["batch", str(small_clip), "--out", str(root), *BATCH_FLAGS, "--quiet", "--json"])
    row = json.loads(first.output)["videos"][0]
    assert row["status"] == "done" and row["registered"] == row["keyframes"] < row["frames"] == 24
    again = runner.invoke(app, ["batch", str(small_clip), "--out", str(root), *BATCH_FLAGS, "--frames", "all",
                                "--quiet", "--json"])
    row = json.loads(again.output)["videos"][0]
    assert row["status"] == "done" and row["registered"] == 24
    summary = json.loads((root / row["name"] / "summary.json").read_text())
    assert {"keyframes", "flow", "inference", "tracks", "reconstruction"} <= set(summary["resumed_stages"])


def test_batch_statuses_skip_what_is_done_and_report_everything(videos, tmp_path):
    root = tmp_path / "root"
    first = runner.invoke(app, ["batch", str(videos), "--out", str(root), *BATCH_FLAGS, "--quiet", "--json"])
    assert first.exit_code == 1  # one input failed
    report = json.loads(first.output)
    statuses = {row["name"]: row["status"] for row in report["videos"]}
    assert statuses == {"orbit": "done", "forward": "done", "broken": "failed"}
    rows = {row["name"]: row for row in report["videos"]}
    orbit = rows["orbit"]
    assert orbit["keyframes"] > 3 and orbit["verdict"] and orbit["depth_verdict"] and orbit["seconds"] > 0
    assert "cannot open" in rows["broken"]["error"]
    assert (root / "logs" / "broken.log").read_text().count("error") == 1
    stamp = (root / "orbit" / "summary.json").stat().st_mtime_ns
    second = runner.invoke(app, ["batch", str(videos), "--out", str(root), *BATCH_FLAGS, "--quiet", "--json"])
    again = {row["name"]: row for row in json.loads(second.output)["videos"]}
    assert again["orbit"]["status"] == again["forward"]["status"] == "skipped"
    assert again["broken"]["status"] == "failed" and "earlier batch" in again["broken"]["note"]
    assert (root / "orbit" / "summary.json").stat().st_mtime_ns == stamp  # not recomputed
    csv_lines = (root / "batch.csv").read_text().splitlines()
    assert csv_lines[0].startswith("name,input,status") and len(csv_lines) == 4
    retried = runner.invoke(app, ["batch", str(videos), "--out", str(root), *BATCH_FLAGS, "--quiet",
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
                             batch.BatchOptions(jobs=1, threads=1), Reporter())
    assert report["counts"] == {"done": 2}
    return root


def test_two_worker_processes_give_the_same_results(videos, reference, tmp_path):
    root = tmp_path / "root"
    report = batch.run_batch([str(videos / "orbit.mp4"), str(videos / "forward.mp4")], root, FAST,
                             batch.BatchOptions(jobs=2, threads=1), Reporter())
    assert report["counts"] == {"done": 2} and report["jobs"] == 2 and report["threads_per_job"] == 1
    for name in ("orbit", "forward"):
        assert same_cameras(reference / name, root / name)
        assert report["videos"][["orbit", "forward"].index(name)]["peak_memory_mb"] > 100


def test_the_ray_engine_gives_the_same_results(videos, reference, tmp_path):
    pytest.importorskip("ray")
    root = tmp_path / "root"
    report = batch.run_batch([str(videos / "orbit.mp4"), str(videos / "forward.mp4")], root, FAST,
                             batch.BatchOptions(jobs=2, threads=1, engine="ray"), Reporter())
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
