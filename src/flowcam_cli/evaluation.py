"""Score an estimated camera trajectory against ground truth (numpy, float64).

The numbers agree with the project's referee (``../shared/tools/trajeval.py``) to rounding.
A trajectory is ``{source frame number: world_from_cam (4, 4)}`` (camera-to-world, OpenCV
axes); estimate and ground truth are matched by frame number and taken in frame order.

Metrics (GT units unless stated):

- ``ate_rmse``: RMSE of camera centres after the Sim(3) (Umeyama) alignment of the estimated
  centres onto the GT centres; ``sim3_scale`` is that alignment's scale.
- ``ate_pct_path``: ``ate_rmse`` in percent of the GT path length, which runs over all GT
  frames (``gt_path_length``), not only the matched ones.
- ``rot_err_deg_mean``: mean orientation error after the best global rotation of the
  orientations alone (centres leave the roll about a straight path undetermined).
- ``rpe_rot_deg_mean``: mean rotation error of the relative motion between consecutive
  matched frames; ``rpe_tdir_deg_median``: median angle between the estimated and GT
  relative translation directions (scale-free; None when no frame moves).
- ``paper_ate``: the FlowCam paper's ATE (scipy-procrustes style: both centre sets centred,
  scaled to unit Frobenius norm, best orthogonal map; root of the mean squared coordinate
  difference); ``paper_ate_20``: the same per consecutive 20-frame clip, root of the mean over
  clips (None with fewer than 20 matched frames).
"""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from flowcam_cli.colmap import frame_index_from_name, read_world_from_cam
from flowcam_cli.errors import ConfigError, ExportError, InputError
from flowcam_cli.workspace import adopt, read_marker

# The keys of `evaluate_trajectory`'s result that the referee prints too (JSON-ready values).
METRIC_KEYS = ("frames", "registered", "ate_rmse", "ate_pct_path", "gt_path_length",
               "rot_err_deg_mean", "rpe_rot_deg_mean", "rpe_tdir_deg_median", "paper_ate",
               "paper_ate_20", "sim3_scale")

_FORMATS = ("accepted: a sequence folder (gt_poses.txt), a flowcam output folder (sparse/0 or "
            "trajectory_frames.tum), a COLMAP model folder (cameras and images as .bin or .txt, also "
            "under sparse/0 or sparse), a TUM file (index tx ty tz qx qy qz qw) or a KITTI file "
            "(12 numbers of a 3x4 camera-to-world matrix per line)")


# --------------------------------------------------------------------------------------------
# Readers


def _numeric_rows(path: Path) -> list[list[float]]:
    """Non-empty, non-comment lines of a text file as lists of floats."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read trajectory file {path}: {err}", hint=_FORMATS) from err
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            rows.append([float(v) for v in line.split()])
        except ValueError as err:
            raise InputError(f"{path}, line {number}: not a row of numbers: {line.strip()!r}",
                             hint=_FORMATS) from err
    if not rows:
        raise InputError(f"trajectory file {path} holds no poses", hint=_FORMATS)
    return rows


def _rows_of_width(path: Path, rows: list[list[float]], width: int, name: str) -> np.ndarray:
    """The rows as an array, all of `width` numbers (the format called `name`) or InputError."""
    bad = next((i for i, row in enumerate(rows) if len(row) != width), None)
    if bad is not None:
        raise InputError(f"{path}: pose {bad} has {len(rows[bad])} numbers, a {name} file has "
                         f"{width} per line", hint=_FORMATS)
    return np.array(rows, dtype=np.float64)


def _rotation_from_quat_xyzw(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Numpy in the referee's arithmetic: `geometry.rotation_from_quat_xyzw` differs in the last
    bit, which the arccos of an angle near zero turns into ~1e-6 degrees."""
    q = np.array([qw, qx, qy, qz])
    norm = np.linalg.norm(q)
    if not norm > 0:
        raise InputError("a quaternion of zero norm has no rotation")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_tum(path: str | Path) -> dict[int, np.ndarray]:
    """TUM file (``index tx ty tz qx qy qz qw``, camera-to-world) -> {round(index): (4, 4)}."""
    return _tum_from_rows(Path(path), _numeric_rows(Path(path)))


def _tum_from_rows(path: Path, rows: list[list[float]]) -> dict[int, np.ndarray]:
    world_from_cam = {}
    for i, row in enumerate(_rows_of_width(path, rows, 8, "TUM")):
        matrix = np.eye(4)
        try:
            matrix[:3, :3] = _rotation_from_quat_xyzw(*row[4:8])
        except InputError as err:
            raise InputError(f"{path}, pose {i}: {err}", hint=_FORMATS) from err
        matrix[:3, 3] = row[1:4]
        world_from_cam[int(round(row[0]))] = matrix
    return world_from_cam


def read_kitti(path: str | Path) -> dict[int, np.ndarray]:
    """KITTI poses file (12 numbers per line: row-major 3x4 camera-to-world) -> {line: (4, 4)}."""
    return _kitti_from_rows(Path(path), _numeric_rows(Path(path)))


def _kitti_from_rows(path: Path, rows: list[list[float]]) -> dict[int, np.ndarray]:
    table = _rows_of_width(path, rows, 12, "KITTI")
    world_from_cam = np.tile(np.eye(4), (len(table), 1, 1))
    world_from_cam[:, :3, :] = table.reshape(-1, 3, 4)
    return dict(enumerate(world_from_cam))


def _colmap_model_dir(folder: Path) -> Path | None:
    for candidate in (folder, folder / "sparse" / "0", folder / "sparse"):
        if any((candidate / f"images.{ext}").is_file() for ext in ("bin", "txt")):
            return candidate
    return None


def result_frame_numbers(folder: Path) -> dict[str, int] | None:
    """Image name → frame number of a flowcam result's images, as the referee
    (../shared/tools/trajeval.py) numbers them: the last number in each name. Only where the names
    do not all carry a distinct number (an image folder's own file names need not) the source
    frame number from summary.json; None: no summary."""
    import json

    try:
        summary = json.loads((folder / "summary.json").read_text())
        frames = summary.get("frames") or {}  # --frames all: the frames registered beside the keyframes
        numbers = dict(zip(summary["images"], summary["keyframes"]["indices"])) | dict(
            zip(frames.get("images", []), frames.get("indices", [])))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    try:
        by_name = {name: frame_index_from_name(name) for name in numbers}
    except InputError:  # a name without a number
        return numbers
    return by_name if len(set(by_name.values())) == len(by_name) else numbers


def estimated_frame_count(path: str | Path) -> int | None:
    """How many frames an estimate holds, registered or not (None when it cannot tell)."""
    import json

    path = Path(path)
    if path.is_dir():
        try:
            summary = json.loads((path / "summary.json").read_text())
            return int(summary["frames_total"]) + int((summary.get("frames") or {}).get("requested", 0))
        except (OSError, ValueError, KeyError, TypeError):
            pass
        model_dir = _colmap_model_dir(path)
        if model_dir is not None:
            from flowcam_cli.colmap import count_images

            return count_images(model_dir)
        return None
    try:
        return len(_numeric_rows(path))
    except InputError:
        return None


def read_trajectory(path: str | Path) -> dict[int, np.ndarray]:
    """Any accepted trajectory source -> {source frame number: world_from_cam (4, 4)}.

    Folders: a sequence folder (``gt_poses.txt``), then a COLMAP model found in the folder,
    ``sparse/0`` or ``sparse`` (so our output folder prefers ``sparse/0``; a flowcam result's
    images numbered by `result_frame_numbers`), then ``trajectory_frames.tum``. Files: TUM (8 columns)
    or KITTI (12 columns), told apart by content.
    """
    path = Path(path)
    if path.is_dir():
        if (path / "gt_poses.txt").is_file():
            return read_tum(path / "gt_poses.txt")
        model_dir = _colmap_model_dir(path)
        if model_dir is not None:
            return read_world_from_cam(model_dir, result_frame_numbers(path))
        for name in ("trajectory_frames.tum", "trajectory.tum"):  # the second: older flowcam results
            if (path / name).is_file():
                return read_tum(path / name)
        raise InputError(f"{path} holds no trajectory I can read", hint=_FORMATS)
    if not path.is_file():
        raise InputError(f"trajectory {path} does not exist", hint=_FORMATS)
    rows = _numeric_rows(path)
    widths = {len(row) for row in rows}
    if widths == {8}:
        return _tum_from_rows(path, rows)
    if widths == {12}:
        return _kitti_from_rows(path, rows)
    raise InputError(f"{path} has lines of {sorted(widths)} numbers, neither TUM (8) nor "
                     f"KITTI (12)", hint=_FORMATS)


# --------------------------------------------------------------------------------------------
# Metrics


def _umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """dst ~ s R src + t, least squares, no reflection (Umeyama 1991); s = 1 if src is static."""
    mean_src, mean_dst = src.mean(0), dst.mean(0)
    src_c, dst_c = src - mean_src, dst - mean_dst
    u, sv, vt = np.linalg.svd(dst_c.T @ src_c / len(src))
    fix = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        fix[2] = -1
    rot = u @ np.diag(fix) @ vt
    var_src = (src_c**2).sum() / len(src)
    scale = float((sv * fix).sum() / var_src) if var_src > 0 else 1.0
    return scale, rot, mean_dst - scale * rot @ mean_src


def rotation_angle_deg(rotation: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees of (..., 3, 3), by the trace (the referee's definition)."""
    cos = (np.trace(rotation, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def _procrustes_disparity(est: np.ndarray, ref: np.ndarray) -> float:
    """scipy.spatial.procrustes: centre both, scale to unit norm, best orthogonal map."""
    ref_n = ref - ref.mean(0)
    est_n = est - est.mean(0)
    ref_n = ref_n / (np.linalg.norm(ref_n) or 1)
    est_n = est_n / (np.linalg.norm(est_n) or 1)
    u, sv, vt = np.linalg.svd(est_n.T @ ref_n)
    return float(((ref_n - sv.sum() * est_n @ (u @ vt)) ** 2).sum())


def _paper_ate(est: np.ndarray, ref: np.ndarray, clip: int | None = None) -> float | None:
    n = len(est)
    clips = [(0, n)] if clip is None else [(i, i + clip) for i in range(0, n - clip + 1, clip)]
    per_clip = [_procrustes_disparity(est[i:j], ref[i:j]) / (3 * (j - i)) for i, j in clips]
    return float(np.sqrt(np.mean(per_clip))) if per_clip else None


def evaluate_trajectory(estimate: dict[int, np.ndarray], ground_truth: dict[int, np.ndarray], *,
                        n_frames: int | None = None) -> dict:
    """Score an estimate against ground truth; both {source frame number: world_from_cam}.

    n_frames is the sequence's frame count (reported as ``frames``; default: the number of GT
    frames). Returns the `METRIC_KEYS` (see the module docstring) plus ``matched_frames``
    (list), ``gt_centres`` and ``est_centres_aligned`` (matched, (n, 3), for plotting) and
    ``gt_from_est`` (the Sim(3) alignment, (4, 4)).
    """
    common = sorted(set(estimate) & set(ground_truth))
    if len(common) < 3:
        raise InputError(
            f"only {len(common)} frames are in both the estimate ({len(estimate)} frames) and "
            f"the ground truth ({len(ground_truth)} frames); scoring needs at least 3",
            hint="frames are matched by source frame number (the last number in an image "
                 "name, the first column of a TUM file)")
    est = np.stack([estimate[k] for k in common]).astype(np.float64)
    gt = np.stack([ground_truth[k] for k in common]).astype(np.float64)
    centres_est, centres_gt = est[:, :3, 3], gt[:, :3, 3]

    # 1. Sim(3) alignment of the centres and the ATE.
    scale, rot, trans = _umeyama(centres_est, centres_gt)
    aligned = scale * centres_est @ rot.T + trans
    ate = float(np.sqrt((np.linalg.norm(aligned - centres_gt, axis=1) ** 2).mean()))
    all_gt = np.stack([ground_truth[k][:3, 3] for k in sorted(ground_truth)])
    path_length = float(np.linalg.norm(np.diff(all_gt, axis=0), axis=1).sum())

    # Angles near 0 come through arccos, which turns rounding into ~1e-6 degrees; steps 2
    # and 3 use the referee's arithmetic so that such angles agree with it as well.
    # 2. Orientations after the best global rotation: the chordal mean of R_gt R_est^T.
    u, _, vt = np.linalg.svd((gt[:, :3, :3] @ np.swapaxes(est[:, :3, :3], -1, -2)).sum(0))
    rot_o = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    rot_err = rotation_angle_deg(np.swapaxes(rot_o @ est[:, :3, :3], -1, -2) @ gt[:, :3, :3])

    # 3. Relative motion between consecutive matched frames.
    step_est = np.linalg.inv(est[:-1]) @ est[1:]
    step_gt = np.linalg.inv(gt[:-1]) @ gt[1:]
    rpe_rot = rotation_angle_deg(np.swapaxes(step_est[:, :3, :3], -1, -2) @ step_gt[:, :3, :3])
    rpe_tdir = [
        float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))
        for a, b in zip(step_est[:, :3, 3], step_gt[:, :3, 3])
        if np.linalg.norm(a) > 1e-9 and np.linalg.norm(b) > 1e-9
    ]

    gt_from_est = np.eye(4)
    gt_from_est[:3, :3], gt_from_est[:3, 3] = scale * rot, trans
    return {
        "frames": len(ground_truth) if n_frames is None else int(n_frames),
        "registered": len(common),
        "ate_rmse": ate,
        "ate_pct_path": 100 * ate / path_length if path_length > 0 else None,
        "gt_path_length": path_length,
        "rot_err_deg_mean": float(rot_err.mean()),
        "rpe_rot_deg_mean": float(rpe_rot.mean()),
        "rpe_tdir_deg_median": float(np.median(rpe_tdir)) if rpe_tdir else None,
        "paper_ate": _paper_ate(centres_est, centres_gt),
        "paper_ate_20": _paper_ate(centres_est, centres_gt, clip=20),
        "sim3_scale": scale,
        "matched_frames": common,
        "gt_centres": centres_gt,
        "est_centres_aligned": aligned,
        "gt_from_est": gt_from_est,
    }


# --------------------------------------------------------------------------------------------
# Plot

_GT_COLOUR, _EST_COLOUR, _INK, _GRID = (180, 119, 31), (14, 127, 255), (40, 40, 40), (225, 225, 225)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _nice_step(span: float, target: int = 5) -> float:
    raw = span / target
    magnitude = 10 ** math.floor(math.log10(raw))
    return next(m * magnitude for m in (1, 2, 5, 10) if m * magnitude >= raw)


def _text(img, text, org, scale=0.5, thickness=1, anchor="left"):
    """Text whose vertical centre is at org[1], anchored left, centre or right at org[0]."""
    (w, h), _ = cv2.getTextSize(text, _FONT, scale, thickness)
    x = {"left": org[0], "centre": org[0] - w // 2, "right": org[0] - w}[anchor]
    cv2.putText(img, text, (int(x), int(org[1] + h // 2)), _FONT, scale, _INK, thickness,
                cv2.LINE_AA)


def _draw_panel(img, box, paths, labels, name):
    """One equal-aspect 2D view in box = (x0, y0, width, height) of the image; paths is a list
    of ((n, 2) coordinates, colour)."""
    x0, y0, width, height = box
    points = np.concatenate([xy for xy, _ in paths])
    lo, hi = points.min(0), points.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.08
    if not half > 0:
        half = 1.0
    scale = min(width, height) / (2 * half)

    def to_px(xy):
        return np.stack([x0 + width / 2 + (xy[:, 0] - centre[0]) * scale,
                         y0 + height / 2 - (xy[:, 1] - centre[1]) * scale], -1)

    # 1. Grid, ticks and tick labels (the same step on both axes).
    view_lo = centre - np.array([width, height]) / 2 / scale
    view_hi = centre + np.array([width, height]) / 2 / scale
    step = _nice_step(2 * half)
    decimals = max(0, -math.floor(math.log10(step)))
    for axis in (0, 1):
        for v in np.arange(math.ceil(view_lo[axis] / step), math.floor(view_hi[axis] / step) + 1):
            value = v * step
            xy = np.array([[value, centre[1]]]) if axis == 0 else np.array([[centre[0], value]])
            p = to_px(xy)[0]
            label = f"{value:.{decimals}f}"
            if axis == 0:
                cv2.line(img, (int(p[0]), y0), (int(p[0]), y0 + height), _GRID, 1)
                _text(img, label, (p[0], y0 + height + 12), 0.4, anchor="centre")
            else:
                cv2.line(img, (x0, int(p[1])), (x0 + width, int(p[1])), _GRID, 1)
                _text(img, label, (x0 - 6, p[1]), 0.4, anchor="right")
    cv2.rectangle(img, (x0, y0), (x0 + width, y0 + height), _INK, 1)
    # 2. Trajectories and start markers.
    for xy, colour in paths:
        px = np.round(to_px(xy)).astype(np.int32)
        cv2.polylines(img, [px[:, None]], False, colour, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(c) for c in px[0]), 7, colour, -1, cv2.LINE_AA)
        cv2.circle(img, tuple(int(c) for c in px[0]), 7, _INK, 1, cv2.LINE_AA)
    # 3. Axis labels and the panel's name.
    _text(img, labels[0], (x0 + width / 2, y0 + height + 34), 0.5, anchor="centre")
    _text(img, labels[1], (x0, y0 - 12), 0.5)
    _text(img, name, (x0 + width, y0 - 12), 0.55, anchor="right")


def plot_trajectories(gt_centres: np.ndarray, est_centres_aligned: np.ndarray | None, path: str | Path,
                      title: str = "camera trajectory", unit: str = "GT units",
                      labels: tuple[str, str] = ("ground truth", "estimate (Sim(3)-aligned)")) -> None:
    """Write a PNG with two equal-aspect views of the GT and the aligned estimated centres
    (or of one trajectory alone, when `est_centres_aligned` is None: `labels[0]` names it).

    Views are in the first trajectory's principal axes (PC1 most variance, oriented along the
    travel): top view PC1 vs PC2 and side view PC1 vs PC3 (least variance). Centres are (n, 3)
    and (m, 3) in GT units; unit labels the axes.
    """
    gt = np.asarray(gt_centres, dtype=np.float64).reshape(-1, 3)
    est = None if est_centres_aligned is None else np.asarray(est_centres_aligned, np.float64).reshape(-1, 3)
    if len(gt) == 0 or (est is not None and len(est) == 0):
        raise InputError("plot_trajectories needs at least one centre on each side")
    # 1. Principal axes, right-handed, PC1 pointing from the first to the last centre.
    mean = gt.mean(0)
    axes = np.linalg.svd(gt - mean, full_matrices=len(gt) < 3)[2] if len(gt) > 1 else np.eye(3)  # never an (n, n) U
    if (gt[-1] - gt[0]) @ axes[0] < 0:
        axes[0] = -axes[0]
    axes[2] = np.cross(axes[0], axes[1])
    gt_pc = (gt - mean) @ axes.T
    est_pc = None if est is None else (est - mean) @ axes.T

    # 2. Canvas: title, legend, two panels side by side.
    img = np.full((660, 1300, 3), 255, np.uint8)
    _text(img, title, (650, 24), 0.7, anchor="centre", thickness=2)
    legend = [(labels[0], _GT_COLOUR)] + ([] if est is None else [(labels[1], _EST_COLOUR)])
    for i, (label, colour) in enumerate(legend):
        x = 420 + 300 * i
        cv2.line(img, (x, 58), (x + 36, 58), colour, 3, cv2.LINE_AA)
        _text(img, label, (x + 44, 58))
    cv2.circle(img, (1080, 58), 7, (170, 170, 170), -1, cv2.LINE_AA)
    cv2.circle(img, (1080, 58), 7, _INK, 1, cv2.LINE_AA)
    _text(img, "start", (1094, 58))
    for i, (name, second) in enumerate((("top view", 1), ("side view", 2))):
        axis_labels = (f"PC1 [{unit}]", f"PC{second + 1} [{unit}]")
        paths = [(gt_pc[:, [0, second]], _GT_COLOUR)]
        if est_pc is not None:
            paths.append((est_pc[:, [0, second]], _EST_COLOUR))
        _draw_panel(img, (90 + 640 * i, 110, 540, 480), paths, axis_labels, name)

    ok, png = cv2.imencode(".png", img)
    try:
        if not ok:
            raise OSError("PNG encoding failed")
        Path(path).write_bytes(_signed_png(png.tobytes()))
    except OSError as err:
        raise ExportError(f"cannot write the trajectory plot {path}: {err}") from err


PNG_SOFTWARE = b"flowcam-cli"  # the plots' tEXt "Software" entry: how `plot_written_by_flowcam` knows its own


def _signed_png(png: bytes) -> bytes:
    """The PNG with a tEXt chunk `Software: flowcam-cli` right after its header chunk."""
    data = b"Software\0" + PNG_SOFTWARE
    chunk = struct.pack(">I", len(data)) + b"tEXt" + data + struct.pack(">I", zlib.crc32(b"tEXt" + data))
    header_end = 8 + 8 + 13 + 4  # the signature, then IHDR: length and type, 13 bytes, its CRC
    return png[:header_end] + chunk + png[header_end:]


def plot_written_by_flowcam(path: str | Path) -> bool:
    """Whether the file at `path` is a plot flowcam wrote (a PNG whose text chunks before the image
    data say `Software: flowcam-cli`)."""
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return False
    if not head.startswith(b"\x89PNG\r\n\x1a\n"):
        return False
    at = 8
    while at + 8 <= len(head):
        length, kind = struct.unpack(">I4s", head[at:at + 8])
        if kind == b"IDAT":
            return False
        if kind == b"tEXt" and head[at + 8:at + 8 + length] == b"Software\0" + PNG_SOFTWARE:
            return True
        at += 12 + length
    return False


def plot_path(pred: Path, plot: Path | None) -> Path:
    """Where `flowcam eval` writes its plot, never over a file flowcam did not write: `plot` as
    given (refused if it holds such a file), or by default eval.png in PRED's folder (PRED_eval.png
    beside a file), else the first of eval-2.png, eval-3.png, ... that is free or flowcam's."""
    if plot is not None:
        if Path(plot).exists() and not plot_written_by_flowcam(plot):
            raise ConfigError(f"--plot {plot} exists and was not written by flowcam: flowcam never writes over it",
                              "choose another --plot path, or --no-plot")
        return Path(plot)
    pred = Path(pred)
    folder, stem = (pred, "eval") if pred.is_dir() else (pred.parent, f"{pred.stem}_eval")
    for n in range(1, 1000):
        path = folder / (f"{stem}.png" if n == 1 else f"{stem}-{n}.png")
        if not path.exists() or plot_written_by_flowcam(path):
            return path
    raise ConfigError(f"no free name for the plot in {folder}", "give --plot PATH, or --no-plot")


def claim_plot(path: Path) -> None:
    """Record the plot about to be written at `path` as flowcam's in the marker of the flowcam
    result folder it lies in, if any (so that an `--overwrite` of that result replaces it and
    does not keep it as a file of the user's)."""
    path = Path(path).resolve()
    for folder in path.parents:
        if read_marker(folder) is not None:
            adopt(folder, path.relative_to(folder).parts[0])
            return
