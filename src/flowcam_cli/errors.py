"""The one family of errors the tool raises on purpose, and the signals that stop a run.

Every message says what went wrong, where, and how to fix it. The CLI turns a
`FlowcamError` into one red line and a non-zero exit code; anything else is a bug.
SIGTERM and SIGHUP raise `Interrupted` (a KeyboardInterrupt, as Ctrl-C does) once
`install_signal_handlers` has run: in the CLI's process and in every batch worker.
"""

from __future__ import annotations

import signal


class FlowcamError(Exception):
    """Base class. `exit_code` is what the CLI exits with."""

    exit_code = 1

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return f"{self.message} ({self.hint})" if self.hint else self.message


class InputError(FlowcamError):
    """The user's input (video, images, folder) cannot be used."""


class ConfigError(FlowcamError):
    """Options that contradict each other or are out of range."""

    exit_code = 2


class CheckpointError(FlowcamError):
    """A model checkpoint is missing, corrupt or does not match the network."""


class GeometryError(FlowcamError):
    """A geometric solve is degenerate (too few points, zero weight, collinear)."""


class ExportError(FlowcamError):
    """Writing the output failed or would overwrite the user's data."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT), SIGTERM (what `timeout`, `docker stop` and Slurm send) or SIGHUP: the run
    stops, its temporary files are removed, and the CLI exits with 128 + the signal number."""

    def __init__(self, signum: int = 2):
        super().__init__(signum)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


SIGNALS = {"count": 0, "last": None}  # the stop signals this process received, and the last one


def _on_signal(signum, frame):
    """SIGTERM (timeout, docker stop, Slurm) and SIGHUP stop a run like Ctrl-C does."""
    SIGNALS["count"] += 1
    SIGNALS["last"] = signum
    raise Interrupted(signum)


def install_signal_handlers() -> None:
    for name in ("SIGTERM", "SIGHUP"):
        number = getattr(signal, name, None)
        if number is not None:
            signal.signal(number, _on_signal)


def signal_name(signum: int) -> str:
    """'SIGTERM' for 15 (or 'signal N' for a number without a name)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"
