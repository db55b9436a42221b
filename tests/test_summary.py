"""summary.json through its one class: a result's summary reads back as written, with typed
figures; a summary of another layout is refused with a reason."""

from __future__ import annotations

import json

import pytest

from flowcam_cli.errors import InputError
from flowcam_cli.reconstruction import ReconstructionStats
from flowcam_cli.summary import SCHEMA_VERSION, Summary, read_result


def test_a_summary_reads_back_as_written_with_typed_figures(small_result):
    written = json.loads((small_result / "summary.json").read_text())
    summary = Summary.read(small_result)
    assert json.loads(json.dumps(summary.to_dict(), default=float)) == written
    assert written["schema_version"] == SCHEMA_VERSION
    assert summary.refinement.points3D == written["refinement"]["points3D"] > 0
    assert summary.refinement.observations_per_frame == written["refinement"]["observations_per_frame"]
    assert summary.refinement.adjusted == (written["refinement"]["mode"] == "ba")
    assert summary.verdict.overall == summary.overall == written["verdict"]["overall"]
    assert summary.depth_verdict.overall == written["depth_verdict"]["overall"]
    assert summary.indices == written["keyframes"]["indices"] and summary.scene_scale == written["scale"]["scene_scale"]
    assert read_result(small_result).to_dict() == summary.to_dict()


def test_the_focal_figures_stand_only_where_the_focal_length_was_refined(small_result):
    """The small result's focal length was given: no focal uncertainty or source in its figures,
    and a refined one keeps both through a round trip."""
    record = json.loads((small_result / "summary.json").read_text())["refinement"]
    stats = ReconstructionStats.from_dict(record)
    assert not stats.focal_refined and "focal_uncertainty" not in record and stats.focal_std_pct is None
    assert stats.to_dict() == record
    refined = {**record, "focal_uncertainty": {"focal_std_pct": 0.8}, "focal_source": "all tracks"}
    again = ReconstructionStats.from_dict(refined)
    assert again.focal_refined and again.focal_std_pct == 0.8 and again.to_dict() == refined


def test_a_summary_of_another_layout_is_refused_with_the_reason(small_result, tmp_path):
    record = json.loads((small_result / "summary.json").read_text())
    with pytest.raises(InputError, match="newer than this flowcam"):
        Summary.from_dict({**record, "schema_version": SCHEMA_VERSION + 1})
    with pytest.raises(InputError, match="does not know: colour"):
        Summary.from_dict({**record, "colour": "red"})
    with pytest.raises(InputError, match="lacks images"):
        Summary.from_dict({k: v for k, v in record.items() if k != "images"})
    older = {k: v for k, v in record.items() if k != "schema_version"}  # before the layout had a version
    assert Summary.from_dict(older).schema_version == 1
    first = {k: v for k, v in older.items() if k != "depth_verdict"}  # schema 1: one verdict, the poses'
    assert Summary.from_dict(first).depth_verdict is None
    (tmp_path / "summary.json").write_text("{not json")
    with pytest.raises(InputError, match="unreadable"):
        Summary.read(tmp_path)
