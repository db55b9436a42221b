"""Threads: --threads bounds numpy's BLAS as well as OpenCV, torch and Ceres; the default never raises
a count the user set."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from flowcam_cli.commands import batch

_BLAS_THREADS = """
import json, sys
import numpy  # noqa: F401  (BLAS sizes its pool here, before any option is read)
from threadpoolctl import threadpool_info
from flowcam_cli.runtime import configure_threads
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


_FROZEN = """
import gc, json
from flowcam_cli.runtime import load_model
before = gc.get_freeze_count()
load_model(None, "cpu")
print(json.dumps([before, gc.get_freeze_count()]))
"""


def test_loading_the_model_exempts_the_libraries_from_later_collections():
    """After the first model load the libraries' objects (torch's among them) are frozen, so
    the collections between stages scan only what the run made (`runtime.settle_long_lived`)."""
    result = subprocess.run([sys.executable, "-c", _FROZEN], capture_output=True, text=True, check=True)
    before, after = json.loads(result.stdout)
    assert before == 0 and after > 100_000, (before, after)


def test_in_order_keeps_the_order_bounds_the_items_in_flight_and_raises_what_failed():
    import threading
    import time

    from flowcam_cli.runtime import in_order

    read, lock = [0], threading.Lock()

    def items():
        for n in range(40):
            with lock:
                read[0] += 1
            yield n

    most_ahead = []

    def slow_square(n):
        time.sleep(0.002 * (n % 3))  # later items may finish first
        return n * n

    for position, result in enumerate(in_order(slow_square, items(), workers=3)):
        assert result == position * position
        most_ahead.append(read[0] - position)
    assert max(most_ahead) <= 2 * 3 + 1  # never more than a few items read ahead of the one yielded
    assert list(in_order(slow_square, range(5), workers=1)) == [0, 1, 4, 9, 16]

    def fails_on_seven(n):
        if n == 7:
            raise OSError(28, "No space left on device")
        return n

    with pytest.raises(OSError, match="No space"):
        list(in_order(fails_on_seven, range(20), workers=2))
