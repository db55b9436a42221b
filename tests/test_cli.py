"""The command line as a user meets it: signals stop cleanly, bad options and missing files are one red
line before the heavy work, help renders, eval counts what it scored."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from flowcam_cli.cli import app, poses_report
from flowcam_cli.summary import Summary

from conftest import QUICK_FLAGS, flowcam, start_flowcam, wait_for

runner = CliRunner()


def test_sigterm_stops_cleanly_without_a_native_dump(small_clip, tmp_path):
    out = tmp_path / "out"
    process = start_flowcam("poses", small_clip, "--out", out, *QUICK_FLAGS, "--quiet")
    wait_for(out / ".flowcam-partial" / "work" / "flow" / "stage.json", process)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 143, stderr
    assert "interrupted (SIGTERM)" in stderr
    assert "Aborted" not in stderr and "stack trace" not in stderr and "Traceback" not in stderr
    assert not out.exists()  # the run made it, the run removed it


@pytest.mark.parametrize("option", [("--focal", "nan"), ("--focal", "inf"), ("--fov", "-inf"),
                                    ("--intrinsics", "nan,500,320,240"), ("--intrinsics", "500,500,9999,240"),
                                    ("--flow-confidence", "0.95"), ("--flow-confidence", "nan"), ("--track-span", "1")])
def test_numbers_that_are_not_finite_are_option_errors(small_clip, tmp_path, option):
    result = runner.invoke(app, ["poses", str(small_clip), "--out", str(tmp_path / "out"), *option, "--quiet"])
    assert result.exit_code == 2, result.output
    assert "internal error" not in result.output and not (tmp_path / "out").exists()


def test_a_missing_file_is_reported_before_torch_loads(tmp_path):
    code = ("import sys\nfrom flowcam_cli.cli import main\ntry:\n    main(['poses', sys.argv[1], '--out', sys.argv[2]])\n"
            "except SystemExit as e:\n    print(e.code, 'torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code, str(tmp_path / "nope.mp4"), str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=60)
    assert result.stdout.split() == ["1", "False"], result.stdout + result.stderr
    assert "input not found" in result.stderr


def test_help_renders_at_80_columns_with_its_defaults():
    env = {**os.environ, "COLUMNS": "80", "TERM": "dumb"}
    top = flowcam("--help", env=env)
    assert top.returncode == 0 and max(len(line) for line in top.stdout.splitlines()) <= 80
    result = flowcam("finetune", "--help", env=env)
    text = result.stdout
    assert "Default: 200 when --time is not given" in " ".join(text.split())
    assert "<bool>" not in text and "[default: 5e-05]" in text
    assert max(len(line) for line in text.splitlines()) <= 80


def test_option_errors_are_one_line():
    result = flowcam("poses", "x.mp4", "--out", "o", "--window", "abc")
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith("error: flowcam poses:") and "--window" in lines[0]


def test_eval_counts_the_estimated_frames(small_result, small_clip):
    result = runner.invoke(app, ["eval", str(small_result), "--gt", str(small_clip.parent), "--no-plot"])
    summary = json.loads((small_result / "summary.json").read_text())
    kf = summary["frames_total"]
    assert result.exit_code == 0, result.output
    assert f"{kf} of {kf} estimated frames have a pose and ground truth (the ground truth has 24 frames)" in result.output


def test_help_does_not_import_torch():
    # `flowcam --help` stays quick: torch (over a second to import) loads only when a command runs
    code = "import sys, flowcam_cli.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_report_names_the_written_depth_files_sizes(small_result):
    # the PNGs a consumer loads beside the images are at the image size, the .npy at the maps' own
    summary = Summary.from_dict(json.loads((small_result / "summary.json").read_text()))
    stem = summary.images[0].rsplit(".", 1)[0]
    png = cv2.imread(str(small_result / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED).shape
    npy = np.load(small_result / "depth" / f"{stem}.npy").shape
    assert png != npy  # (the small clip's maps are smaller than its images)
    line = next(line for line in poses_report(small_result, summary).splitlines() if line.strip().startswith("images"))
    assert f"depth maps {png[1]}x{png[0]} (.png), {npy[1]}x{npy[0]} (.npy)" in line, line
