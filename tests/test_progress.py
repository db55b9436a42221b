"""Progress on stderr: bars on a terminal, lines with totals and the time left elsewhere."""

from __future__ import annotations

import io
import json

from flowcam_cli.progress import TerminalReporter

from conftest import flowcam


def test_long_stages_show_progress_with_totals(small_clip, tmp_path):
    result = flowcam("poses", small_clip, "--out", tmp_path / "out", "--resolution", "64")  # stderr: a pipe, not a tty
    assert result.returncode == 0, result.stderr
    lines = {line.split(":")[0]: line for line in result.stderr.splitlines() if ":" in line}
    assert lines["intrinsics"].startswith("intrinsics: 18/18 (")  # each focal candidate counts
    done, budget = (int(v) for v in lines["bundle adjustment"].split()[2].split("/"))
    assert 0 < done <= budget  # iterations, not a bare "0it"
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert lines["depth"].startswith(f"depth: {summary['frames_total']}/{summary['frames_total']} (")
    assert lines["export"].startswith("export: ") and "\r" not in result.stderr


def test_a_stage_that_counts_nothing_says_done_not_zero():
    stream = io.StringIO()
    reporter = TerminalReporter(stream=stream)
    with reporter.stage("global mapper", total=None):
        pass
    with reporter.stage("keyframes", total=None) as advance:
        advance(7)
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("global mapper: done (") and lines[1].startswith("keyframes: 7 ("), lines
