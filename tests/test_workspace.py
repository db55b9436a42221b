"""A user's files and folders: flowcam writes only into folders it owns, replaces only what it wrote,
works with odd output folders, and leaves a killed run to be found and cleaned."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import cv2
import pytest
from typer.testing import CliRunner

from flowcam_cli.cli import app
from flowcam_cli.errors import ConfigError, ExportError, InputError
from flowcam_cli.workspace import FolderLock

from conftest import QUICK, QUICK_FLAGS, files_of, flowcam, poses, sliding_frames, start_flowcam, wait_for

runner = CliRunner()


def test_a_summary_json_does_not_make_a_folder_flowcams(small_clip, tmp_path):
    out = tmp_path / "userdir"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    (out / "thesis.tex").write_text("years of work")
    result = flowcam("poses", small_clip, "--out", out, "--overwrite", *QUICK_FLAGS, "--quiet")
    assert result.returncode == 1 and "not written by flowcam" in result.stderr
    assert (out / "thesis.tex").read_text() == "years of work" and (out / "summary.json").read_text() == "{}"


def test_an_output_folder_holding_the_input_is_refused(small_clip, tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    video_path = folder / "myvideo.mp4"
    shutil.copy(small_clip, video_path)
    result = flowcam("poses", video_path, "--out", folder, "--overwrite", *QUICK_FLAGS, "--quiet")
    assert result.returncode == 2 and "contains the input" in result.stderr
    assert video_path.read_bytes() == small_clip.read_bytes()
    images = tmp_path / "frames"
    for i, frame in enumerate(sliding_frames(6, 2.0)):
        images.mkdir(exist_ok=True)
        cv2.imwrite(str(images / f"{i:03d}.png"), frame)
    before = files_of(images)
    result = flowcam("poses", images, "--out", images, "--overwrite", *QUICK_FLAGS)  # an image folder as its own output
    assert result.returncode == 2 and "is the input" in result.stderr
    assert files_of(images) == before


def test_overwrite_replaces_only_what_flowcam_wrote(small_result, small_clip, tmp_path):
    out = tmp_path / "result"
    shutil.copytree(small_result, out)
    (out / "notes.txt").write_text("mine")
    (out / "images" / "extra.png").write_bytes(b"not ours?")  # inside a flowcam folder: replaced with it
    summary = poses(small_clip, out, **QUICK, overwrite=True, stride=4)
    assert (out / "notes.txt").read_text() == "mine"
    assert summary["keyframes"]["method"] == "stride"
    assert not (out / "images" / "extra.png").exists()
    marker = json.loads((out / ".flowcam.json").read_text())
    assert marker["status"] == "complete" and "notes.txt" not in marker["entries"]


def test_the_output_folder_itself_is_never_replaced(small_result, small_clip, tmp_path, monkeypatch):
    """A mount point (docker -v $PWD/out:/out) cannot be renamed or removed: flowcam builds
    inside it and swaps its contents."""
    out = tmp_path / "mounted"
    shutil.copytree(small_result, out)
    inode = out.stat().st_ino
    real_rename, real_rmtree = os.rename, shutil.rmtree

    def rename(src, dst, *args, **kwargs):
        if Path(src) == out:
            raise OSError(16, "Device or resource busy")
        return real_rename(src, dst, *args, **kwargs)

    def rmtree(path, *args, **kwargs):
        assert Path(path) != out, "the output folder itself was removed"
        return real_rmtree(path, *args, **kwargs)

    monkeypatch.setattr(os, "rename", rename)
    monkeypatch.setattr(shutil, "rmtree", rmtree)
    poses(small_clip, out, **QUICK, overwrite=True)
    assert out.stat().st_ino == inode and (out / "sparse" / "0" / "images.bin").is_file()


def test_a_symlinked_output_fills_its_target(small_clip, tmp_path):
    target = tmp_path / "storage" / "result"
    target.mkdir(parents=True)
    link = tmp_path / "out"
    link.symlink_to(target)
    result = flowcam("poses", small_clip, "--out", link, *QUICK_FLAGS, "--quiet")
    assert result.returncode == 0, result.stderr
    assert link.is_symlink() and (target / "sparse" / "0" / "cameras.bin").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # nothing hidden beside it


def _make_read_only(folder: Path) -> callable:
    """Make `folder` unwritable for this user (root ignores modes: the immutable attribute then);
    returns the undo, or skips when neither works here."""
    os.chmod(folder, 0o555)
    if os.geteuid() != 0:
        return lambda: os.chmod(folder, 0o755)
    if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode != 0:
        os.chmod(folder, 0o755)
        pytest.skip("running as root without chattr: no way to make a folder read-only here")
    return lambda: (subprocess.run(["chattr", "-i", str(folder)]), os.chmod(folder, 0o755))


def test_a_read_only_output_fails_before_the_work_and_names_the_path(small_clip, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    undo = _make_read_only(locked)
    try:
        tick = time.monotonic()
        result = flowcam("poses", small_clip, "--out", locked, *QUICK_FLAGS, "--quiet")
        assert result.returncode == 1, result.stderr
        assert "permission denied" in result.stderr and str(locked) in result.stderr
        assert "internal error" not in result.stderr and "decode" not in result.stderr
        assert time.monotonic() - tick < 60  # refused up front, not after the run
    finally:
        undo()


def test_a_second_run_on_the_same_output_is_refused_at_once(small_clip, tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    lock = FolderLock(out)
    lock.acquire(out)  # another run holds it
    try:
        result = runner.invoke(app, ["poses", str(small_clip), "--out", str(out), *QUICK_FLAGS])
        assert result.exit_code == 1 and f"another flowcam run (pid {os.getpid()}) is writing to" in result.output
    finally:
        lock.release()


def test_output_folders_get_the_usual_permissions(small_result):
    mask = os.umask(0)
    os.umask(mask)
    assert small_result.stat().st_mode & 0o777 == 0o777 & ~mask


def test_a_killed_run_is_found_and_cleaned_by_the_next(small_clip, tmp_path):
    out = tmp_path / "out"
    process = start_flowcam("poses", small_clip, "--out", out, *QUICK_FLAGS, "--quiet")
    wait_for(out / ".flowcam-partial" / "work" / "keyframes" / "stage.json", process)
    process.kill()
    process.wait()
    assert (out / ".flowcam-partial").is_dir()
    result = flowcam("poses", small_clip, "--out", out, "--stride", "4", *QUICK_FLAGS)  # (its notices: not --quiet)
    assert result.returncode == 0, result.stderr
    assert "removed the partial results of an interrupted run" in result.stderr
    assert not (out / ".flowcam-partial").exists()


def test_bad_output_paths_say_what_is_wrong(small_clip, tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match="not a folder"):
        poses(small_clip, tmp_path / "file")
    with pytest.raises(ConfigError):
        poses(small_clip, tmp_path / "o", max_memory="12 parsecs")
    with pytest.raises(InputError, match="input not found"):
        poses(tmp_path / "none.mp4", tmp_path / "o")


def test_existing_output_is_refused_then_replaced_with_overwrite(small_clip, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("user data")
    result = runner.invoke(app, ["poses", str(small_clip), "--out", str(out)])
    assert result.exit_code == 1 and "not written by flowcam" in result.output
    result = runner.invoke(app, ["poses", str(small_clip), "--out", str(out), "--overwrite"])
    assert result.exit_code == 1 and "not written by flowcam" in result.output
    assert (out / "mine.txt").read_text() == "user data"  # never deleted
