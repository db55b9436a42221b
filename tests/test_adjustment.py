"""The adjustment's bounds: whole tracks kept or dropped to fit the memory budget, every keyframe
keeping its share; --max-memory sizes it."""

from __future__ import annotations

import numpy as np
import pytest

from flowcam_cli.errors import ConfigError
from flowcam_cli.reconstruction import ReconstructionOptions


def test_max_memory_bounds_the_adjustment():
    cap = ReconstructionOptions(max_memory="1.2G").max_observations()
    assert 0 < cap < ReconstructionOptions().max_observations()
    with pytest.raises(ConfigError, match="at least"):
        ReconstructionOptions(max_memory="300M").max_observations()
    from flowcam_cli import adjustment, tracks

    many = tracks.Tracks(np.repeat(np.arange(10_000), 5), np.tile(np.arange(5), 10_000),
                         np.zeros((50_000, 2)), 10_000)
    kept, share = adjustment.bounded(many, 20_000)
    assert len(kept.point) <= 20_000 and 0.3 < share < 0.5
    assert set(np.bincount(kept.point)) == {5}  # whole tracks are kept or dropped
    assert np.bincount(kept.frame).min() > 0.8 * np.bincount(kept.frame).max()  # every keyframe keeps its share
