"""Where progress and warnings go (the tqdm home). Every command takes a `Reporter`:

- `Reporter` ignores them (library use, tests);
- `TerminalReporter` writes them to stderr: tqdm bars with an ETA on a terminal; elsewhere (a
  log file, docker logs, Slurm) a line per stage when it ends, and every PLAIN_EVERY_S seconds
  for long ones with the time left;
- `LogReporter` appends them to a file (one per video of a batch).

A reporter has `stage(name, total)`, a context manager that yields `advance(n=1)`, and
`warn(message)`. Nothing here imports torch.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path


class Reporter:
    """Receives progress and warnings. This base class ignores them."""

    @contextlib.contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Callable[[int], None]]:
        yield lambda n=1: None

    def warn(self, message: str) -> None:
        pass


class TerminalReporter(Reporter):
    """Progress and warnings on stderr (see the module docstring); `quiet`: none."""

    PLAIN_EVERY_S = 15.0

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.interactive = bool(getattr(self.stream, "isatty", lambda: False)())
        self.warnings: list[str] = []

    @contextlib.contextmanager
    def stage(self, name, total=None):
        if self.quiet:
            yield lambda n=1: None
            return
        if self.interactive:
            from tqdm import tqdm

            with tqdm(total=total, desc=f"{name:>17}", unit="it", file=self.stream, leave=False,
                      dynamic_ncols=True) as bar:
                yield bar.update
            return
        state = {"count": 0, "printed": time.monotonic()}
        started = time.monotonic()

        def line(prefix: str) -> str:
            elapsed = time.monotonic() - started
            if total:
                done = f"{state['count']}/{total}"
            elif state["count"]:
                done = f"{state['count']}"
            else:  # a stage that counts nothing
                done = "done" if prefix == "done" else "running"
            left = ""
            if total and 0 < state["count"] < total and prefix != "done":
                left = f", about {elapsed / state['count'] * (total - state['count']):.0f} s left"
            return f"{name}: {done} ({elapsed:.1f} s{left})"

        def advance(n=1):
            state["count"] += n
            now = time.monotonic()
            if now - state["printed"] >= self.PLAIN_EVERY_S:
                state["printed"] = now
                print(line("progress"), file=self.stream, flush=True)

        yield advance
        print(line("done"), file=self.stream, flush=True)

    def warn(self, message):
        self.warnings.append(message)
        if not self.quiet:
            colour = "\033[33m" if self.interactive else ""
            print(f"{colour}warning: {message}{chr(27) + '[0m' if colour else ''}", file=self.stream, flush=True)


class LogReporter(Reporter):
    """Stages and warnings appended to a log file, each line with the time of day."""

    def __init__(self, path: Path):
        self.path = path
        self.file = open(path, "a", buffering=1)

    def line(self, text: str) -> None:
        self.file.write(f"{time.strftime('%H:%M:%S')} {text}\n")

    @contextlib.contextmanager
    def stage(self, name, total=None):
        tick = time.perf_counter()
        self.line(f"{name} ...")
        yield lambda n=1: None
        self.line(f"{name} done in {time.perf_counter() - tick:.1f} s")

    def warn(self, message: str) -> None:
        self.line(f"warning: {message}")

    def close(self) -> None:
        self.file.close()
