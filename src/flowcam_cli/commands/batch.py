"""`flowcam batch`: many videos, one output folder each, on one machine or a Ray cluster.

    ROOT/NAME/              one `flowcam poses` result per input (names unique and readable)
    ROOT/logs/NAME.log      what happened to that input: stages, warnings, the error if any
    ROOT/batch.json, .csv   the report: status, frames, keyframes, verdict, time, peak memory, error
    ROOT/.flowcam.json      marks ROOT as a flowcam batch folder

Inputs are videos, image folders, folders of those, glob patterns, or manifests: a .txt file
with one path per line, or a .csv file with a `path` column and optional `name` and per-video
`poses` options (focal, fov, intrinsics, start, end, stride, max_frames, resolution, frames,
every, downscales, ...).

A result that is complete and was made with the same settings is skipped; a killed one resumes
from its last complete stage, and one made with other settings is made again, reusing the stages
the new settings leave unchanged (`poses --resume`); one that failed in an earlier batch is
skipped unless `retry_failed`. One failing input never stops the others. Workers (`jobs`
processes, or Ray tasks) each load the model once and use `threads` cores; by default the cores
this process may use are shared out so that nothing is oversubscribed. `shard` "i/N" takes every
N-th input (from the i-th, 1-based) for job arrays; each shard writes its own report.
"""

from __future__ import annotations

import csv
import glob
import json
import os
import re
import signal
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .. import video
from ..errors import ConfigError, FlowcamError, Interrupted, install_signal_handlers
from ..progress import LogReporter
from ..runtime import available_cores, configure_threads
from ..summary import SCENE
from ..workspace import MAGIC, is_complete, read_marker, write_json_atomic
from .poses import PosesOptions, run_poses

REPORT_FIELDS = ("name", "input", "status", "frames", "keyframes", "registered", "models", "verdict",
                 "depth_verdict", "seconds", "peak_memory_mb", "error")
BATCH = "batch"  # the kind of the ROOT marker
MANIFEST_SUFFIXES = (".txt", ".lst", ".csv")


@dataclass
class Job:
    """One input of a batch."""

    name: str
    input: str
    overrides: dict = field(default_factory=dict)  # per-video poses options (from a CSV manifest)
    error: str | None = None  # found unusable while listing (missing file)


@dataclass
class BatchOptions:
    jobs: int = 1
    threads: int | None = None  # per job; None = the available cores / jobs
    shard: str | None = None  # "i/N"
    engine: str = "local"  # "local" (processes on this machine) or "ray"
    ray_address: str | None = None  # join this Ray cluster (None: start a local Ray)
    retry_failed: bool = False


# -- listing the inputs -----------------------------------------------------------------------


def _is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in video.VIDEO_EXTENSIONS


def _has_images(path: Path) -> bool:
    return any(p.is_file() and p.suffix.lower() in video.IMAGE_EXTENSIONS for p in path.iterdir())


def _from_folder(folder: Path) -> list[Path]:
    """An image folder is one input; otherwise its videos and image folders are."""
    if _has_images(folder):
        return [folder]
    found = [p for p in folder.iterdir() if _is_video(p) or (p.is_dir() and _has_images(p))]
    return sorted(found, key=lambda p: video.natural_key(p.name))


def _intrinsics(text: str) -> tuple[float, float, float, float]:
    values = tuple(float(v) for v in re.split(r"[,\s]+", text.strip()) if v)
    if len(values) != 4:
        raise ValueError(text)
    return values


POSES_COLUMNS = {"focal": float, "fov": float, "intrinsics": _intrinsics, "start": str, "end": str, "stride": int,
                 "max_frames": int, "resolution": int, "flow_target": float, "image_names": str, "refine": str,
                 "frames": str, "every": int, "downscales": int}


def _read_manifest(path: Path) -> list[tuple[Path, str | None, dict]]:
    rows = []
    base = path.parent
    if path.suffix.lower() == ".csv":
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if not reader.fieldnames or "path" not in reader.fieldnames:
                raise ConfigError(f"manifest {path} has no 'path' column",
                                  f"columns: path, name, {', '.join(POSES_COLUMNS)}")
            unknown = set(reader.fieldnames) - {"path", "name"} - set(POSES_COLUMNS)
            if unknown:
                raise ConfigError(f"manifest {path}: unknown column(s) {', '.join(sorted(unknown))}",
                                  f"known: path, name, {', '.join(POSES_COLUMNS)}")
            for number, row in enumerate(reader, 2):
                overrides = {}
                for key, kind in POSES_COLUMNS.items():
                    value = (row.get(key) or "").strip()
                    if value:
                        try:
                            overrides[key] = kind(value)
                        except ValueError:
                            raise ConfigError(f"manifest {path}, line {number}: {key} {value!r} is not a "
                                              f"{'fx,fy,cx,cy' if key == 'intrinsics' else kind.__name__}") from None
                target = Path(row["path"].strip()).expanduser()
                rows.append((target if target.is_absolute() else base / target, (row.get("name") or "").strip() or None,
                             overrides))
        return rows
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            target = Path(line).expanduser()
            rows.append((target if target.is_absolute() else base / target, None, {}))
    return rows


def _safe(name: str) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "input"
    return name[:80]


def list_jobs(items: list[str]) -> list[Job]:
    """Every input named by `items` (see the module docstring), with unique readable names."""
    entries: list[tuple[Path, str | None, dict, str | None]] = []
    for item in items:
        path = Path(item).expanduser()
        if any(ch in item for ch in "*?["):
            matches = sorted(glob.glob(os.path.expanduser(item), recursive=True), key=video.natural_key)
            if not matches:
                raise ConfigError(f"{item!r} matches nothing")
            for match in matches:
                m = Path(match)
                if _is_video(m) or (m.is_dir() and _has_images(m)):
                    entries.append((m, None, {}, None))
        elif path.is_file() and path.suffix.lower() in MANIFEST_SUFFIXES:
            for target, name, overrides in _read_manifest(path):
                entries.append((target, name, overrides, None if target.exists() else f"input not found: {target}"))
        elif path.is_dir():
            found = _from_folder(path)
            if not found:
                raise ConfigError(f"{path} holds no videos or image folders")
            entries += [(p, None, {}, None) for p in found]
        elif path.exists():
            entries.append((path, None, {}, None))
        else:
            entries.append((path, None, {}, f"input not found: {path}"))
    jobs, taken = [], set()
    for target, name, overrides, error in entries:
        base = _safe(name or target.stem)
        candidate = base
        if candidate.lower() in taken and name is None:
            candidate = _safe(f"{target.parent.name}_{target.stem}")
        k = 2
        while candidate.lower() in taken:
            candidate = f"{base}-{k}"
            k += 1
        taken.add(candidate.lower())
        jobs.append(Job(candidate, str(target), overrides, error))
    return jobs


def shard_of(jobs: list[Job], shard: str | None) -> list[Job]:
    if shard is None:
        return jobs
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", shard)
    if not match or not 1 <= int(match.group(1)) <= int(match.group(2)):
        raise ConfigError(f"--shard {shard!r}: write i/N with 1 <= i <= N, e.g. 2/8")
    i, n = int(match.group(1)), int(match.group(2))
    return jobs[i - 1 :: n]


# -- one job ----------------------------------------------------------------------------------


def _reset_peak_memory() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets the peak resident set size (VmHWM), Linux 4.0+
        return True
    except OSError:
        return False


def _peak_memory_mb() -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    except (ImportError, OSError):
        return None


def run_job(job: dict, root: str, options: dict) -> dict:
    """Run one input (in whichever process or Ray worker): returns its report row. `options`: the
    `poses` options by flag name (`PosesOptions.settings`)."""
    job = Job(**job)
    root_path = Path(root)
    out = root_path / job.name
    row = {"name": job.name, "input": job.input, "status": "failed", "frames": None, "keyframes": None,
           "registered": None, "models": None, "verdict": None, "depth_verdict": None, "seconds": None,
           "peak_memory_mb": None, "error": job.error}
    if job.error:
        return row
    (root_path / "logs").mkdir(exist_ok=True)
    log = LogReporter(root_path / "logs" / f"{job.name}.log")
    log.line(f"poses {job.input} -> {out}")
    reset = _reset_peak_memory()
    tick = time.perf_counter()
    try:
        poses_options = PosesOptions.from_flags(**{**options, **job.overrides, "overwrite": True, "resume": True})
        summary = run_poses(Path(job.input), out, poses_options, log)
        row.update(status="done", frames=summary.input["frames_in_range"], keyframes=summary.frames_total,
                   registered=summary.frames_registered + (summary.frames or {}).get("registered", 0),
                   models=len(summary.models), verdict=summary.overall,
                   depth_verdict=summary.depth_verdict.overall if summary.depth_verdict else None, error=None)
        log.line("done")
    except Interrupted as exc:
        row.update(status="interrupted", error=f"stopped by {signal.Signals(exc.signum).name}")
        log.line(row["error"])
        raise
    except KeyboardInterrupt:
        row.update(status="interrupted", error="stopped by SIGINT")
        log.line(row["error"])
        raise
    except FlowcamError as exc:
        row["error"] = str(exc)
        log.line(f"error: {exc}")
    except Exception as exc:  # a bug: the row says so, the log has the traceback
        row["error"] = f"internal error: {exc!r}"
        log.line("".join(traceback.format_exception(exc)))
    finally:
        row["seconds"] = round(time.perf_counter() - tick, 2)
        peak = _peak_memory_mb()
        row["peak_memory_mb"] = round(peak, 1) if peak is not None and reset else None
        log.close()
    return row


# -- engines ----------------------------------------------------------------------------------


BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _worker_init(threads: int) -> None:
    """A batch worker: Ctrl-C goes to the driver (which stops the workers with SIGTERM)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    install_signal_handlers()
    configure_threads(threads)


def _local_worker(job: dict, root: str, options: dict) -> dict:
    try:
        return run_job(job, root, options)
    except KeyboardInterrupt as exc:  # the row was logged; report the stop to the driver
        return {"name": job["name"], "input": job["input"], "status": "interrupted",
                "error": f"stopped by {signal.Signals(getattr(exc, 'signum', 2)).name}"}


def _run_local(jobs: list[Job], root: Path, options: dict, workers: int, threads: int, on_row) -> None:
    if workers <= 1:
        configure_threads(threads)
        for job in jobs:
            on_row(run_job(asdict(job), str(root), options))
        return
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # numpy's BLAS and OpenMP size their thread pools when they load, before the initializer
    # runs: the workers inherit the count from the environment (as Ray's workers do), unless
    # the user set it
    unset = [name for name in BLAS_THREAD_VARIABLES if name not in os.environ]
    os.environ.update({name: str(threads) for name in unset})
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                               initargs=(threads,))
    pending = {}
    try:
        for job in jobs:
            pending[pool.submit(_local_worker, asdict(job), str(root), options)] = job
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                job = pending.pop(future)
                try:
                    on_row(future.result())
                except Exception as exc:  # a worker died (killed, out of memory)
                    on_row({"name": job.name, "input": job.input, "status": "failed",
                            "error": f"the worker process died ({exc.__class__.__name__}: {exc})"})
    except KeyboardInterrupt:
        for future in pending:
            future.cancel()
        for process in list(getattr(pool, "_processes", {}).values()):
            try:
                process.terminate()  # SIGTERM: the run in it removes its partial results
            except OSError:
                pass
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        for name in unset:
            os.environ.pop(name, None)


def _run_ray(jobs: list[Job], root: Path, options: dict, threads: int, address: str | None, on_row) -> None:
    try:
        import ray
    except ImportError:
        raise ConfigError("--engine ray needs Ray", "pip install 'flowcam-cli[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=available_cores(), include_dashboard=False, log_to_driver=False,
                     _node_ip_address="127.0.0.1")
    remote = ray.remote(num_cpus=threads, max_retries=0)(_ray_task)
    refs = {remote.remote(asdict(job), str(root), options, threads): job for job in jobs}
    try:
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                job = refs.pop(ref)
                try:
                    on_row(ray.get(ref))
                except Exception as exc:  # the task or its worker failed
                    on_row({"name": job.name, "input": job.input, "status": "failed",
                            "error": f"the Ray task failed ({exc.__class__.__name__}: {str(exc).splitlines()[0]})"})
    except KeyboardInterrupt:
        for ref in refs:
            ray.cancel(ref)
        raise
    finally:
        if started_here:
            ray.shutdown()


def _ray_task(job: dict, root: str, options: dict, threads: int) -> dict:
    configure_threads(threads)
    return _local_worker(job, root, options)


# -- the batch --------------------------------------------------------------------------------


def _report_names(shard: str | None) -> tuple[str, str]:
    if shard is None:
        return "batch.json", "batch.csv"
    i, n = (int(v) for v in shard.replace(" ", "").split("/"))
    return f"batch.shard-{i}-of-{n}.json", f"batch.shard-{i}-of-{n}.csv"


def _open_root(root: Path) -> None:
    """ROOT is new, empty, or a flowcam batch folder (never someone else's folder)."""
    if root.exists() and not root.is_dir():
        raise ConfigError(f"--out {root} exists and is not a folder")
    root.mkdir(parents=True, exist_ok=True)
    marker = read_marker(root)
    if marker is None:
        if any(p for p in root.iterdir() if not p.name.startswith(".flowcam")):
            raise ConfigError(f"{root} is not empty and is not a flowcam batch folder",
                              "choose a new or empty --out for the batch")
        write_json_atomic(root / ".flowcam.json", {"written_by": MAGIC, "kind": BATCH, "status": "complete",
                                                   "entries": [], "marker_version": 1})
    elif marker.get("kind") != BATCH:
        raise ConfigError(f"{root} holds a flowcam {marker.get('kind')} result, not a batch",
                          "choose another --out for the batch")
    if not os.access(root, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot write to {root}", "choose another --out")


def run_batch(items: list[str], root: Path, poses_options: PosesOptions, options: BatchOptions, reporter) -> dict:
    """`flowcam batch`: see the module docstring. Returns the report (also in ROOT)."""
    started = time.perf_counter()
    if options.jobs < 1:
        raise ConfigError("--jobs must be at least 1")
    if options.engine not in ("local", "ray"):
        raise ConfigError(f"--engine {options.engine!r}: choose 'local' or 'ray'")
    poses_options.check()
    root = Path(root).expanduser()
    all_jobs = list_jobs(items)
    jobs = shard_of(all_jobs, options.shard)
    if not jobs:
        raise ConfigError("no inputs to run" + (f" in shard {options.shard}" if options.shard else ""))
    _open_root(root)
    json_name, csv_name = _report_names(options.shard)
    previous = {}
    try:
        previous = {r["name"]: r for r in json.loads((root / json_name).read_text())["videos"]}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    cores = available_cores()
    workers = min(options.jobs, len(jobs))
    threads = options.threads or max(1, cores // max(workers, 1))
    settings = {**poses_options.settings(), "threads": None}  # each worker's own
    rows: dict[str, dict] = {}
    todo: list[Job] = []
    for job in jobs:
        if job.error:
            rows[job.name] = {"name": job.name, "input": job.input, "status": "failed", "error": job.error}
            continue
        job_options = poses_options.with_flags(**job.overrides)
        if is_complete(root / job.name, SCENE, job_options.result_key(Path(job.input))):
            rows[job.name] = {**previous.get(job.name, {}), "name": job.name, "input": job.input, "status": "skipped",
                              "error": None, "note": "already done with these settings"}
            continue
        before = previous.get(job.name)
        if before and before.get("status") == "failed" and not options.retry_failed:
            rows[job.name] = {**before, "status": "failed", "note": "failed in an earlier batch (--retry-failed to retry)"}
            continue
        todo.append(job)

    def write_report(final: bool = False) -> dict:
        ordered = [dict.fromkeys(REPORT_FIELDS) | rows.get(j.name, {"name": j.name, "input": j.input,
                                                                   "status": "pending"}) for j in jobs]
        counts: dict[str, int] = {}
        for row in ordered:
            counts[row["status"]] = counts.get(row["status"], 0) + 1
        report = {"root": str(root), "shard": options.shard, "engine": options.engine, "jobs": workers,
                  "threads_per_job": threads, "inputs": len(jobs), "counts": counts, "complete": final,
                  "seconds": round(time.perf_counter() - started, 2), "settings": settings, "videos": ordered}
        write_json_atomic(root / json_name, report)
        tmp = root / f".{csv_name}.tmp"
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=REPORT_FIELDS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(ordered)
        os.replace(tmp, root / csv_name)
        return report

    write_report()
    options_dict = {**poses_options.settings(), "threads": threads}  # every run keeps to its share of the cores
    with reporter.stage("batch", total=len(todo)) as advance:
        def on_row(row: dict) -> None:
            rows[row["name"]] = row
            if row["status"] == "failed":
                reporter.warn(f"{row['name']}: {row.get('error')}")
            write_report()
            advance(1)

        try:
            if options.engine == "ray":
                _run_ray(todo, root, options_dict, threads, options.ray_address, on_row)
            else:
                _run_local(todo, root, options_dict, workers, threads, on_row)
        except KeyboardInterrupt:
            for job in todo:
                rows.setdefault(job.name, {"name": job.name, "input": job.input, "status": "interrupted",
                                           "error": "not finished: the batch was stopped"})
            write_report()
            raise
    return write_report(final=True)
