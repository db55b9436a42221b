"""The folders flowcam writes: proof of ownership, one writer at a time, runs that resume.

An output folder DIR that flowcam writes holds, beside the results:

    DIR/.flowcam.json        the ownership marker: what flowcam wrote (top-level names), the kind
                             of result, its status ("complete" or "writing") and a hash of the
                             settings that made it. Only names listed here are ever deleted.
    DIR/.flowcam.lock        held (flock) by the run writing DIR, so a second run is refused at once
    DIR/.flowcam-partial/    the run in progress: stage results under work/<stage>/ and the
                             export being built. A killed run leaves it; `--resume` continues from
                             its last completed stage, any other run removes it (and says so).
                             A run that fills the disk keeps it (less the stage it was writing)
                             and says how much more room `--resume` needs.

`--resume` with other settings, or on a complete result, reuses the finished stages of that run
whose key (options, inputs, upstream keys) this run computes again, and computes the rest: the
stages whose whole result lies in work/<stage>/, written by this flowcam version (a complete
result's are hard-linked, so it stays whole until this run replaces it).

Everything is built inside DIR and moved into place at the end, so DIR may be a mount point
(`docker -v $PWD/out:/out`) or a symbolic link (the link stays, its target is filled). A
result counts as complete only once the marker says so: an interrupted swap is detected.

Large per-frame arrays (keyframes, flow) live on disk as `arrays.DiskArray`s.

Nothing here imports torch: these checks run before the heavy work starts. The module is longer
than most: the marker, the lock, the partial run and the stages it reuses are one idea (what may
be in DIR, and when), read together.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from .errors import ConfigError, ExportError, FlowcamError, InputError
from .memory import release_memory

MARKER = ".flowcam.json"
LOCK = ".flowcam.lock"
PARTIAL = ".flowcam-partial"
TRASH_PREFIX = ".flowcam-old-"
MAGIC = "flowcam-cli output"  # the marker's "written_by": a file that merely exists proves nothing
MARKER_VERSION = 1
OWN_NAMES = (MARKER, LOCK, PARTIAL)
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
LOW_SPACE = 2**20  # bytes free under which any failure to write counts as a full disk (C++ writers say less)


def out_of_space(exc: BaseException, folder: Path | None = None) -> bool:
    """Whether `exc` is a full disk or quota: an OSError saying so, or (for writers that raise
    other errors, as pycolmap's and torch's do) any error while `folder` has almost no room left."""
    if isinstance(exc, OSError) and exc.errno in NO_SPACE:
        return True
    if not isinstance(exc, Exception) or isinstance(exc, FlowcamError) or folder is None:
        return False
    try:
        return shutil.disk_usage(folder).free < LOW_SPACE
    except OSError:
        return False


def _version() -> str:
    from . import __version__

    return __version__


def settings_hash(*parts) -> str:
    """A short stable hash of JSON-able values (settings, file identities, versions)."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def tuning(default):
    """A stage option that is not a flag: a rule's constant, which benchmarks and tests vary with
    `dataclasses.replace`. It counts in the stage's key like any option; a result's settings
    record it only where it differs from its default (`flag_values`)."""
    return field(default=default, metadata={"tuning": True})


def added_option(default):
    """A flag added to a stage after results were made with it: at its default it does not count
    in the stage's key, so those results keep their stage keys (`finetune` reads their input as
    unchanged). A result's settings list it like any flag."""
    return field(default=default, metadata={"added": True})


def flag_values(options) -> dict:
    """An options dataclass's values as the settings of a result: every flag, and the tuning
    constants that differ from their defaults (Paths as strings)."""
    out = {}
    for f in fields(options):
        value = getattr(options, f.name)
        if f.metadata.get("tuning") and value == f.default:
            continue
        out[f.name] = str(value) if isinstance(value, Path) else value
    return out


def stage_key(name: str, version: int, options, *inputs) -> str:
    """The key of a stage's result: its name, VERSION, options (a dataclass, or None) and the keys
    or identities of what it reads. A resumed run reuses a result only under the same key."""
    if options is not None:
        added = {f.name: f.default for f in fields(options) if f.metadata.get("added")}
        options = {k: v for k, v in asdict(options).items() if k not in added or v != added[k]}
    return settings_hash(name, version, options, *inputs)


def file_identity(path: str | Path | None) -> dict | None:
    """What identifies an input file or folder cheaply: its resolved path, size and mtime."""
    if path is None:
        return None
    path = Path(path).expanduser()
    try:
        stat = path.stat()
    except OSError:
        return {"path": str(path)}
    size = stat.st_size if path.is_file() else sum(1 for _ in path.iterdir())
    return {"path": str(path.resolve()), "size": size, "mtime_ns": stat.st_mtime_ns}


def link_tree(source: Path, target: Path, *, copy: bool = True) -> None:
    """Hard-link every file of `source` into `target` (where links are not possible: copy it, or
    with `copy=False` raise the OSError): results reused by a new run cost no space and leave the
    old result whole until it is replaced."""
    for path in source.rglob("*"):
        dest = target / path.relative_to(source)
        if path.is_dir():
            dest.mkdir(parents=True, exist_ok=True)
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            dest.hardlink_to(path)
        except OSError:
            if not copy:
                raise
            shutil.copy2(path, dest)


def remove_entry(path: Path) -> None:
    """Remove a file, a link (never what it points to) or a folder with everything in it."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def folder_bytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total


def human_bytes(count: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if count < 1000 or unit == "TB":
            return f"{count:.0f} {unit}" if unit in ("B", "kB") else f"{count:.1f} {unit}"
        count /= 1000
    return f"{count:.1f} TB"


def parse_size(text: str | None) -> int | None:
    """'4G', '1500M', '2.5GB', '800MiB' → bytes (powers of 1024 for the binary units)."""
    if text is None:
        return None
    import re

    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([kmgt]?)(i?b?)\s*", str(text).lower())
    if not match:
        raise ConfigError(f"{text!r} is not a memory size", "write e.g. 4G, 1500M or 800MiB")
    value, prefix, _ = match.groups()
    return int(float(value) * 1024 ** " kmgt".index(prefix or " "))


def reusable_stages(work: Path) -> list[str]:
    """The stages under `work` that a run with other settings may reuse where its key for them is
    theirs: complete, written by this flowcam version (a stage's code may change between versions
    under the same key), their whole result in their own folder."""
    out = []
    for record_file in sorted(work.glob("*/stage.json"), key=lambda p: p.stat().st_mtime_ns):  # in the order run
        try:
            record = json.loads(record_file.read_text())
        except (OSError, ValueError):
            continue
        own = record.get("outside_work") is False  # older records lack it: not reused
        if record.get("complete") and record.get("flowcam_version") == _version() and own:
            out.append(record_file.parent.name)
    return out


# -- the marker -----------------------------------------------------------------------------


def read_marker(folder: Path) -> dict | None:
    """The ownership marker of `folder`, or None when there is none (or it is not flowcam's)."""
    try:
        data = json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("written_by") != MAGIC or not isinstance(data.get("entries"), list):
        return None
    return data


def read_record(path: Path, what: str, version: int | None = None) -> dict:
    """A stage's JSON record at `path` (`what`: how the error names it, e.g. "the flow"); a record
    that is unreadable, or of another `version` than this code writes, is an InputError."""
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{what} in {Path(path).parent} cannot be read ({exc})", "rerun 'flowcam poses'") from None
    if version is not None and record.get("version") != version:
        raise InputError(f"{what} in {Path(path).parent} comes from another flowcam version", "rerun 'flowcam poses'")
    return record


def write_json_atomic(path: Path, data) -> None:
    """A JSON file written to a temporary name and renamed (never half-written)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default))
    os.replace(tmp, path)


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value)}")


def _write_marker(folder: Path, *, kind: str, status: str, entries: Iterable[str], settings: str | None,
                  extra: dict | None = None) -> None:
    write_json_atomic(folder / MARKER, {
        "written_by": MAGIC,
        "marker_version": MARKER_VERSION,
        "flowcam_version": _version(),
        "kind": kind,
        "status": status,
        "settings_hash": settings,
        "entries": sorted(set(entries)),
        "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **(extra or {}),
    })


def is_complete(folder: Path, kind: str, settings: str | None = None) -> bool:
    """Whether `folder` holds a complete flowcam result of `kind` (made with `settings`, if given)."""
    marker = read_marker(folder)
    return (marker is not None and marker.get("kind") == kind and marker.get("status") == "complete"
            and (settings is None or marker.get("settings_hash") == settings))


def adopt(folder: Path, name: str) -> None:
    """Record `name` (a top-level entry) as flowcam's in the marker of a complete result, before
    writing it there (a fine-tuning checkpoint, the render folder)."""
    marker = read_marker(folder)
    if marker is None or name in marker["entries"]:
        return
    marker["entries"] = sorted(set(marker["entries"]) | {name})
    write_json_atomic(folder / MARKER, marker)


def user_entries(folder: Path, marker: dict | None) -> list[str]:
    """Top-level names in `folder` that flowcam did not write."""
    own = set(marker["entries"]) if marker else set()
    return sorted(p.name for p in folder.iterdir()
                  if p.name not in own and p.name not in OWN_NAMES and not p.name.startswith(TRASH_PREFIX)
                  and not p.name.startswith(f".{MARKER}.tmp"))


# -- the lock -------------------------------------------------------------------------------


class FolderLock:
    """An exclusive, non-blocking flock on DIR/.flowcam.lock (released when the process dies)."""

    def __init__(self, folder: Path):
        self.path = folder / LOCK
        self.fd: int | None = None

    def acquire(self, shown: Path) -> None:
        for _ in range(5):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except PermissionError:
                raise ExportError(f"cannot write to {shown}: permission denied",
                                  "choose another --out or make it writable") from None
            except OSError as exc:
                raise ExportError(f"cannot write to {shown}: {exc.strerror}", "choose another --out") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    os.close(fd)
                    raise
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise ExportError(f"another flowcam run (pid {holder}) is writing to {shown}",
                                  "wait for it to finish, or choose another --out") from None
            try:  # the file may have been removed by the previous holder while we opened it
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.pwrite(fd, str(os.getpid()).encode(), 0)
                self.fd = fd
                return
            os.close(fd)
        raise ExportError(f"could not lock {shown}: its lock file keeps changing")

    def release(self, remove: bool = True) -> None:
        if self.fd is None:
            return
        if remove:
            try:
                os.unlink(self.path)
            except OSError:
                pass
        os.close(self.fd)  # closing releases the flock
        self.fd = None


# -- the output folder ----------------------------------------------------------------------


@dataclass
class OutputFolder:
    """An output folder being written by this process (see the module docstring).

    `open()` checks, before any heavy work: that `out` does not contain or equal an input, that
    it is new, empty, or a flowcam result of the same `kind` (replaced only with `overwrite`),
    that it is writable and not being written by another run; it takes the lock, cleans up what
    killed runs left, and prepares `partial` (reused with `resume` when `settings` match).
    Use as a context manager: on an exception (including Ctrl-C and SIGTERM) the partial run is
    removed, and so is DIR when this run created it. `commit()` moves the result into place."""

    out: Path
    kind: str
    settings: str | None = None
    overwrite: bool = False
    resume: bool = False
    inputs: tuple = ()
    notices: list[str] = field(default_factory=list)  # what the checks found (stale runs removed, user files kept)
    keep_partial_on_error: bool = False
    resumable: bool = True  # the command has --resume (a full disk keeps the finished stages for it)

    def __post_init__(self):
        self.shown = Path(self.out)
        self.path = Path(os.path.realpath(Path(self.out).expanduser()))
        self.partial = self.path / PARTIAL
        self.work = self.partial / "work"
        self._lock = FolderLock(self.path)
        self._created = False
        self.resumed = False
        self.previous: dict | None = None  # the marker of the result being replaced
        self.expected_bytes = 0.0  # the room the run said it needs (check_free_space)

    # -- checks and setup ------------------------------------------------------------------
    def open(self) -> OutputFolder:
        self._check_inputs()
        if self.path.exists() and not self.path.is_dir():
            raise ExportError(f"output {self.shown} exists and is not a folder", "choose another --out")
        if self.path.is_dir():
            self._check_existing()
        else:
            parent = next((p for p in self.path.parents if p.exists()), None)
            if parent is not None and not os.access(parent, os.W_OK | os.X_OK):
                raise ExportError(f"cannot create {self.shown}: {parent} is not writable",
                                  "choose another --out or fix the permissions")
            try:
                self.path.mkdir(parents=True)  # mode 0777 less the umask, as any other tool
            except FileExistsError:  # created meanwhile by a concurrent run: the lock decides
                pass
            except OSError as exc:
                raise ExportError(f"cannot create {self.shown}: {exc.strerror}", "choose another --out") from None
            else:
                self._created = True
        self._lock.acquire(self.shown)
        try:
            self._clean_leftovers()
            self._prepare_partial()
            self.check_free_space(50 * 2**20)
        except BaseException:
            self._release_after_failure()
            raise
        return self

    def _check_inputs(self) -> None:
        for item in self.inputs:
            if item is None:
                continue
            source = Path(os.path.realpath(Path(item).expanduser()))
            if source == self.path or self.path in source.parents:
                raise ConfigError(
                    f"--out {self.shown} {'is' if source == self.path else 'contains'} the input {item}: "
                    "flowcam would write over it", "choose an --out folder outside the input")

    def _check_existing(self) -> None:
        marker = read_marker(self.path)
        visible = [p.name for p in self.path.iterdir() if p.name not in OWN_NAMES and not p.name.startswith(TRASH_PREFIX)]
        if not os.access(self.path, os.W_OK | os.X_OK):
            raise ExportError(f"cannot write to {self.shown}: permission denied",
                              "choose another --out or make it writable")
        if marker is None:
            if visible:
                raise ExportError(
                    f"{self.shown} is not empty and was not written by flowcam (no {MARKER}); "
                    "refusing to write into it, even with --overwrite",
                    "choose a new or empty --out folder")
            return
        if marker.get("kind") != self.kind:
            raise ExportError(f"{self.shown} holds a flowcam {marker.get('kind')} result, not a {self.kind} one",
                              "choose another --out")
        self.previous = marker
        has_result = any(name in marker["entries"] for name in visible)
        if has_result and not (self.overwrite or self.resume):
            state = "an incomplete" if marker.get("status") != "complete" else "a"
            raise ExportError(f"{self.shown} already holds {state} flowcam result",
                              "pass --resume to replace it reusing the stages your flags leave unchanged, "
                              "--overwrite to replace it from the start, or choose another --out")
        kept = user_entries(self.path, marker)
        if kept:
            self.notices.append(f"{self.shown} holds {len(kept)} file(s) flowcam did not write "
                                f"({', '.join(kept[:3])}{'…' if len(kept) > 3 else ''}); they are left as they are")

    def _clean_leftovers(self) -> None:
        for trash in self.path.glob(f"{TRASH_PREFIX}*"):  # an interrupted swap: old flowcam entries
            shutil.rmtree(trash, ignore_errors=True)
        # temporary files of older flowcam versions (.NAME.tmp-*) beside the folder
        for old in self.path.parent.glob(f".{self.path.name}.tmp-*"):
            if old.is_dir():
                self.notices.append(f"found {old} ({human_bytes(folder_bytes(old))}), left by a killed run of an "
                                    "older flowcam; delete it when you no longer need it")

    def _prepare_partial(self) -> None:
        run_file = self.partial / "run.json"
        if self.partial.exists():
            try:
                run = json.loads(run_file.read_text())
            except (OSError, ValueError):
                run = {}
            if self.resume and run.get("settings_hash") == self.settings and self.settings is not None:
                self.resumed = True
                self.notices.append(f"resuming the interrupted run in {self.shown} (started {run.get('started', '?')})")
                return
            kept = self._keep_reusable(self.partial / "work") if self.resume else []
            if kept:
                self.notices.append(f"resuming the interrupted run in {self.shown}, which was made with other "
                                    f"settings: of its finished stages ({', '.join(kept)}), those whose inputs and "
                                    "options are unchanged are reused")
            else:
                size = human_bytes(folder_bytes(self.partial))
                shutil.rmtree(self.partial)
                why = "it was made with other settings" if self.resume else "pass --resume to continue one instead"
                self.notices.append(f"removed the partial results of an interrupted run in {self.shown} "
                                    f"({size}; {why})")
        elif self.resume and self.previous is not None and self.previous.get("status") == "complete" \
                and (self.path / "work").is_dir():
            kept = []
            for stage in reusable_stages(self.path / "work"):
                try:  # links only: a copy of the flow of a long video could fill the disk
                    link_tree(self.path / "work" / stage, self.work / stage, copy=False)
                    kept.append(stage)
                except OSError:
                    shutil.rmtree(self.work / stage, ignore_errors=True)
            if kept:
                self.resumed = True
                self.notices.append(f"{self.shown} holds a complete result: of its finished stages "
                                    f"({', '.join(kept)}), those whose inputs and options are unchanged are reused "
                                    "(the result stays as it is until this run replaces it)")
            else:
                self.notices.append(f"nothing to resume in {self.shown}: starting from the beginning")
        elif self.resume:
            self.notices.append(f"nothing to resume in {self.shown}: starting from the beginning")
        self.work.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run_file, {"settings_hash": self.settings, "pid": os.getpid(),
                                     "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "flowcam_version": _version()})

    def _keep_reusable(self, work: Path) -> list[str]:
        """An interrupted run made with other settings, kept for `--resume` as far as it can be: its
        reusable stages (`reusable_stages`) stay, everything else in the partial run goes.
        Returns the stages kept (none: nothing is removed, the caller removes it all)."""
        kept = reusable_stages(work) if work.is_dir() else []
        if kept:
            self.resumed = True
            for path in [*(p for p in self.partial.iterdir() if p.name != "work"),
                         *(p for p in work.iterdir() if p.name not in kept)]:
                remove_entry(path)
        return kept

    def check_free_space(self, needed_bytes: float, what: str = "the results") -> None:
        """Refuse to go on when the file system of DIR has less room than `needed_bytes`, less what a
        resumed run has already written (which stays for the next `--resume`)."""
        self.expected_bytes = max(self.expected_bytes, needed_bytes)
        try:
            free = shutil.disk_usage(self.path).free
        except OSError:
            return
        written = folder_bytes(self.partial) if self.resumed else 0
        if free < needed_bytes - written:
            self.keep_partial_on_error = self.keep_partial_on_error or self.resumed
            more = f" more (besides the {human_bytes(written)} already written, kept for --resume)" if written else ""
            raise ExportError(f"{self.shown} has {human_bytes(free)} free; {what} need about "
                              f"{human_bytes(needed_bytes - written)}{more}",
                              "free some space, choose another --out, or lower --resolution / --max-frames")

    def space_error(self, stage: str, exc: BaseException) -> ExportError:
        """The user's error for a disk that filled during `stage`: the stage's half-written work/STAGE
        goes (an export is rewritten whole by the next run), the finished stages stay for `--resume`."""
        if (self.work / stage).is_dir():
            shutil.rmtree(self.work / stage, ignore_errors=True)
        self.keep_partial_on_error = self.keep_partial_on_error or self.resumable
        written = folder_bytes(self.partial)
        try:
            free = shutil.disk_usage(self.path).free
        except OSError:
            free = 0
        more = max(self.expected_bytes - written - free, 0.1 * self.expected_bytes, 50 * 2**20)
        records = sorted(self.work.glob("*/stage.json"), key=lambda p: p.stat().st_mtime)
        done = [p.parent.name for p in records]  # in the order they finished
        if not self.resumable:
            then = f"then run the command again ({self.shown} is as it was before)"
        elif done:
            then = f"then rerun the same command with --resume: the finished stages ({', '.join(done)}) are kept"
        else:
            then = "then rerun the same command (with --resume: nothing had finished yet)"
        return ExportError(
            f"{self.shown} ran out of space during the {stage} stage ({human_bytes(free)} free; "
            f"{human_bytes(written)} written so far): {getattr(exc, 'strerror', None) or exc}",
            f"free about {human_bytes(more)} more on that disk, {then}")

    @contextlib.contextmanager
    def guard(self, stage: str):
        """A full disk during `stage` becomes the user's error (`space_error`); other errors pass."""
        try:
            yield
        except Exception as exc:
            if not out_of_space(exc, self.path):
                raise
            raise self.space_error(stage, exc) from exc

    # -- stage results ---------------------------------------------------------------------
    def stage_dir(self, name: str) -> Path:
        path = self.work / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def stage_done(self, name: str, key: str) -> dict | None:
        """The record of a completed stage with this key (from a resumed run), else None."""
        try:
            record = json.loads((self.work / name / "stage.json").read_text())
        except (OSError, ValueError):
            return None
        return record if record.get("key") == key and record.get("complete") else None

    def finish_stage(self, name: str, key: str, record: dict | None = None, *, outside: bool = False) -> None:
        """Mark a stage complete (written last, after all of the stage's files). `outside`: some
        of its result lies outside work/NAME (in the export being built), so only a resumed run
        with the same settings may reuse it."""
        write_json_atomic(self.stage_dir(name) / "stage.json", {
            "stage": name, "key": key, "complete": True, "flowcam_version": _version(), "outside_work": outside,
            **(record or {})})

    def reset_stage(self, name: str) -> Path:
        shutil.rmtree(self.work / name, ignore_errors=True)
        return self.stage_dir(name)

    def clear_export(self, keep: Iterable[str] = ()) -> None:
        """Remove what an export that was killed part way left in the partial result (everything but
        the work area, the run's record and `keep`), so that the export writes the result whole."""
        for path in list(self.partial.iterdir()):
            if path.name not in ("work", "run.json", *keep):
                remove_entry(path)

    # -- the end ---------------------------------------------------------------------------
    def commit(self, keep: Iterable[str] = (), extra: dict | None = None) -> None:
        """Move the partial result into DIR: flowcam's previous entries go (except `keep`), the
        user's files stay, and the marker says "complete" only once everything is in place."""
        keep = set(keep)
        new = sorted(p.name for p in self.partial.iterdir() if p.name != "run.json")
        old = list(self.previous["entries"]) if self.previous else []
        clashes = [name for name in new if name not in old and (self.path / name).exists()]
        if clashes:
            raise ExportError(f"{self.shown / clashes[0]} exists and was not written by flowcam; refusing to replace it",
                              "move it away or choose another --out")
        _write_marker(self.path, kind=self.kind, status="writing", entries=set(old) | set(new), settings=self.settings)
        trash = self.path / f"{TRASH_PREFIX}{os.getpid()}"
        trash.mkdir(exist_ok=True)
        for name in old:
            target = self.path / name
            if (name in new or name not in keep) and (target.exists() or target.is_symlink()):
                os.rename(target, trash / name)
        for name in new:
            os.rename(self.partial / name, self.path / name)
        kept = [name for name in keep if (self.path / name).exists() and name not in new]
        _write_marker(self.path, kind=self.kind, status="complete", entries=set(new) | set(kept),
                      settings=self.settings, extra=extra)
        shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(self.partial, ignore_errors=True)
        self._lock.release()

    def discard(self) -> None:
        """Remove the partial run (and DIR itself when this run created it and nothing else is there)."""
        if not self.keep_partial_on_error:
            shutil.rmtree(self.partial, ignore_errors=True)
        self._release_after_failure()

    def _release_after_failure(self) -> None:
        self._lock.release()
        if self._created and not self.keep_partial_on_error:
            try:
                self.path.rmdir()
            except OSError:
                pass

    def __enter__(self) -> OutputFolder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.discard()
        else:
            self._lock.release()


class Stages:
    """The stages of one run in an open `OutputFolder`: each runs into work/NAME, or is loaded
    where a resumed run completed it under the same key; their times and the resumed ones are
    kept for the summary."""

    def __init__(self, folder: OutputFolder):
        self.folder = folder
        self.timings: dict[str, float] = {}
        self.resumed: list[str] = []
        self.keys: dict[str, str] = {}

    def run(self, name: str, key: str, compute, load, *, outside: bool = False):
        """compute(path) → the result, written into path (work/NAME); load(path) reads it back.
        `outside`: compute writes part of its result elsewhere (`OutputFolder.finish_stage`)."""
        tick = time.perf_counter()
        self.keys[name] = key
        if self.folder.stage_done(name, key):
            result = load(self.folder.work / name)
            self.resumed.append(name)
        else:
            with self.guard(name):
                result = compute(self.folder.reset_stage(name))
                self.folder.finish_stage(name, key, outside=outside)
            release_memory()
        self.timings[name] = round(time.perf_counter() - tick, 3)
        return result

    def prune(self) -> None:
        """Remove the work folders of stages this run did not run or load (reused from an
        earlier run with other settings, they would not belong to this result)."""
        if self.folder.work.is_dir():
            for path in self.folder.work.iterdir():
                if path.is_dir() and path.name not in self.keys:
                    shutil.rmtree(path)

    def guard(self, name: str):
        """A full disk during step `name` becomes the user's error (`OutputFolder.space_error`)."""
        return self.folder.guard(name)

    def key(self, name: str) -> str:
        """The key of a stage: this run's, else the one its work/NAME/stage.json holds ("" if none)."""
        if name in self.keys:
            return self.keys[name]
        try:
            return json.loads((self.folder.work / name / "stage.json").read_text())["key"]
        except (OSError, ValueError, KeyError):
            return ""

    def time(self, name: str, since: float) -> None:
        """Record a step that is no stage of its own (the export) as taking from `since` until now."""
        self.timings[name] = round(time.perf_counter() - since, 3)
