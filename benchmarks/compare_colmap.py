"""flowcam poses against COLMAP (pycolmap's incremental and global mappers): same frames, same machine.

    python benchmarks/compare_colmap.py [--sequences NAME ...] [--colmap-size 640]
        [--colmap-mappers incremental global] [--skip-colmap] [--skip-flowcam] [--methods KEY ...]
        [--json rows.json] [--work DIR] [--flowcam-args "..."] [--input frames|video]

For every sequence (default: each real sequence in ../shared/data, then synthetic "room" scenes
of the trajectory kinds forward, orbit, pan, shake and curve (a walk into a 130–170° turn), 60
frames at 320x240, and handheld, 370 frames at 540x360 with fast head turns and motion blur,
rendered by flowcam_cli.synthetic; handheld_rs, the same read by a rolling shutter, when named) it runs

- COLMAP, pycolmap 4.x: SIFT extraction on the CPU (one shared camera), sequential matching,
  then the incremental mapper and the global mapper (`pycolmap.global_mapping`, GLOMAP; without
  intrinsics `pycolmap.calibrate_view_graph` first); each once with the true intrinsics
  (PINHOLE, held fixed in bundle adjustment) and once without (SIMPLE_RADIAL, refined). The
  images are the sequence's frames resized to --colmap-size on the long side, named by frame
  index; the best (most registered images) of the returned models is scored;
- `flowcam poses` on the same frames (the sequence's image folder, the files COLMAP's images are
  resized from): --refine ba with the true intrinsics
  (--intrinsics fx,fy,cx,cy) and without, each run 3 times (the median run is shown, with the
  spread), --refine none with them, and --refine ba with them and --stride 1, which writes
  every frame (the dynamic keyframe choice writes only keyframes, so only that run can show
  "every frame registered", and it scores all frames beside the keyframe-only default).

With `--input video` both read a lossy video instead: an mp4 encoded from the frames (mp4v at
the sequence's rate, so a decoded frame number equals its frames/ index; the synthetic clips'
own video.mp4 is that encoding, about 32 dB PSNR), which flowcam reads as a video and COLMAP as
its decoded frames. Compression costs both tools accuracy; the default gives both the same
lossless frames.

Each method runs in its own child process (COLMAP too: `--_colmap-child`), so its wall time and
peak memory (the child's own maximum resident set size, `common.run_child`) are end to end: for COLMAP
the image resize, feature extraction, matching and mapping; for flowcam the whole command,
interpreter start-up included. Both use every CPU core. Every estimate is scored by the
referee, ../shared/tools/trajeval.py (Sim(3)-aligned ATE as % of the GT path length, mean
relative rotation error between consecutive estimated frames, the FlowCam paper's ATE over
20-frame clips).

Prints one table per sequence, a verdict per target (every frame registered; ATE at most the
better COLMAP mapper's with intrinsics wherever it registers >= 90 % of the frames, within 2x on
ingp_fox; the focal length within 3 % without intrinsics; end-to-end time at most a third of
the incremental mapper's and below the global mapper's) and, at the end, the verdicts over all
sequences. --json also writes every row (all trajeval numbers, commands, logs).

On the static EuRoC sequence the Sim(3) alignment is ill-posed (a zero-length path has no scale),
so ATE there is meaningless; its note column gives the rotation error and the estimate's
rotation spread instead, and it is left out of the ATE target.

COLMAP runs with its defaults, which are not deterministic (random_seed -1): on kitti06 with the
true intrinsics, three mappings of the same database gave ATE 0.054, 0.056 and 3.17 % of path
(the bad one failed to find a good initial pair twice, relaxed its constraints and started from
a worse pair). One run each, as the issue asks, so read a single COLMAP row with that in mind;
the models it tried are in the note column and its log under --work.

How long: on 2 loaded CPU cores, kitti06 (51 frames) takes about 4 minutes (COLMAP 25-30 s per
run, flowcam 12-60 s per run, the stride-1 run the longest), a synthetic sequence about 6-7
minutes (flowcam 35-140 s per run; rendering ~10 s); the whole default set roughly 1-2 hours,
dominated by 7scenes (300 frames) and ingp_fox (1080x1920 input). With --work DIR the scratch
folder is kept (runs, logs, models) and rendered synthetic sequences and encoded videos are
reused on the next run.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import run_child

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
TRAJEVAL = ROOT.parent / "shared" / "tools" / "trajeval.py"

SYNTHETIC_KINDS = ("forward", "orbit", "pan", "shake", "handheld", "curve")
# how each synthetic kind is rendered (room scene, seed SYNTHETIC_SEED); handheld is the stand-in for
# real hand-held video with fast head turns (a median of ~4° a frame, up to ~14°) and motion blur
SYNTHETIC_RENDER = {"handheld": {"n_frames": 370, "width": 540, "height": 360, "fps": 30.0, "shutter": 0.1}}
# named variants of a kind, run only when named: handheld_rs is the stand-in read by a phone's rolling shutter (the
# rows read out over 60 % of the frame interval, about 20 ms at 30 fps)
SYNTHETIC_VARIANTS = {"handheld_rs": ("handheld", {**SYNTHETIC_RENDER["handheld"], "readout": 0.6})}
# (a shutter of half the frame interval blurred nearly every SIFT feature of the fine textures away on the fast
# turns, and COLMAP failed on it too: not the failure of issue 29, where COLMAP succeeds)
SYNTHETIC_DEFAULT = {"n_frames": 60, "width": 320, "height": 240, "fps": 15.0}
SYNTHETIC_SEED = 1
FPS_BY_PREFIX = {"kitti": 10.0, "7scenes": 30.0, "euroc": 20.0}
IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp"}

# (key, label, kind, settings)
METHODS = [
    ("colmap_K", "COLMAP known K", "colmap", {"known": True, "mapper": "incremental"}),
    ("colmap_noK", "COLMAP unknown K", "colmap", {"known": False, "mapper": "incremental"}),
    ("colmap_global_K", "COLMAP global known K", "colmap", {"known": True, "mapper": "global"}),
    ("colmap_global_noK", "COLMAP global unknown K", "colmap", {"known": False, "mapper": "global"}),
    ("flowcam_ba_K", "flowcam ba known K", "flowcam", {"known": True, "refine": "ba", "runs": 3}),
    ("flowcam_none_K", "flowcam none known K", "flowcam", {"known": True, "refine": "none"}),
    ("flowcam_ba_noK", "flowcam ba unknown K", "flowcam", {"known": False, "refine": "ba", "runs": 3}),
    ("flowcam_ba_K_s1", "flowcam ba known K stride 1", "flowcam", {"known": True, "refine": "ba", "stride": 1}),
]


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# Sequences
# ----------------------------------------------------------------------------------------------


def frame_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS]
    return sorted(files, key=lambda p: int(re.findall(r"\d+", p.stem)[-1]))


def read_intrinsics(seq_dir: Path) -> tuple[float, float, float, float, int, int]:
    v = (seq_dir / "intrinsics.txt").read_text().split()
    return float(v[0]), float(v[1]), float(v[2]), float(v[3]), int(float(v[4])), int(float(v[5]))


def gt_indices(seq_dir: Path) -> set[int]:
    out = set()
    for line in (seq_dir / "gt_poses.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            out.add(int(round(float(line.split()[0]))))
    return out


def encode_video(frames: list[Path], path: Path, fps: float) -> Path:
    """frames in order → mp4v at fps; an odd width or height is cropped by one pixel at the
    right / bottom (mp4v needs even sizes; that crop leaves fx, fy, cx, cy unchanged)."""
    from flowcam_cli import video

    if path.exists() and path.stat().st_mtime > max(f.stat().st_mtime for f in frames):
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".part.mp4")

    def even(f: Path):
        image = video.read_image(f)
        if image is None:
            raise SystemExit(f"cannot read {f}")
        h, w = image.shape[:2]
        return image[: h - h % 2, : w - w % 2]

    video.write_video(tmp, (even(f) for f in frames), fps)
    tmp.replace(path)
    return path


def gt_count(seq_dir: Path, frames: list[Path]) -> int:
    """How many of `frames` (numbered by the last number in their names) have a ground-truth pose."""
    return len(gt_indices(seq_dir) & {int(re.findall(r"\d+", f.stem)[-1]) for f in frames})


def prepare_sequence(name: str, work: Path, source: str = "frames") -> dict:
    """Sequence folder, the frames COLMAP reads and flowcam's input (`source` "frames": the
    sequence's frames folder; "video": the mp4 encoded from it and, for COLMAP, its decoded
    frames), intrinsics and notes. `NAME@N`: every N-th frame of a shared sequence (faster motion,
    its frame numbers kept), flowcam reading a folder of links to them."""
    kind = name[len("synthetic_"):] if name.startswith("synthetic_") else name
    notes = []
    base, _, every = name.partition("@")
    if every and (SHARED / base / "gt_poses.txt").exists():  # NAME@N: every N-th frame, faster motion
        if source != "frames":
            raise SystemExit(f"{name}: a sequence's every N-th frame is read as frames only")
        if not every.isdigit() or int(every) < 1:
            raise SystemExit(f"{name}: NAME@N takes a whole number N >= 1 (every N-th frame)")
        seq = prepare_sequence(base, work)
        frames = seq["frames"][::int(every)]
        frames_dir = work / "sequences" / name / "frames"  # flowcam's input: links to those frames
        frames_dir.mkdir(parents=True, exist_ok=True)
        for f in frames:
            if not (frames_dir / f.name).exists():
                (frames_dir / f.name).symlink_to(f.resolve())
        return {**seq, "name": name, "frames_dir": frames_dir, "frames": frames, "n_frames": len(frames),
                "n_gt": gt_count(seq["seq_dir"], frames), "fps": seq["fps"] / int(every),
                "flowcam_input": frames_dir, "notes": seq["notes"] + [f"one frame in {every}"]}
    if (SHARED / name / "gt_poses.txt").exists():
        seq_dir = SHARED / name
        undist = seq_dir / "frames_undistorted"
        frames_dir = undist if undist.is_dir() and any(undist.iterdir()) else seq_dir / "frames"
        fps = next((v for k, v in FPS_BY_PREFIX.items() if name.startswith(k)), 10.0)
        frames = frame_files(frames_dir)
        video_path = None
        if source == "video":
            log(f"[{name}] encoding {len(frames)} frames from {frames_dir.name}/ at {fps:g} fps")
            video_path = encode_video(frames, work / "videos" / f"{name}.mp4", fps)
        if (seq_dir / "distortion.txt").exists() and frames_dir.name == "frames":
            notes.append("frames mildly distorted; both tools get pinhole K")
    elif kind in SYNTHETIC_KINDS or kind in SYNTHETIC_VARIANTS or kind == "static":
        from flowcam_cli.training import synthetic

        name = f"synthetic_{kind}"
        seq_dir = work / "sequences" / name
        trajectory, render = SYNTHETIC_VARIANTS.get(kind, (kind, SYNTHETIC_RENDER.get(kind, SYNTHETIC_DEFAULT)))
        if not ((seq_dir / "video.mp4").exists() and (seq_dir / "gt_poses.txt").exists()):
            log(f"[{name}] rendering {render['n_frames']} frames at {render['width']}x{render['height']} "
                f"(room, seed {SYNTHETIC_SEED})")
            seq = synthetic.render_sequence(trajectory, scene="room", seed=SYNTHETIC_SEED, **render)
            synthetic.write_sequence(seq, seq_dir, overwrite=True)
        frames_dir = seq_dir / "frames"
        frames = frame_files(frames_dir)
        fps = render["fps"]  # the rate write_sequence encodes video.mp4 at
        video_path = seq_dir / "video.mp4"
    else:
        raise SystemExit(f"unknown sequence {name!r}: not in {SHARED} and not a synthetic kind "
                         f"({', '.join((*SYNTHETIC_KINDS, *SYNTHETIC_VARIANTS))}, optionally prefixed 'synthetic_')")
    static = kind == "static" or name.startswith("euroc")
    if static:
        notes.append("static")
    fx, fy, cx, cy, w, h = read_intrinsics(seq_dir)
    n_gt = gt_count(seq_dir, frames)
    if source == "video":
        frames = decode_video(video_path, frames, work / "decoded" / name)
        notes.append("both read the mp4v video")
    return {"name": name, "seq_dir": seq_dir, "frames_dir": frames_dir, "frames": frames,
            "n_frames": len(frames), "n_gt": n_gt, "fps": fps,
            "flowcam_input": video_path if source == "video" else frames_dir, "K": (fx, fy, cx, cy),
            "size": (w, h), "static": static, "notes": notes}


# ----------------------------------------------------------------------------------------------
# Measuring a child process
# ----------------------------------------------------------------------------------------------


def run_measured(cmd: list[str], log_path: Path, env: dict | None = None) -> dict:
    """Run cmd with stdout+stderr to log_path: wall time around the child and its own peak memory
    (`common.run_child`)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "wb") as out:
        done = run_child(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
    return {"rc": done["rc"], "wall_s": done["wall_s"], "peak_mb": done["peak_mb"], "log": str(log_path)}


def log_tail(path: str, lines: int = 15) -> str:
    try:
        return "\n".join(Path(path).read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def trajeval(seq_dir: Path, estimate: Path) -> dict:
    proc = subprocess.run([sys.executable, str(TRAJEVAL), str(seq_dir), str(estimate)],
                          capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip().startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"error": f"trajeval failed: {(proc.stderr or proc.stdout).strip()[-300:]}"}
    return json.loads(lines[-1])


def model_stats(model_dir: Path) -> dict:
    """From a COLMAP model: registered images, path length in the model's own units, and the
    largest rotation between any estimated camera and the first (for static sequences)."""
    import numpy as np
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    poses = []
    for im in rec.images.values():
        if im.has_pose:
            idx = int(re.findall(r"\d+", Path(im.name).stem)[-1])
            poses.append((idx, im.cam_from_world().inverse().matrix()))
    poses.sort(key=lambda p: p[0])
    if not poses:
        return {"est_images": 0}
    centres = np.array([m[:3, 3] for _, m in poses])
    rots = [m[:3, :3] for _, m in poses]
    spread = max(math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(rots[0].T @ r) - 1) / 2)))) for r in rots)
    return {"est_images": len(poses), "est_path_length": float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()),
            "est_rot_spread_deg": spread}


# ----------------------------------------------------------------------------------------------
# COLMAP (runs in a child: `compare_colmap.py --_colmap-child CONFIG.json`)
# ----------------------------------------------------------------------------------------------


def colmap_child(config_path: Path) -> int:
    import cv2
    import pycolmap

    cfg = json.loads(Path(config_path).read_text())
    work = Path(cfg["work"])
    timings = {}
    tick = time.perf_counter()
    image_dir, db_path, models_dir, best_dir = work / "images", work / "database.db", work / "models", work / "best"
    for path in (image_dir, models_dir, best_dir):
        shutil.rmtree(path, ignore_errors=True)
    db_path.unlink(missing_ok=True)
    image_dir.mkdir(parents=True)
    models_dir.mkdir()

    # the same frames at long side `size`, keeping the frame-index names (000012.png)
    w, h = cfg["size"]
    scale = min(1.0, cfg["colmap_size"] / max(w, h))
    new_w, new_h = max(1, round(w * scale)), max(1, round(h * scale))
    for src in cfg["frames"]:
        src = Path(src)
        if scale == 1.0:
            shutil.copy2(src, image_dir / src.name)
            continue
        image = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(image_dir / (src.stem + ".png")), image)
    timings["resize"] = time.perf_counter() - tick

    reader = pycolmap.ImageReaderOptions()
    if cfg["known"]:
        fx, fy, cx, cy = cfg["K"]
        sx, sy = new_w / w, new_h / h
        # scaled to the resized images (the half-pixel centre convention difference is ignored:
        # < 0.5 px)
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{fx * sx:.6f},{fy * sy:.6f},{cx * sx:.6f},{cy * sy:.6f}"
    else:
        reader.camera_model = "SIMPLE_RADIAL"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    tick = time.perf_counter()
    pycolmap.extract_features(db_path, image_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    timings["extract"] = time.perf_counter() - tick

    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    tick = time.perf_counter()
    pycolmap.match_sequential(db_path, matching_options=matching, device=pycolmap.Device.cpu)
    timings["match"] = time.perf_counter() - tick

    tick = time.perf_counter()
    if cfg.get("mapper") == "global":
        if not cfg["known"]:
            pycolmap.calibrate_view_graph(str(db_path))
        options = pycolmap.GlobalPipelineOptions()
        if cfg["known"]:
            options.mapper.bundle_adjustment.refine_focal_length = False
            options.mapper.bundle_adjustment.refine_extra_params = False
        recs = pycolmap.global_mapping(db_path, image_dir, models_dir, options)
    else:
        options = pycolmap.IncrementalPipelineOptions()
        if cfg["known"]:
            options.ba_refine_focal_length = False
            options.ba_refine_principal_point = False
            options.ba_refine_extra_params = False
        recs = pycolmap.incremental_mapping(db_path, image_dir, models_dir, options)
    timings["map"] = time.perf_counter() - tick

    result = {"models": len(recs), "registered": 0, "timings_s": timings,
              "image_size": [new_w, new_h], "camera_params_in": reader.camera_params}
    if recs:
        best = max(recs.values(), key=lambda r: r.num_reg_images())
        best_dir.mkdir()
        best.write(best_dir)
        result.update({"registered": best.num_reg_images(), "model": str(best_dir),
                       "models_registered": sorted((r.num_reg_images() for r in recs.values()), reverse=True),
                       "camera": [f"{c.model.name} {','.join(f'{p:.3f}' for p in c.params)}"
                                  for c in best.cameras.values()]})
    (work / "result.json").write_text(json.dumps(result, indent=2))
    return 0


def run_colmap(seq: dict, known: bool, colmap_size: int, work: Path, mapper: str = "incremental") -> dict:
    work.mkdir(parents=True, exist_ok=True)
    (work / "result.json").unlink(missing_ok=True)
    config = {"work": str(work), "frames": [str(f) for f in seq["frames"]], "size": list(seq["size"]),
              "colmap_size": colmap_size, "known": known, "K": list(seq["K"]), "mapper": mapper}
    config_path = work / "config.json"
    config_path.write_text(json.dumps(config))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_colmap-child", str(config_path)]
    row = run_measured(cmd, work / "colmap.log")
    row["cmd"] = shlex.join(cmd)
    result_path = work / "result.json"
    if row["rc"] != 0 or not result_path.exists():
        row["error"] = f"COLMAP child failed (rc {row['rc']}): {log_tail(row['log'], 5)}"
        return row
    result = json.loads(result_path.read_text())
    row["colmap"] = result
    row["est_registered"] = result["registered"]
    if result["registered"] >= 3:
        row["eval"] = trajeval(seq["seq_dir"], Path(result["model"]))
        row["stats"] = model_stats(Path(result["model"]))
    return row


# ----------------------------------------------------------------------------------------------
# flowcam
# ----------------------------------------------------------------------------------------------


def flowcam_command() -> list[str]:
    exe = Path(sys.executable).parent / "flowcam"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("flowcam")
    return [found] if found else [sys.executable, "-m", "flowcam_cli"]


def run_flowcam(seq: dict, settings: dict, extra: list[str], out: Path) -> dict:
    """One flowcam method, `settings["runs"]` times (default 1): the row of the run with the
    median ATE, and the spread (min, max) of the ATE and the wall time over the runs."""
    runs = []
    for k in range(settings.get("runs", 1)):
        runs.append(_run_flowcam_once(seq, settings, extra, out if k == 0 else out.with_name(f"{out.name}_run{k + 1}")))
    scored = [r for r in runs if "error" not in r and "ate_pct_path" in (r.get("eval") or {})]
    if len(scored) < len(runs) or len(runs) == 1:
        return next((r for r in runs if "error" in r), runs[0])
    scored.sort(key=lambda r: r["eval"]["ate_pct_path"])
    row = dict(scored[len(scored) // 2])
    ates = [r["eval"]["ate_pct_path"] for r in scored]
    row["runs"] = {"count": len(runs), "ate_pct_path": ates, "wall_s": [r["wall_s"] for r in runs],
                   "focal_rel_error": [r.get("focal_rel_error") for r in scored]}
    return row


def _run_flowcam_once(seq: dict, settings: dict, extra: list[str], out: Path) -> dict:
    cmd = [*flowcam_command(), "poses", str(seq["flowcam_input"]), "--out", str(out), "--quiet", "--overwrite"]
    if settings["known"]:
        cmd += ["--intrinsics", ",".join(f"{v:.6f}" for v in seq["K"])]
    cmd += ["--refine", settings["refine"]]
    if "stride" in settings:
        cmd += ["--stride", str(settings["stride"])]
    cmd += extra
    row = run_measured(cmd, out.parent / f"{out.name}.log")
    row["cmd"] = shlex.join(cmd)
    if row["rc"] != 0:
        row["error"] = f"flowcam failed (rc {row['rc']}): {log_tail(row['log'], 5)}"
        return row
    from flowcam_cli.errors import InputError
    from flowcam_cli.summary import Summary

    try:
        summary = Summary.read(out)
    except InputError as exc:
        row["error"] = f"no summary.json: {exc}"
        return row
    row["est_registered"] = summary.frames_registered
    row["keyframes"] = len(summary.indices) or summary.frames_registered
    row["frames_in_range"] = summary.input.get("frames_in_range")
    row["flowcam_timings_s"] = summary.timings_s
    row["flowcam_warnings"] = summary.warnings
    row["verdict"] = summary.overall
    written = summary.intrinsics_written or {}
    if written.get("fx"):  # in pixels of the written images: the video's (the benchmark's own frames)
        row["focal_rel_error"] = written["fx"] / seq["K"][0] - 1
    row["eval"] = trajeval(seq["seq_dir"], out)
    model = out / "sparse" / "0"
    if model.is_dir():
        row["stats"] = model_stats(model)
    return row


# ----------------------------------------------------------------------------------------------
# Tables and verdicts
# ----------------------------------------------------------------------------------------------


def fmt(value, spec: str) -> str:
    return "-" if value is None or (isinstance(value, float) and not math.isfinite(value)) else format(value, spec)


def row_cells(seq: dict, row: dict) -> list[str]:
    if row.get("skipped"):
        return [row["label"], "skipped", "", "", "", "", "", "", "", ""]
    ev = row.get("eval") or {}
    reg = row.get("est_registered")
    reg_cell = f"{reg if reg is not None else '-'}/{seq['n_frames']}"
    scored = f"{ev['registered']}/{seq['n_gt']}" if "registered" in ev else "-"
    kf = str(row["keyframes"]) if row.get("keyframes") is not None else "-"
    usable = "error" not in ev and "error" not in row
    note = []
    if "error" in row:
        note.append(row["error"].splitlines()[0][:70])
    elif "error" in ev:
        note.append(ev["error"])
    if seq["static"] and usable:
        stats = row.get("stats") or {}
        note.append(f"static, ATE ill-posed: rot err {fmt(ev.get('rot_err_deg_mean'), '.2f')} deg, "
                    f"est rot spread {fmt(stats.get('est_rot_spread_deg'), '.2f')} deg")
    if row["kind"] == "colmap" and "colmap" in row and row["colmap"]["registered"] < 3:
        note.append(f"COLMAP registered {row['colmap']['registered']} images ({row['colmap']['models']} models)")
    if row["kind"] == "colmap" and row.get("colmap", {}).get("models", 0) > 1:
        note.append(f"{row['colmap']['models']} models {row['colmap']['models_registered']}")
    if row.get("runs"):
        ates = row["runs"]["ate_pct_path"]
        note.append(f"median of {row['runs']['count']} runs, ATE {min(ates):.3f}-{max(ates):.3f}")
    if row.get("focal_rel_error") is not None and not row["settings"].get("known"):
        note.append(f"focal {100 * row['focal_rel_error']:+.1f} %")
    if row.get("verdict"):
        note.append(f"verdict {row['verdict']}")
    return [row["label"], reg_cell, scored, kf,
            fmt(ev.get("ate_pct_path"), ".3f") if usable else "-",
            fmt(ev.get("rpe_rot_deg_mean"), ".3f") if usable else "-",
            fmt(ev.get("paper_ate_20"), ".4f") if usable else "-",
            fmt(row.get("wall_s"), ".1f"), fmt(row.get("peak_mb"), ".0f"), "; ".join(note)]


HEADER = ["method", "registered", "scored", "kf", "ATE %path", "RPE rot deg", "paper_ate_20", "wall s",
          "peak MB", "note"]
RIGHT = {1, 2, 3, 4, 5, 6, 7, 8}


def table(seq: dict, rows: list[dict]) -> str:
    body = [row_cells(seq, r) for r in rows]
    widths = [max(len(HEADER[i]), *(len(c[i]) for c in body)) for i in range(len(HEADER))]
    lines = []
    for cells in [HEADER, *body]:
        lines.append("  ".join(c.rjust(widths[i]) if i in RIGHT else c.ljust(widths[i])
                               for i, c in enumerate(cells)).rstrip())
        if cells is HEADER:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def ok(row: dict | None) -> bool:
    return bool(row) and not row.get("skipped") and "error" not in row


def ran(row: dict | None) -> bool:
    return bool(row) and not row.get("skipped")


def verdicts(seq: dict, rows: dict[str, dict]) -> dict[str, dict]:
    """Per target: {'pass': True/False/None (not applicable or not run), 'text': ...}."""
    out = {}
    # every flowcam run that was attempted; a failed run fails the targets
    flow_keys = [k for k, _, kind, _ in METHODS if kind == "flowcam" and ran(rows.get(k))]

    def short(k):
        return rows[k]["label"].replace("flowcam ", "")

    # 1. every frame registered: the stride-1 run writes every frame
    s1 = rows.get("flowcam_ba_K_s1")
    if ok(s1):
        ev = s1.get("eval") or {}
        written, scored = s1.get("est_registered") or 0, ev.get("registered", 0)
        passed = written == seq["n_frames"] and scored == seq["n_gt"]
        text = f"stride 1 wrote {written}/{seq['n_frames']} frames, {scored}/{seq['n_gt']} scored against GT"
        dyn = [f"{short(k)} {rows[k].get('keyframes')}" for k in flow_keys if k != "flowcam_ba_K_s1" and ok(rows[k])]
        if dyn:
            text += f" (dynamic keyframes: {', '.join(dyn)})"
        out["registered"] = {"pass": passed, "text": text}
    elif ran(s1):
        out["registered"] = {"pass": False, "text": "stride-1 flowcam run failed"}
    else:
        out["registered"] = {"pass": None, "text": "stride-1 flowcam run not available"}

    # 2. ATE at most the better COLMAP mapper's with K (where it registers >= 90 %); ingp_fox within 2x
    candidates = [rows.get(k) for k in ("colmap_K", "colmap_global_K")]
    usable = [r for r in candidates if ok(r) and (r.get("est_registered") or 0) >= 0.9 * seq["n_frames"]
              and "ate_pct_path" in (r.get("eval") or {})]
    limit = 2.0 if seq["name"].startswith("ingp_fox") else 1.0
    flow_K = [k for k in flow_keys if rows[k]["settings"].get("known") and rows[k]["settings"].get("refine") == "ba"]
    if seq["static"]:
        out["ate"] = {"pass": None, "text": "n/a: static sequence (Sim(3) alignment ill-posed)"}
    elif not usable:
        out["ate"] = {"pass": None, "text": "n/a: no COLMAP mapper with K registered >= 90 %"}
    elif not flow_K:
        out["ate"] = {"pass": None, "text": "n/a: no flowcam run"}
    else:
        best = min(usable, key=lambda r: r["eval"]["ate_pct_path"])
        ref = best["eval"]["ate_pct_path"]
        parts, passes = [], []
        for k in flow_K:
            ate = (rows[k].get("eval") or {}).get("ate_pct_path") if ok(rows[k]) else None
            ratio = ate / ref if ate is not None and ref > 0 else None
            good = ratio is not None and ratio <= limit
            passes.append(good)
            parts.append(f"{short(k)} {fmt(ratio, '.2f')}x {'ok' if good else 'FAIL'}" if ok(rows[k])
                         else f"{short(k)} failed")
        out["ate"] = {"pass": all(passes), "text": f"vs {best['label']} {ref:.3f} % (limit {limit:g}x): " + ", ".join(parts),
                      "per_method": dict(zip(flow_K, passes))}

    # 3. focal length within 3 % without K
    noK = rows.get("flowcam_ba_noK")
    if seq["static"] or not ran(noK):
        out["focal"] = {"pass": None, "text": "n/a"}
    elif not ok(noK) or noK.get("focal_rel_error") is None:
        out["focal"] = {"pass": False, "text": "flowcam unknown K failed"}
    else:
        errors = [e for e in (noK.get("runs") or {}).get("focal_rel_error", [noK["focal_rel_error"]]) if e is not None]
        worst = max(abs(e) for e in errors)
        out["focal"] = {"pass": worst <= 0.03, "text": "focal error " + ", ".join(f"{100 * e:+.1f} %" for e in errors)}

    # 4. time: at most a third of COLMAP incremental's, and below its global mapper's
    walls = {k: rows[k]["wall_s"] for k in ("colmap_K", "colmap_global_K") if ok(rows.get(k))}
    if not walls or not flow_K:
        out["faster"] = {"pass": None, "text": "n/a: COLMAP or flowcam not run"}
    else:
        parts, passes = [], []
        for k in flow_K:
            wall = rows[k]["wall_s"] if ok(rows[k]) else None
            good = wall is not None and wall <= walls.get("colmap_K", float("inf")) / 3 \
                and wall < walls.get("colmap_global_K", float("inf"))
            passes.append(good)
            parts.append(f"{short(k)} {fmt(wall, '.1f')} s" + (" ok" if good else " FAIL"))
        refs = ", ".join(f"{rows[k]['label']} {w:.1f} s" for k, w in walls.items())
        out["faster"] = {"pass": all(passes), "text": f"vs {refs}: " + ", ".join(parts),
                         "per_method": dict(zip(flow_K, passes))}
    return out


TARGETS = [("registered", "every frame registered"),
           ("ate", "ATE <= the better COLMAP mapper with K (fox: 2x)"),
           ("focal", "focal length within 3 % without K"),
           ("faster", "time <= 1/3 incremental COLMAP and < global")]


def mark(passed) -> str:
    return {True: "yes", False: "NO", None: "n/a"}[passed]


def overall(results: list[tuple[dict, dict, dict]]) -> str:
    """The verdicts over all sequences, with per-flowcam-run pass counts."""
    lines = ["", "verdicts over all sequences"]
    for key, text in TARGETS:
        judged = [(s["name"], v[key]["pass"]) for s, _, v in results if v[key]["pass"] is not None]
        failing = [n for n, p in judged if not p]
        skipped = [s["name"] for s, _, v in results if v[key]["pass"] is None]
        line = f"  {text + ':':<46} {sum(p for _, p in judged)}/{len(judged)} sequences pass"
        if failing:
            line += f"; failing: {', '.join(failing)}"
        if skipped:
            line += f"; n/a: {', '.join(skipped)}"
        lines.append(line)
        per = {}
        for _, rows, v in results:
            for k, p in v[key].get("per_method", {}).items():
                per.setdefault(rows[k]["label"].replace("flowcam ", ""), []).append(p)
        if per:
            lines.append("  " + " " * 47 + "per flowcam run: "
                         + ", ".join(f"{label} {sum(ps)}/{len(ps)}" for label, ps in per.items()))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------


def decode_video(path: Path, frames: list[Path], folder: Path) -> list[Path]:
    """The video's frames as PNGs named like `frames` (the k-th decoded frame is frames[k])."""
    from flowcam_cli import video

    folder.mkdir(parents=True, exist_ok=True)
    out = [folder / f"{f.stem}.png" for f in frames]
    if all(p.exists() and p.stat().st_mtime > path.stat().st_mtime for p in out):
        return out
    count = 0
    for frame in video.FrameSource(path).frames():
        if count == len(out):
            break
        video.write_image(out[count], frame.image)
        count += 1
    if count < len(out):
        raise SystemExit(f"{path} decoded to {count} frames, not {len(out)}")
    return out


def default_sequences() -> list[str]:
    shared = sorted(p.name for p in SHARED.iterdir() if (p / "gt_poses.txt").exists() and (p / "frames").is_dir())
    return shared + [f"synthetic_{k}" for k in SYNTHETIC_KINDS]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequences", nargs="+", metavar="NAME",
                        help="shared sequence names (NAME@N: its every N-th frame) and/or synthetic kinds (forward, "
                             "orbit, pan, shake, handheld, curve, and handheld_rs: the stand-in with a rolling "
                             "shutter; 'synthetic_' prefix optional). Default: all shared + every synthetic kind but "
                             "handheld_rs")
    parser.add_argument("--colmap-size", type=int, default=640, help="long side of COLMAP's images (default 640)")
    parser.add_argument("--skip-colmap", action="store_true")
    parser.add_argument("--colmap-mappers", nargs="+", default=["incremental", "global"],
                        choices=["incremental", "global"], help="which COLMAP mappers to run (default both)")
    parser.add_argument("--skip-flowcam", action="store_true")
    parser.add_argument("--methods", nargs="+", metavar="KEY", choices=[m[0] for m in METHODS],
                        help="run only these rows (default all): " + ", ".join(m[0] for m in METHODS))
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write all rows as JSON")
    parser.add_argument("--work", type=Path, metavar="DIR", help="scratch folder (kept); default a temporary one")
    parser.add_argument("--flowcam-args", default="", metavar='"..."', help="extra args for every flowcam run, e.g. --flowcam-args \"--resolution 256\" "
                             "(a single option without a value: --flowcam-args=--text)")
    parser.add_argument("--input", choices=["frames", "video"], default="frames",
                        help="what both tools read: the sequence's frames (default) or an mp4v video encoded "
                             "from them (lossy; COLMAP reads its decoded frames)")
    parser.add_argument("--_colmap-child", dest="colmap_child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.colmap_child:
        return colmap_child(args.colmap_child)

    if not SHARED.is_dir() or not TRAJEVAL.exists():
        raise SystemExit(f"needs the shared test data and referee: {SHARED} and {TRAJEVAL} (a checkout beside "
                         "../shared); not found")
    names = args.sequences or default_sequences()
    for name in names:  # fail before hours of runs, not in the middle
        kind = name[len("synthetic_"):] if name.startswith("synthetic_") else name
        if not (SHARED / name / "gt_poses.txt").exists() and kind not in (*SYNTHETIC_KINDS, *SYNTHETIC_VARIANTS,
                                                                           "static"):
            raise SystemExit(f"unknown sequence {name!r}: not in {SHARED} and not a synthetic kind "
                             f"({', '.join((*SYNTHETIC_KINDS, *SYNTHETIC_VARIANTS))}, optionally prefixed 'synthetic_')")
    extra = shlex.split(args.flowcam_args)
    temp = None
    if args.work:
        work = args.work.resolve()
        work.mkdir(parents=True, exist_ok=True)
    else:
        temp = tempfile.TemporaryDirectory(prefix="compare_colmap_")
        work = Path(temp.name)
    log(f"scratch folder: {work}")

    all_rows, results = [], []
    try:
        for name in names:
            seq = prepare_sequence(name, work, args.input)
            rows = {}
            for key, label, kind, settings in METHODS:
                row = {"sequence": seq["name"], "method": key, "label": label, "kind": kind, "settings": settings}
                if ((kind == "colmap" and args.skip_colmap) or (kind == "flowcam" and args.skip_flowcam)
                        or (args.methods and key not in args.methods)):
                    row["skipped"] = True
                    rows[key] = row
                    continue
                log(f"[{seq['name']}] {label} ...")
                run_dir = work / "runs" / seq["name"]
                if kind == "colmap":
                    if settings["mapper"] not in args.colmap_mappers:
                        row["skipped"] = True
                        rows[key] = row
                        continue
                    row.update(run_colmap(seq, settings["known"], args.colmap_size, run_dir / key, settings["mapper"]))
                else:
                    row.update(run_flowcam(seq, settings, extra, run_dir / key))
                ev = row.get("eval") or {}
                log(f"[{seq['name']}] {label}: rc {row['rc']}, {row['wall_s']:.1f} s, {row['peak_mb']:.0f} MB, "
                    f"registered {row.get('est_registered')}, ATE {fmt(ev.get('ate_pct_path'), '.3f')} % path"
                    + (f"  ({row['error'].splitlines()[0]})" if "error" in row else ""))
                rows[key] = row
            verdict = verdicts(seq, rows)
            results.append((seq, rows, verdict))
            all_rows += [{**r, "n_frames": seq["n_frames"], "n_gt": seq["n_gt"]} for r in rows.values()]

            title = (f"{seq['name']}: {seq['n_frames']} frames ({seq['n_gt']} with GT), {seq['size'][0]}x{seq['size'][1]}"
                     f" @ {seq['fps']:g} fps; COLMAP at long side {args.colmap_size}")
            if seq["notes"]:
                title += f"  [{'; '.join(seq['notes'])}]"
            print(f"\n{title}\n{table(seq, list(rows.values()))}")
            for key, text in TARGETS:
                print(f"  {text + ':':<46} {mark(verdict[key]['pass']):<4} {verdict[key]['text']}")
            sys.stdout.flush()

        print(overall(results))

        if args.json:
            payload = {"colmap_size": args.colmap_size, "flowcam_args": extra, "input": args.input, "rows": all_rows,
                       "verdicts": {s["name"]: v for s, _, v in results}}
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(payload, indent=2, default=str))
            log(f"rows written to {args.json}")
    finally:
        if temp is not None:
            temp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
