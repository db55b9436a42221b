"""The process's heap (glibc's malloc): one arena for all threads, and what the stages freed
handed back between them. Elsewhere than glibc (macOS, musl) these do nothing but collect.
"""

from __future__ import annotations

import functools


@functools.lru_cache(maxsize=1)
def _glibc():
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None
    except OSError:  # not glibc (macOS, musl): nothing to tune
        return None


def single_heap() -> None:
    """One malloc arena for all threads. With one per thread (glibc's default), the network's
    worker threads now and then left 200-350 MB of freed blocks in their own heaps, peaks that
    `--max-memory` cannot plan for (benchmarks/README.md, "Memory")."""
    libc = _glibc()
    if libc is not None:
        libc.mallopt(-8, 1)  # M_ARENA_MAX


def release_memory() -> None:
    """Hand back what a stage (or a network window) freed: a collection, then glibc's trim of
    the freed blocks it keeps for reuse (measured: 40-250 MB back after a network window).
    Called between stages, so that each peak starts from what is in use."""
    import gc

    gc.collect()
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)
