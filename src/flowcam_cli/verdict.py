"""The verdicts on a result — "good", "weak" or "failed" — one for the poses and one for the
depth, and the checks behind them.

The poses' checks compare one figure of the reconstruction with a stated bound (the constants
below): the last adjustment's convergence, the reprojection error, the share of outliers, the
focal length's plausibility and determinacy, how well every keyframe is seen and joined to the
next, whether the video came apart, whether the poses were adjusted at all. `failed` stops the
run with its reasons; `weak` warns with them. Whether the network's own poses, depth and focal
sweep agree with the result is a note about the network: it lowers neither verdict (a network unsuited to a video says nothing about poses the
global mapper found without it). The depth's verdict follows the poses' (its maps are made from
those cameras), how much of it multi-view geometry measured and how much of that it is confident
about and, for the rest, whether the network's depth describes the scene (`assess_depth`).

The bounds were set on the sequences benchmarks/README.md reports ("The verdicts"), where a
`good` run is within 2x of the better COLMAP mapper's ATE.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from . import colmap

MIN_FRAME_OBSERVATIONS = 10  # a keyframe seen by fewer point tracks counts as not registered

MAX_RMS_PX = (1.5, 2.0)  # reprojection RMS after outlier removal: above the first weak, the second failed
MAX_OUTLIER_SHARE = (0.15, 0.35)
MIN_COVISIBLE = (20, 5)  # 3D points seen across a cut between keyframes: below the first weak, the second failed
FOV_RANGE_DEG = (8.0, 150.0)  # a horizontal field of view outside it is not a camera's
MAX_FOCAL_CHANGE = 0.3  # bundle adjustment moving the network's focal estimate further: a note on the sweep
MAX_FOCAL_STD_PCT = 2.0  # an estimated focal length more uncertain than this (1 sigma, %) is weakly determined
MAX_NETWORK_DISAGREEMENT_DEG = 3.0  # median relative-rotation gap between the network and the result


def _rotation_gap_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Median angle between the consecutive relative rotations of two trajectories."""
    from .evaluation import rotation_angle_deg

    rel_a = np.einsum("nji,njk->nik", a[:-1, :3, :3], a[1:, :3, :3])
    rel_b = np.einsum("nji,njk->nik", b[:-1, :3, :3], b[1:, :3, :3])
    angles = rotation_angle_deg(np.einsum("nji,njk->nik", rel_a, rel_b))
    return float(np.median(angles)) if len(angles) else 0.0


def network_depth_agreement(rec, depth: np.ndarray, size: tuple[int, int]) -> float:
    """How well the network's depth maps agree with the refined points: per keyframe, after one
    scale (the median ratio), the share of its points whose depth the map gives within 25 %;
    the median over keyframes."""
    from .depth import point_scale

    shares = []
    for (xy, z), d in zip(colmap.point_observations(rec, len(depth)), depth):
        if len(z) < 10:
            continue
        hd, wd = d.shape
        col = np.clip((xy[:, 0] * wd / size[0]).astype(int), 0, wd - 1)
        row = np.clip((xy[:, 1] * hd / size[1]).astype(int), 0, hd - 1)
        z_map = d[row, col] * point_scale(d, xy, z, size)
        ok = (z_map > 0) & (z > 0)
        if ok.sum() >= 10:
            shares.append(float((np.abs(z_map[ok] / z[ok] - 1) < 0.25).mean()))
    return float(np.median(shares)) if shares else float("nan")


MIN_DEPTH_AGREEMENT = 0.35  # below it, the network's depth maps do not describe the scene
MIN_MEASURED_SHARE = 0.6  # of the depth maps' pixels measured by multi-view geometry: below it the network's share counts
MIN_CONFIDENT_SHARE = 0.1  # of the dense depth's pixels confident (a small predicted error): below it, as if unmeasured

@dataclass
class Verdict:
    """A verdict: `overall` ("good", "weak", "failed"), the checks that fired (each {"level",
    "reason"}), `notes` that lower nothing (about the network), the result's field of view and
    reprojection RMS; `measured`: the figures the checks computed (outlier share, fewest points
    across a cut, the network's disagreement)."""

    overall: str
    checks: list[dict] = field(default_factory=list)
    fov_deg: float = float("nan")
    rms_px: float = float("nan")
    measured: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def reasons(self, level: str) -> list[str]:
        return [c["reason"] for c in self.checks if c["level"] == level]

    def to_dict(self) -> dict:
        """As summary.json holds it (the measured figures stand beside the reconstruction's; a
        figure not measured is left out)."""
        return {k: v for k, v in asdict(self).items()
                if k != "measured" and not (isinstance(v, float) and not np.isfinite(v))}

    @staticmethod
    def from_dict(record: dict | None) -> Verdict | None:
        if record is None:
            return None
        return Verdict(record["overall"], list(record.get("checks", [])), record.get("fov_deg", float("nan")),
                       record.get("rms_px", float("nan")), notes=list(record.get("notes", [])))


def assess(stats: dict, rec, world_from_cam: np.ndarray, intrinsics: np.ndarray, feed_forward: np.ndarray,
           size: tuple[int, int], *, focal_prior: float | None, indices: list[int], weak: list[int],
           static: bool, depth: np.ndarray | None = None, pieces: list[list[int]] | None = None) -> Verdict:
    """The verdict on a reconstruction: "good", "weak" (it warns and names what) or "failed" (the
    run stops with the reason), from the adjustment's convergence, the reprojection error and
    the share of observations removed as outliers, the focal length's plausibility, how well
    each keyframe is seen and joined to the next within its piece, whether the video came apart
    into pieces; whether the network's own poses, depth and focal sweep agree is a note. `stats`: the adjustment's figures
    (`adjustment.sparse_model`'s, with "mode" and "focal_uncertainty"); what the checks measure
    on the way is in the verdict's `measured`."""
    checks: list[tuple[str, str]] = []
    notes: list[str] = []
    measured: dict = {}
    frames = len(world_from_cam)
    runs = stats.get("bundle_adjustment") or []
    if stats.get("mode") == "ba" and runs and not runs[-1].get("converged"):
        checks.append(("weak", "the last bundle adjustment pass stopped before converging"))
    adjusted = stats.get("mode") == "ba"  # feed-forward poses (--refine none) are not failed for their error
    if not adjusted and not static:
        checks.append(("weak", "the poses are the network's feed-forward ones, not adjusted"
                               + (" (the adjustment failed)" if stats.get("mode") == "none (fallback)" else "")))
    rms = stats.get("rms_px", float("nan"))
    if np.isfinite(rms) and rms > MAX_RMS_PX[0]:
        checks.append(("failed" if rms > MAX_RMS_PX[1] and adjusted else "weak",
                       f"reprojection error {rms:.2f} px RMS after outlier removal"))
    before = stats.get("observations_before_outlier_removal")
    if before:
        share = stats.get("outliers_removed", 0) / before
        measured["outlier_share"] = share
        if share > MAX_OUTLIER_SHARE[0]:
            checks.append(("failed" if share > MAX_OUTLIER_SHARE[1] and adjusted else "weak",
                           f"{100 * share:.0f} % of the observations were removed as outliers"))
    fov = float(np.degrees(2 * np.arctan(size[0] / 2 / intrinsics[0, 0])))
    if not FOV_RANGE_DEG[0] <= fov <= FOV_RANGE_DEG[1]:
        checks.append(("failed", f"the focal length gives a {fov:.0f}° field of view: not a plausible camera"))
    elif focal_prior is not None and abs(intrinsics[0, 0] / focal_prior - 1) > MAX_FOCAL_CHANGE:
        notes.append(f"bundle adjustment moved the focal length {100 * (intrinsics[0, 0] / focal_prior - 1):+.0f} % from "
                     "the network's focal sweep: that sweep is unreliable on this video (the verdict checks the "
                     "adjusted focal length itself)")
    spread = (stats.get("focal_uncertainty") or {}).get("focal_std_pct") if focal_prior is not None else None
    if spread is not None and spread > MAX_FOCAL_STD_PCT:
        checks.append(("weak", f"the video's motion determines the focal length only to ±{spread:.1f} % (1 sigma, a "
                               "lower bound; forward motion with little turning hardly constrains it): give --fov or "
                               "--focal if you know it"))
    if weak:
        checks.append(("weak", f"{len(weak)} keyframe(s) seen by fewer than {MIN_FRAME_OBSERVATIONS} tracks: "
                               f"{[indices[i] for i in weak][:8]}"))
    pieces = pieces or [list(range(frames))]
    if len(pieces) > 1:
        checks.append(("weak", f"the video came apart into {len(pieces)} separate models (sparse/0 … "
                               f"sparse/{len(pieces) - 1}); sparse/0 holds {len(pieces[0])} of {frames} keyframes"))
    if not static and frames > 1:
        cuts = [(int(n), piece[k], piece[k + 1]) for piece in pieces
                for k, n in enumerate(colmap.spanning_points(rec, piece))]
        if cuts:
            measured["spanning_points_min"] = min(n for n, _, _ in cuts)
            thin = [c for c in cuts if c[0] < MIN_COVISIBLE[0]]
            if thin:
                fewest, a, b = min(thin)
                checks.append(("failed" if fewest < MIN_COVISIBLE[1] else "weak",
                               f"the video's two sides of {len(thin)} keyframe cut(s) share fewer than "
                               f"{MIN_COVISIBLE[0]} points (fewest: {fewest}, between {indices[a]} and {indices[b]}): "
                               "the parts may not fit together"))
        gap = _rotation_gap_deg(feed_forward, world_from_cam)
        measured["network_rotation_gap_deg"] = gap
        if depth is not None:
            agreement = network_depth_agreement(rec, depth, size)
            measured["network_depth_agreement"] = agreement
            if np.isfinite(agreement) and agreement < MIN_DEPTH_AGREEMENT:
                notes.append(f"the network's depth agrees with the refined points for only {100 * agreement:.0f} % "
                             "of them (within 25 %): its depth maps are unreliable here (a model unsuited to this "
                             "video, or an untrained checkpoint?)")
        if gap > MAX_NETWORK_DISAGREEMENT_DEG:
            notes.append(f"the network's feed-forward poses disagree with the result by {gap:.1f}° a keyframe pair: "
                         "a model unsuited to this video, or a damaged checkpoint?")
    overall = "failed" if any(level == "failed" for level, _ in checks) else ("weak" if checks else "good")
    return Verdict(overall, [{"level": level, "reason": reason} for level, reason in checks], fov, rms, measured,
                   notes)


def assess_depth(poses: Verdict, depth_stats: dict, agreement: float | None) -> Verdict:
    """The depth maps' verdict: no better than the poses' (the maps are triangulated with those
    cameras), and weak where the network's depth fills much of them and does not describe the
    scene: multi-view geometry measured less than MIN_MEASURED_SHARE of the pixels (or none:
    --depth-method network, a static camera), or predicts a small error (the dense depth's
    `confident_share`) for less than MIN_CONFIDENT_SHARE of them (too little parallax: a pan),
    while the network's depth agrees with the refined points for less than MIN_DEPTH_AGREEMENT
    of them (`agreement`; None: not compared)."""
    checks = [{"level": "weak", "reason": f"the poses are {poses.overall}"}] if poses.overall != "good" else []
    share = depth_stats.get("measured_share")
    confident = depth_stats.get("confident_share") if "confident_predicted_error" in depth_stats else None
    agreement = float("nan") if agreement is None else float(agreement)
    trusted = bool(np.isfinite(agreement) and agreement >= MIN_DEPTH_AGREEMENT)
    unsure = confident is not None and confident < MIN_CONFIDENT_SHARE
    if (share is None or share < MIN_MEASURED_SHARE or unsure) and not trusted:
        network = (f"agrees with the refined points for only {100 * agreement:.0f} % of them"
                   if np.isfinite(agreement) else "was not compared with the refined points")
        if share is None or share < MIN_MEASURED_SHARE:
            measured = ("no multi-view depth was measured" if share is None else
                        f"multi-view geometry measured {100 * share:.0f} % of the pixels")
            reason = f"{measured}; the rest is the network's depth, which {network}"
        else:
            error = 100 * depth_stats["confident_predicted_error"]
            reason = (f"multi-view geometry predicts a depth error under {error:.0f} % for only "
                      f"{100 * confident:.0f} % of the pixels (too little parallax, or too noisy a flow); the network's depth, "
                      f"which fills where it measured nothing, {network}")
        checks.append({"level": "weak", "reason": reason})
    overall = "failed" if poses.overall == "failed" else ("weak" if checks else "good")
    return Verdict(overall, checks, measured={"measured_share": share, "confident_share": confident,
                                              "network_depth_agreement": agreement})


def mapper_doubts(rec, usable: bool, frames: int) -> list[str]:
    """Why the adjusted global mapper's reconstruction `rec` may be wrong, so that `init="auto"`
    also tries the network's start: an unusable adjustment or weakly seen keyframes."""
    reasons = []
    if not usable:
        reasons.append("the adjustment was not usable")
    if (colmap.observation_counts(rec, frames) < MIN_FRAME_OBSERVATIONS).any():
        reasons.append("some keyframes are weakly constrained")
    return reasons


def camera_settled(stats: dict, usable: bool) -> bool:
    """Whether an adjustment (`stats`: its figures) took an unknown camera from the feature tracks
    alone, usable and determined within MAX_FOCAL_STD_PCT (1 sigma): then `init="auto"` needs no
    other start to check the camera COLMAP's global mapper estimated."""
    spread = (stats.get("focal_uncertainty") or {}).get("focal_std_pct")  # None: not worked out
    return bool(usable) and str(stats.get("focal_source", "")).startswith("feature tracks") and \
        spread is not None and spread <= MAX_FOCAL_STD_PCT
