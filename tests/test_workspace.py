"""A user's files and folders: flowcam writes only into folders it owns, replaces only what it wrote,
works with odd output folders, and leaves a killed run to be found and cleaned."""

from __future__ import annotations

import errno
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

from conftest import QUICK, QUICK_FLAGS, files_of, flowcam, poses, same_cameras, sliding_frames, start_flowcam, wait_for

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


def test_a_full_disk_keeps_the_finished_stages_and_resume_finishes_the_run(small_clip, small_result, tmp_path,
                                                                          monkeypatch):
    """A disk that fills during the depth stage: a user's error naming the folder, the stage, the
    room it needs and --resume; the stages before it stay, the half-written one goes; once there
    is room, --resume reuses them and gives the result a whole run gives."""
    from flowcam_cli import depth

    real = depth.run_depth

    def fills_the_disk(*args, **kwargs):
        (tmp_path / "out" / ".flowcam-partial" / "work" / "depth" / "half.npy").write_bytes(b"x" * 100)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(depth, "run_depth", fills_the_disk)
    out = tmp_path / "out"
    with pytest.raises(ExportError) as error:
        poses(small_clip, out, **QUICK)
    message = str(error.value)
    assert "ran out of space during the depth stage" in message and str(out) in message
    assert "--resume" in message and "free about" in message and "reconstruction" in message
    work = out / ".flowcam-partial" / "work"
    assert (work / "flow" / "stage.json").exists() and (work / "reconstruction" / "stage.json").exists()
    assert not (work / "depth").exists()  # the stage being written leaves nothing that could pass for done
    assert not (out / ".flowcam.json").exists()
    monkeypatch.setattr(depth, "run_depth", real)
    summary = poses(small_clip, out, **QUICK, resume=True)
    assert {"keyframes", "flow", "inference", "tracks", "reconstruction"} <= set(summary["resumed_stages"])
    assert "depth" not in summary["resumed_stages"]
    assert same_cameras(small_result, out)
    assert sorted(p.name for p in (out / "depth").iterdir()) == sorted(p.name for p in (small_result / "depth").iterdir())


def test_a_result_asked_again_with_other_export_options_reuses_its_depth_and_a_failed_export_leaves_it_whole(
        small_clip, small_result, tmp_path, monkeypatch):
    """The depth maps are the depth stage's own (work/depth/maps), hard-linked into depth/: a run
    that changes only the export reuses them, and its export replaces the files it writes rather
    than writing through the links, so a run that fails leaves the result in DIR byte for byte."""
    from flowcam_cli import export

    out = tmp_path / "out"
    shutil.copytree(small_result, out, symlinks=True)
    summary = poses(small_clip, out, **QUICK, image_size="working", resume=True)  # maps and images: one size
    assert {"reconstruction", "depth"} <= set(summary["resumed_stages"])
    maps = out / "work" / "depth" / "maps"
    stem = next(maps.glob("*.npy")).stem
    for name in (f"{stem}.npy", f"{stem}.confidence.png"):
        assert os.path.samefile(maps / name, out / "depth" / name), name  # one file, not two
    before = files_of(out)
    real = export.depth_pngs_at

    def fails_after_writing(folder, names, size):
        real(folder, names, size)  # at the original size: every confidence PNG written again
        raise RuntimeError("the export failed")

    monkeypatch.setattr(export, "depth_pngs_at", fails_after_writing)
    with pytest.raises(RuntimeError, match="the export failed"):
        poses(small_clip, out, **QUICK, resume=True)
    assert files_of(out) == before  # the result in DIR as it was, the maps it shares with the failed run included
    monkeypatch.setattr(export, "depth_pngs_at", real)
    summary = poses(small_clip, out, **QUICK, resume=True)
    assert "depth" in summary["resumed_stages"]
    written, working = tuple(summary["written_image_size"])[::-1], tuple(summary["working_size"])[::-1]
    assert written != working
    for name in (f"{stem}.png", f"{stem}.confidence.png"):
        assert cv2.imread(str(out / "depth" / name), cv2.IMREAD_UNCHANGED).shape == written, name
    assert cv2.imread(str(maps / f"{stem}.confidence.png"), cv2.IMREAD_UNCHANGED).shape == working


def test_a_full_disk_while_writing_the_images_is_said_as_such_by_the_cli(small_clip, tmp_path, monkeypatch):
    from flowcam_cli import export

    def fills_the_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(export, "write_images", fills_the_disk)
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["poses", str(small_clip), "--out", str(out), *QUICK_FLAGS, "--quiet"])
    assert result.exit_code == 1
    assert "internal error" not in result.output
    assert "ran out of space during the export stage" in result.output and "--resume" in result.output
    assert (out / ".flowcam-partial" / "work" / "depth" / "stage.json").exists()  # every stage is kept


def test_only_write_errors_on_a_full_disk_count_as_one(tmp_path, monkeypatch):
    from collections import namedtuple

    from flowcam_cli import workspace
    from flowcam_cli.workspace import out_of_space

    assert out_of_space(OSError(errno.ENOSPC, "No space left on device"))
    assert out_of_space(OSError(errno.EDQUOT, "Disk quota exceeded"))
    assert not out_of_space(OSError(errno.EACCES, "Permission denied"), tmp_path)
    assert not out_of_space(RuntimeError("cannot open file"), tmp_path)  # the disk has room
    monkeypatch.setattr(workspace.shutil, "disk_usage", lambda path: namedtuple("usage", "total used free")(1, 1, 0))
    assert out_of_space(RuntimeError("cannot write points3D.bin"), tmp_path)  # a C++ writer on a full disk
    assert not out_of_space(InputError("a bad frame"), tmp_path)  # the tool's own errors pass as they are
    assert not out_of_space(KeyboardInterrupt())


def test_a_resumed_run_counts_what_it_has_and_keeps_it_when_the_room_is_short(tmp_path, monkeypatch):
    from collections import namedtuple

    from flowcam_cli import workspace

    out = tmp_path / "out"
    partial = out / workspace.PARTIAL
    (partial / "work" / "flow").mkdir(parents=True)
    (partial / "run.json").write_text(json.dumps({"settings_hash": "s"}))
    (partial / "work" / "flow" / "flow.npy").write_bytes(b"x" * 10_000)
    usage = namedtuple("usage", "total used free")
    folder = workspace.OutputFolder(out, "scene", settings="s", resume=True).open()
    monkeypatch.setattr(workspace.shutil, "disk_usage", lambda path: usage(10**9, 0, 5_000))
    with folder:
        folder.check_free_space(14_000)  # 10 000 of them are there already
    monkeypatch.undo()
    folder = workspace.OutputFolder(out, "scene", settings="s", resume=True).open()
    monkeypatch.setattr(workspace.shutil, "disk_usage", lambda path: usage(10**9, 0, 5_000))
    with pytest.raises(ExportError, match="kept for --resume"), folder:
        folder.check_free_space(20_000)
    assert (partial / "work" / "flow" / "flow.npy").exists()


def test_a_flag_added_later_keeps_the_stage_keys_of_earlier_results_at_its_default():
    """A stage's key from before a flag existed (a result of an earlier release) is its key now
    while the flag is at its default; set, the key changes. The result's settings list it."""
    from dataclasses import dataclass

    from flowcam_cli.workspace import added_option, flag_values, stage_key

    @dataclass(frozen=True)
    class Before:
        resolution: int | None = None

    @dataclass(frozen=True)
    class After:
        resolution: int | None = None
        keep_bars: bool = added_option(False)

    assert stage_key("keyframes", 1, After(), "video") == stage_key("keyframes", 1, Before(), "video")
    assert stage_key("keyframes", 1, After(keep_bars=True), "video") != stage_key("keyframes", 1, Before(), "video")
    assert stage_key("keyframes", 1, After(resolution=96), "video") == stage_key("keyframes", 1, Before(96), "video")
    assert flag_values(After()) == {"resolution": None, "keep_bars": False}


def _stage_run(folder, name: str, key: str, computed: list, *, outside: bool = False):
    """One stage of a toy run: its result, a file in work/NAME, computed (and named in `computed`)
    unless a run under the same key finished it."""
    from flowcam_cli.workspace import Stages

    def compute(path):
        computed.append(name)
        (path / "result.txt").write_text(f"{name} {key}")
        return f"{name} {key}"

    stages = folder if isinstance(folder, Stages) else Stages(folder)
    return stages.run(name, key, compute, lambda path: (path / "result.txt").read_text(), outside=outside)


def test_resume_on_a_complete_result_reuses_the_stages_whose_key_is_unchanged(tmp_path):
    """A complete result asked again with other settings and --resume: each stage whose key is
    the same is loaded (hard links: no copy), the others are computed, a stage whose result lies
    partly outside its work folder is computed again, and stages this run does not run are not
    in the new result."""
    from flowcam_cli import workspace

    out = tmp_path / "out"
    computed: list[str] = []
    with workspace.OutputFolder(out, "scene", settings="a").open() as folder:
        stages = workspace.Stages(folder)
        for name, key in (("one", "k1"), ("two", "k2"), ("old", "k0")):
            _stage_run(stages, name, key, computed)
        _stage_run(stages, "maps", "k3", computed, outside=True)
        folder.commit()
    assert computed == ["one", "two", "old", "maps"]
    with pytest.raises(ExportError, match="already holds") as refused:  # neither flag: refused, both named
        workspace.OutputFolder(out, "scene", settings="b").open()
    assert "--resume" in refused.value.hint and "--overwrite" in refused.value.hint
    first = (out / "work" / "one" / "result.txt").stat()
    computed.clear()
    folder = workspace.OutputFolder(out, "scene", settings="b", resume=True).open()
    assert any("complete result" in n and "one" in n for n in folder.notices)
    with folder:
        stages = workspace.Stages(folder)
        assert _stage_run(stages, "one", "k1", computed) == "one k1"
        assert (folder.work / "one" / "result.txt").stat().st_ino == first.st_ino  # linked, not copied
        assert _stage_run(stages, "two", "k2 changed", computed) == "two k2 changed"
        _stage_run(stages, "maps", "k3", computed, outside=True)
        assert (out / "work" / "two" / "result.txt").read_text() == "two k2"  # the result as it was, meanwhile
        stages.prune()
        folder.commit()
    assert computed == ["two", "maps"] and stages.resumed == ["one"]
    assert sorted(p.name for p in (out / "work").iterdir()) == ["maps", "one", "two"]  # "old" was not run
    assert (out / "work" / "two" / "result.txt").read_text() == "two k2 changed"


def test_a_failed_run_that_reused_a_complete_results_stages_leaves_it_whole(tmp_path):
    from flowcam_cli import workspace

    out = tmp_path / "out"
    with workspace.OutputFolder(out, "scene", settings="a").open() as folder:
        _stage_run(folder, "one", "k1", [])
        folder.commit()
    before = files_of(out)
    with pytest.raises(RuntimeError), workspace.OutputFolder(out, "scene", settings="b", resume=True).open() as folder:
        stages = workspace.Stages(folder)
        _stage_run(stages, "one", "k1", [])
        raise RuntimeError("a later stage failed")
    assert files_of(out) == before and (out / "work" / "one" / "result.txt").read_text() == "one k1"
    assert workspace.is_complete(out, "scene", "a")


def test_stages_of_another_flowcam_version_or_an_unfinished_swap_are_not_reused(tmp_path, monkeypatch):
    """A stage's code may change between versions under the same key, and a result whose swap was
    interrupted may be half old, half new: neither is reused with other settings."""
    from flowcam_cli import workspace

    out = tmp_path / "out"
    with workspace.OutputFolder(out, "scene", settings="a").open() as folder:
        _stage_run(folder, "one", "k1", [])
        folder.commit()
    monkeypatch.setattr(workspace, "_version", lambda: "another")
    computed: list[str] = []
    with workspace.OutputFolder(out, "scene", settings="b", resume=True).open() as folder:
        assert any("nothing to resume" in n for n in folder.notices)
        _stage_run(folder, "one", "k1", computed)
        folder.commit()
    assert computed == ["one"]
    marker = json.loads((out / workspace.MARKER).read_text())
    (out / workspace.MARKER).write_text(json.dumps({**marker, "status": "writing"}))
    computed.clear()
    with workspace.OutputFolder(out, "scene", settings="c", resume=True, overwrite=True).open() as folder:
        _stage_run(folder, "one", "k1", computed)
    assert computed == ["one"]


def test_an_interrupted_run_with_other_settings_keeps_only_its_reusable_stages(tmp_path):
    """--resume on a killed run made with other settings: its stages wholly in their work folders
    stay (reused where the key matches), the rest of it (a stage that wrote into the export,
    the export being built) goes; without --resume it all goes, as before."""
    from flowcam_cli import workspace

    out = tmp_path / "out"
    folder = workspace.OutputFolder(out, "scene", settings="a").open()
    stages = workspace.Stages(folder)
    _stage_run(stages, "one", "k1", [])
    _stage_run(stages, "maps", "k2", [], outside=True)
    (folder.partial / "depth").mkdir()
    (folder.partial / "depth" / "frame_000000.npy").write_bytes(b"half an export")
    folder._lock.release()  # the run is killed here: its partial result stays
    computed: list[str] = []
    folder = workspace.OutputFolder(out, "scene", settings="b", resume=True).open()
    assert any("other settings" in n and "one" in n for n in folder.notices)
    assert not (folder.partial / "depth").exists() and not (folder.work / "maps").exists()
    with folder:
        stages = workspace.Stages(folder)
        _stage_run(stages, "one", "k1", computed)
        _stage_run(stages, "maps", "k2", computed, outside=True)
        folder.commit()
    assert computed == ["maps"] and stages.resumed == ["one"]


def test_where_hard_links_are_not_possible_a_complete_results_stages_are_computed_again(tmp_path, monkeypatch):
    """Reuse never copies (the flow of a long video could fill the disk): without hard links the
    stages are computed again, and the result in DIR is as it was until the new one replaces it."""
    from flowcam_cli import workspace

    out = tmp_path / "out"
    with workspace.OutputFolder(out, "scene", settings="a").open() as folder:
        _stage_run(folder, "one", "k1", [])
        folder.commit()

    def no_links(self, target):
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(Path, "hardlink_to", no_links)
    computed: list[str] = []
    with workspace.OutputFolder(out, "scene", settings="b", resume=True).open() as folder:
        assert any("nothing to resume" in n for n in folder.notices)
        assert not (folder.work / "one").exists()
        _stage_run(folder, "one", "k1", computed)
        folder.commit()
    assert computed == ["one"] and (out / "work" / "one" / "result.txt").read_text() == "one k1"


def test_where_hard_links_are_not_possible_the_depth_maps_are_copied_into_the_export(small_clip, small_result,
                                                                                       tmp_path, monkeypatch):
    """On a file system without hard links (FAT, some network shares) the export copies the
    stages' depth maps into depth/: every map there, each file its own."""
    def no_links(self, target):
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(Path, "hardlink_to", no_links)
    out = tmp_path / "out"
    poses(small_clip, out, **QUICK)
    assert sorted(p.name for p in (out / "depth").iterdir()) == sorted(p.name for p in (small_result / "depth").iterdir())
    for depth in (out / "work" / "depth" / "maps").glob("*.npy"):
        copy = out / "depth" / depth.name
        assert not os.path.samefile(depth, copy) and copy.read_bytes() == depth.read_bytes()


def test_a_run_killed_during_its_export_resumes_to_the_whole_result(small_clip, small_result, tmp_path):
    """A run killed part way through its export (every stage finished, some of the export's files
    in the partial result, nerfstudio's colmap/sparse/0 link among them): --resume writes the
    export whole again over what the killed one left, and gives the result a whole run gives."""
    out = tmp_path / "out"
    partial = out / ".flowcam-partial"
    shutil.copytree(small_result / "work", partial / "work", symlinks=True)  # what the killed run had finished
    settings = json.loads((small_result / ".flowcam.json").read_text())["settings_hash"]
    (partial / "run.json").write_text(json.dumps({"settings_hash": settings}))
    shutil.copytree(small_result / "colmap", partial / "colmap", symlinks=True)  # the killed export's part
    (partial / "images").mkdir()
    first = sorted((small_result / "images").iterdir())[0]
    (partial / "images" / first.name).write_bytes(first.read_bytes()[:100])  # an image half-written
    summary = poses(small_clip, out, **QUICK, resume=True)
    assert {"reconstruction", "depth"} <= set(summary["resumed_stages"])
    assert same_cameras(small_result, out)
    for name in ("images", "depth"):
        assert sorted(p.name for p in (out / name).iterdir()) == sorted(p.name for p in (small_result / name).iterdir())
    assert (out / "images" / first.name).read_bytes() == first.read_bytes()
    assert (out / "colmap" / "sparse" / "0" / "cameras.bin").is_file()

