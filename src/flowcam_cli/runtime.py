"""What one process shares across runs: its CPU threads and the model it has loaded.

`configure_threads` sets the threads of every pool a run uses (OpenCV, numpy's BLAS, torch,
Ceres) once per process: the CLI calls it per command, a batch worker once. `load_model` keeps
the last checkpoint loaded, so that a batch worker loads its model once for many videos.
Nothing here imports torch, OpenCV or pycolmap until a function needs them.
"""

from __future__ import annotations

import os

from .memory import single_heap
from .workspace import file_identity, settings_hash

_THREADS: dict = {"count": None}  # set by configure_threads
_MODELS: dict = {}  # the checkpoint this process loaded last: {(identity, device): Checkpoint}


def available_cores() -> int:
    """CPU cores this process may use (its affinity mask, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def threads() -> int:
    """The threads a stage may use: `configure_threads`'s count, else the available cores."""
    return _THREADS["count"] or available_cores()


def in_order(function, items, workers: int | None = None, thread_name: str = "worker"):
    """`function` of each of `items` (an iterable, read in this thread) in `workers` threads
    (default `threads()`), the results yielded in the items' order, a few at a time in flight
    (the memory stays bounded). For work that releases the interpreter's lock: image codecs,
    file writes, numpy."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    workers = max(1, workers or threads())
    if workers == 1:
        yield from map(function, items)
        return
    pending: deque = deque()
    with ThreadPoolExecutor(workers, thread_name_prefix=thread_name) as pool:
        try:
            for item in items:
                pending.append(pool.submit(function, item))
                if len(pending) > 2 * workers:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()


def configured_threads() -> int | None:
    """The count `configure_threads` set in this process (None: not called)."""
    return _THREADS["count"]


def configure_threads(count: int | None) -> int:
    """CPU threads for OpenCV, numpy's BLAS and the OpenMP pools loaded so far, torch (when it
    loads) and Ceres; returns the count. Also keeps the threads' allocations in one heap (see
    `memory.single_heap`)."""
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    single_heap()
    chosen = count or available_cores()
    cv2.setNumThreads(chosen)
    # BLAS sized its pool when numpy loaded: --threads sets it, the default only caps it (a
    # smaller OPENBLAS_NUM_THREADS or OMP_NUM_THREADS of the user's stands); process-wide
    limits = {pool["prefix"]: chosen for pool in threadpool_info() if count or pool["num_threads"] > chosen}
    if limits:
        threadpool_limits(limits=limits)
    _THREADS["count"] = chosen  # what Ceres (`colmap`) and torch (`load_model`) are given
    return chosen


def settle_long_lived() -> None:
    """Exempt what lives as long as the process — the libraries imported by now (torch's
    hundreds of thousands of objects among them) and the cached model — from later garbage
    collections (`gc.freeze` after one last collection), so that each collection between stages
    (`memory.release_memory`) scans only what the run made since. Those objects are still
    freed by reference counting; only a reference cycle among them would outlive its use."""
    import gc

    gc.collect()
    gc.freeze()


def model_identity(path) -> dict | None:
    """What identifies a checkpoint file (None: the shipped one) for stage keys and the cache."""
    from . import DEFAULT_CHECKPOINT

    return file_identity(path or DEFAULT_CHECKPOINT)


def load_model(path, device_name: str):
    """The checkpoint at `path` (None: the shipped one) on the device, loaded once per process (a
    fresh copy of the weights each time: fine-tuning changes them). Returns (checkpoint, device)."""
    import copy

    import torch

    from .model import load_checkpoint, resolve_device

    if _THREADS["count"]:
        torch.set_num_threads(_THREADS["count"])
    device = resolve_device(device_name)
    key = (settings_hash(model_identity(path)), str(device))
    if key not in _MODELS:
        _MODELS.clear()  # one at a time: a batch uses one model
        _MODELS[key] = load_checkpoint(path, device=device)
        settle_long_lived()
    return copy.deepcopy(_MODELS[key]), device


def model_path(value) -> str | None:
    """A checkpoint path as a summary records it; None (or the string 'None') = the shipped model."""
    return None if value in (None, "None", "") else str(value)
