"""The `flowcam` command line (the typer home): each command maps its flags to the options of the
command module it calls (`commands.poses`, ...), and reports the result. It is the only module
that prints or exits.

It is longer than the others because every flag's help text lives here, beside the flag.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import sys
import traceback
from pathlib import Path
from typing import Annotated, Optional

import typer

try:  # typer 0.23 and later carry their own copy of click
    from typer._click import exceptions as click_errors
except ImportError:  # older typer runs on click itself
    from click import exceptions as click_errors

from . import __version__
from .errors import SIGNALS, ConfigError, FlowcamError, Interrupted, install_signal_handlers, signal_name
from .progress import TerminalReporter

app = typer.Typer(
    name="flowcam",
    help="Camera poses, intrinsics and depth from ordinary video (FlowCam), written for COLMAP, "
    "NeRF and Gaussian-splatting tools. Run 'flowcam COMMAND --help' for a command's options.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain help: brackets stay brackets, lines wrap at the terminal's width
)
def _fail(exc: BaseException, verbose: bool) -> None:
    if verbose:
        traceback.print_exception(exc, file=sys.stderr)
    code = exc.exit_code if isinstance(exc, FlowcamError) else 1
    message = str(exc) if isinstance(exc, FlowcamError) else f"internal error: {exc!r} (rerun with --verbose)"
    typer.secho(f"error: {message}", fg="red", err=True)
    raise typer.Exit(code)


INTERRUPTED = "interrupted ({}): nothing was written; results are written whole or not at all"


@contextlib.contextmanager
def _errors(verbose: bool):
    try:
        yield
    except typer.Exit:
        raise
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        typer.secho(f"error: {INTERRUPTED.format(signal_name(signum))}", fg="red", err=True)
        raise typer.Exit(128 + signum) from None
    except Exception as exc:  # FlowcamError: one red line; anything else is a bug, said as such
        _fail(exc, verbose)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"flowcam {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """flowcam: camera poses, intrinsics and depth from ordinary video."""


# Options shared by the commands that read a video --------------------------------------------
Start = Annotated[
    Optional[str], typer.Option(help="Start at this frame number, or at a time in seconds with an 's' (e.g. 2.5s).")
]
End = Annotated[Optional[str], typer.Option(help="Stop before this frame number or time (e.g. 300 or 12s).")]
MaxFrames = Annotated[
    Optional[int], typer.Option(min=2, help="At most this many keyframes (the flow target is raised to fit).")
]
Resolution = Annotated[
    Optional[int],
    typer.Option(min=32, show_default=False, help="Working resolution: long side in pixels (never upscaled). "
                 "Default: about 640x480 pixels whatever the aspect ratio (640x480 for 4:3, 739x416 for 16:9, "
                 "1007x305 for KITTI); smaller videos are enlarged up to 2x, which makes DIS flow track better."),
]
Stride = Annotated[
    Optional[int], typer.Option(min=1, help="Fixed keyframe stride in frames instead of the dynamic choice.")
]
FlowTarget = Annotated[
    Optional[float],
    typer.Option(help="Dynamic frame skip: mean optical flow between keyframes, as a fraction of the image diagonal. "
                      "Default: 0.02 where that keeps at most half the frames, else 0.03."),
]
KeepBars = Annotated[bool, typer.Option("--keep-bars", help="Keep letterbox or pillarbox bars (edges of one colour "
                                                           "that never change) in the working and written images; "
                                                           "by default the picture inside them is cropped.")]
FlowMethod = Annotated[str, typer.Option("--flow", help="Optical flow: 'dis' (OpenCV, CPU) or 'raft' (needs --flow-weights).")]
FlowPreset = Annotated[
    str,
    typer.Option(help="DIS flow preset: 'fine' (full-resolution MEDIUM, most precise), 'medium', 'fast', 'ultrafast'."),
]
FlowWeights = Annotated[
    Optional[Path], typer.Option(help="Local torchvision RAFT weights file for --flow raft (never downloaded).")
]
Threads = Annotated[
    Optional[int], typer.Option(min=1, show_default=False,
                                help="CPU threads for flow, the network, numpy and bundle adjustment. Default: the "
                                     "cores this process may use (its CPU affinity).")
]
BatchThreads = Annotated[
    Optional[int], typer.Option(min=1, show_default=False,
                                help="CPU threads per job (flow, the network, numpy, bundle adjustment). Default: "
                                     "the cores this process may use (its CPU affinity) shared out over --jobs.")
]
MaxMemory = Annotated[
    Optional[str], typer.Option(help="Memory bound, e.g. 4G or 1500M: the bundle adjustment is sized to stay "
                                     "within it (other stages stream). Default: at most 2 million observations in the adjustment "
                                     "(within about 5 GB).")
]
Verbose = Annotated[bool, typer.Option("--verbose", "-v", help="Show tracebacks and more detail.")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or warnings on stderr.")]
JsonOut = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")]
Device = Annotated[str, typer.Option(help="'auto' (CUDA when available), 'cpu' or 'cuda'.")]


def _number(name: str, value: float | None) -> float | None:
    if value is not None and not math.isfinite(value):
        raise ConfigError(f"--{name} {value}: not a finite number")
    return value


def _parse_intrinsics(text: str | None):
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--intrinsics {text!r}: expected four finite numbers fx,fy,cx,cy in pixels of the input")
    return values


def poses_options(**values):
    """The `poses` options from the flags' values (shared with `batch`)."""
    from .commands.poses import PosesOptions

    values["intrinsics"] = _parse_intrinsics(values.get("intrinsics"))
    if values.get("distortion") is not None:
        try:
            values["distortion"] = tuple(float(v) for v in values["distortion"].replace(" ", "").split(","))
        except ValueError:
            raise ConfigError(f"--distortion {values['distortion']!r}: numbers k1,k2[,p1,p2]") from None
    for name in ("focal", "fov", "flow_target"):
        _number(name.replace("_", "-"), values.get(name))
    return PosesOptions.from_flags(**values)


Downscales = Annotated[int, typer.Option(min=0, max=4, help="Also write the images downscaled by 2, 4, … 2^N into "
                                                          "images_2/, images_4/, … (as ns-process-data does; gsplat's "
                                                          "and nerfstudio's loaders read them by default); 0: none.")]
Frames = Annotated[str, typer.Option(help="Which frames get a pose, an image and a depth map: 'keyframes', or 'all' "
                                          "(every decoded frame, each registered against the keyframe model from its "
                                          "flow to the neighbouring keyframes; frames it cannot register are left out "
                                          "and listed in summary.json, never interpolated).")]
Every = Annotated[int, typer.Option(min=1, help="With --frames all: every N-th frame (and every keyframe); N > 1 "
                                                "implies --frames all.")]


@app.command()
def poses(
    video_path: Annotated[Path, typer.Argument(metavar="VIDEO", help="A video file or a folder of images.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (COLMAP model, depth, trajectory).")],
    start: Start = None, end: End = None, max_frames: MaxFrames = None,  # which frames (shared by the commands
    resolution: Resolution = None, stride: Stride = None, flow_target: FlowTarget = None,  # that read videos)
    keep_bars: KeepBars = False,
    flow: FlowMethod = "dis",
    flow_preset: FlowPreset = "fine",
    flow_weights: FlowWeights = None,
    focal: Annotated[Optional[float], typer.Option(help="Known focal length in pixels of the input video.")] = None,
    fov: Annotated[Optional[float], typer.Option(help="Known horizontal field of view in degrees (of the picture, "
                                                      "inside any bars).")] = None,
    intrinsics: Annotated[
        Optional[str], typer.Option(help="Known intrinsics 'fx,fy,cx,cy' in pixels of the input video.")
    ] = None,
    distortion: Annotated[
        Optional[str], typer.Option(help="Known lens distortion 'k1,k2[,p1,p2]' (OpenCV's), with --intrinsics.")
    ] = None,
    camera_model: Annotated[
        str, typer.Option(help="'auto' (unknown intrinsics: one focal length and radial distortion k1 are "
                               "estimated; known: held, with radial distortion k1, k2 beside them only where the "
                               "feature tracks put it clearly off 0), 'pinhole', 'simple_radial' or 'opencv' (fx, "
                               "fy, k1, k2, p1, p2). With known intrinsics, 'pinhole' holds them exactly as given, "
                               "'simple_radial' and 'opencv' hold them and always refine the distortion.")
    ] = "auto",
    undistort: Annotated[bool, typer.Option("--undistort", help="Also write undistorted images and a PINHOLE model "
                                                                "to DIR/undistorted (for 3D Gaussian Splatting).")] = False,
    model: Annotated[Optional[Path], typer.Option(help="Model checkpoint (default: the one shipped with flowcam).")] = None,
    device: Device = "auto",
    window: Annotated[int, typer.Option(min=3, help="Keyframes per feed-forward window.")] = 15,
    overlap: Annotated[int, typer.Option(min=2, help="Keyframes shared by consecutive windows (Sim(3)-chained).")] = 3,
    refine: Annotated[str, typer.Option(
        help="'ba': bundle adjustment over flow tracks (removes drift); 'none': feed-forward poses.")] = "ba",
    init: Annotated[
        str, typer.Option(help="Where bundle adjustment starts: 'auto' (COLMAP's global mapper over the verified "
                               "feature matches alone, adjusted with the flow tracks unless, kept as it is, it "
                               "reprojects the held-out feature tracks better beyond chance; where it leaves a keyframe out or "
                               "doubts, or the intrinsics are unknown, also its mapper over flow and feature "
                               "matches and FlowCam's chained poses), 'features' (that first start only), 'global' "
                               "(the mapper over flow and features), 'network'; for measuring what each start is "
                               "worth, 'all' of those, and the network-free 'constant-velocity' and 'essential' "
                               "(essential-matrix odometry).")
    ] = "auto",
    rolling_shutter: Annotated[
        str, typer.Option(help="'auto': where the camera turns fast, find the readout of a rolling shutter (rows or "
                               "columns, either way) the held-out feature tracks favour, and reconstruct again with "
                               "it undone where that is better beyond chance; 'off': a global shutter assumed.")
    ] = "auto",
    feature_matches: Annotated[
        bool, typer.Option("--feature-matches/--no-feature-matches",
                           help="Match SIFT features between keyframes, neighbours and those flow does not join (jumps, "
                                "revisits, the end of an orbit meeting its start), and adjust them with the flow "
                                "tracks.")
    ] = True,
    flow_confidence: Annotated[
        float, typer.Option(min=0.0, max=0.9,
                            help="Cut the share of each keyframe pair's flow-track steps that the network's "
                                 "flow-confidence MLP trusts least, before the adjustment (0 = off).")
    ] = 0.0,
    track_span: Annotated[
        int, typer.Option(min=0, help="Cut flow tracks into pieces of at most this many keyframes before the "
                                      "adjustment (chained flow drifts; 0 = whole tracks).")
    ] = 0,
    focal_from: Annotated[
        str, typer.Option(help="Unknown intrinsics: 'features' (default): an adjustment of the SIFT feature "
                               "tracks alone sets the focal length and distortion (chained flow pulls the focal "
                               "length short; with --camera-model auto, k1 only where it is 3 sigma from 0) and all "
                               "tracks adjust with them held; 'all': all tracks refine them.")
    ] = "features",
    finetune_steps: Annotated[int, typer.Option(min=0, help="Test-time fine-tuning steps before estimating (0 = off).")] = 0,
    image_size: Annotated[
        str, typer.Option(help="Size of the written images and camera: 'original' (input size) or 'working'.")
    ] = "original",
    image_names: Annotated[
        str, typer.Option(help="Names of the written images: 'source' (an image folder's own file names, bytes and "
                               "EXIF kept where possible), 'frame' (frame_000123.png by source frame number), or "
                               "'auto' (source for image folders, frame for videos).")
    ] = "auto",
    downscales: Downscales = 3,
    frames: Frames = "keyframes",
    every: Every = 1,
    depth_method: Annotated[
        str, typer.Option(help="'dense': every pixel triangulated from its flow to neighbouring keyframes with the "
                               "refined cameras, checked across views, the network's depth where geometry cannot "
                               "tell; 'network': the network's depth alone, scaled to the sparse points.")
    ] = "dense",
    depth_size: Annotated[int, typer.Option(min=0, help="Long side of the written depth maps in pixels (0: the "
                                                        "working size, never larger). Smaller is faster (half the long "
                                                        "side: the dense depth in a third to a quarter of the time); "
                                                        "each map pixel takes the mean flow of those it covers.")] = 0,
    network_depth_size: Annotated[int, typer.Option(min=16, help="Long side of the network's depth maps before "
                                                                 "upsampling (the network works at its training "
                                                                 "resolution, 128 px for the shipped model).")] = 64,
    text: Annotated[bool, typer.Option("--text", help="Also write the COLMAP model as text files.")] = False,
    dense_depth: Annotated[
        bool, typer.Option("--dense-depth", help="Also write COLMAP dense depth maps (stereo/depth_maps/*.geometric.bin).")
    ] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing result that flowcam wrote "
                                                                "(files flowcam did not write are never touched).")] = False,
    resume: Annotated[bool, typer.Option("--resume", help="Reuse the finished stages of an earlier run in --out (a "
                                                          "killed one, or the result there) whose inputs and options "
                                                          "are unchanged, instead of computing them again.")] = False,
    threads: Threads = None,
    max_memory: MaxMemory = None,
    json_out: JsonOut = False,
    quiet: Quiet = False,
    verbose: Verbose = False,
) -> None:
    """Estimate camera poses, intrinsics and depth for VIDEO and write them to --out: the COLMAP
    model in sparse/0 (and sparse/1, … if the video comes apart into pieces that nothing joins;
    colmap/sparse/0 links to it for nerfstudio), images (and images_2/4/8), depth maps,
    transforms.json, trajectory.tum and summary.json.

    Stages: decode and keyframes, optical flow, the network (intrinsics, feed-forward poses and
    depth), flow tracks, bundle adjustment, depth maps, every frame (with --frames all), export.
    Each stage's result is kept in the output's work area; after a kill, --resume continues from
    the last complete stage. With other flags, --resume reuses the stages they do not change: a
    result asked again with --frames all computes only the frames and the depth maps.
    """
    from .commands.poses import run_poses

    reporter = TerminalReporter(quiet)
    with _errors(verbose):
        options = poses_options(
            start=start, end=end, max_frames=max_frames, resolution=resolution, stride=stride,
            flow_target=flow_target, keep_bars=keep_bars, flow=flow, flow_preset=flow_preset,
            flow_weights=flow_weights, focal=focal, fov=fov,
            intrinsics=intrinsics, distortion=distortion, camera_model=camera_model, undistort=undistort,
            model=model, device=device, window=window, overlap=overlap,
            refine=refine, init=init, rolling_shutter=rolling_shutter, feature_matches=feature_matches,
            flow_confidence=flow_confidence, track_span=track_span, focal_from=focal_from, finetune_steps=finetune_steps, image_size=image_size, image_names=image_names,
            downscales=downscales, frames=frames, every=every, depth_method=depth_method, depth_size=depth_size, network_depth_size=network_depth_size, text=text, dense_depth=dense_depth, overwrite=overwrite, resume=resume,
            threads=threads, max_memory=max_memory,
        )
        summary = run_poses(video_path, out, options, reporter)
        if json_out:
            typer.echo(json.dumps({**summary.to_dict(), "out": str(out)}, default=str))
        elif not quiet:
            typer.echo(poses_report(out, summary))


def poses_report(out: Path, summary) -> str:
    """The lines `flowcam poses` ends with (a `summary.Summary`)."""
    k = summary.keyframes
    written = summary.intrinsics_written
    ref = summary.refinement
    written_points = summary.points_written or {}
    left_out = written_points.get("left_out")
    models = summary.models or []

    def size(width_height) -> str:
        return f"{width_height[0]}x{width_height[1]}"

    lines = [
        f"wrote {out}/",
        f"  keyframes      {len(k['indices'])} of {summary.input['frames_in_range']} frames ({k['method']}), "
        f"{summary.frames_registered} registered"
        + (f"; {summary.frames['registered']} of {summary.frames['requested']} other frames registered"
           if summary.frames else "")
        + (f" in sparse/0 (the video came apart into {len(models)} models: "
           + ", ".join(f"sparse/{n} {m['keyframes']}" for n, m in enumerate(models[:4]))
           + (", …" if len(models) > 4 else "") + ")" if len(models) > 1 else ""),
        f"  intrinsics     fx {written['fx']:.1f}  fy {written['fy']:.1f}  "
        f"({summary.fov_deg:.1f}° horizontal; {summary.intrinsics['method'].split(':')[0]}"
        + (f", ± {ref.focal_std_pct:.2f} % from the "
           + ("feature tracks' adjustment" if str(ref.focal_source).startswith("feature") else "adjustment")
           if ref.focal_uncertainty else "") + ")",
        f"  sparse model   {ref.points3D} points from {ref.tracks} flow tracks; reprojection error "
        f"{ref.reprojection_error_px_before:.2f} px → {ref.reprojection_error_px_after:.2f} px"
        + (" (bundle adjusted)" if ref.adjusted else "")
        + (f"; {left_out} under {written_points['min_angle_deg']:g}° of triangulation angle not written"
           if left_out else ""),
        f"  images         {size(summary.written_image_size)}; depth maps "
        f"{size(summary.consumer_layout.get('depth_png_size', summary.written_image_size))} (.png), "
        f"{size(summary.depth_size)} (.npy)",
        f"  time           {summary.timings_s['total']:.1f} s ("
        + ", ".join(f"{name} {value:.1f}" for name, value in summary.timings_s.items() if name != "total")
        + ")",
    ]
    for label, verdict in (("poses", summary.verdict), ("depth", summary.depth_verdict)):
        if verdict is not None:
            reasons = "; ".join(check["reason"] for check in verdict.checks)
            lines.append(f"  verdict        {label} {verdict.overall}" + (f" ({reasons})" if reasons else ""))
    if summary.verdict is not None and summary.verdict.notes:
        lines.append(f"  network        {'; '.join(summary.verdict.notes)}")
    if summary.resumed_stages:
        lines.append(f"  resumed        {', '.join(summary.resumed_stages)} (from the earlier run in this folder)")
    if summary.warnings:
        lines.append(f"  warnings       {len(summary.warnings)} (see summary.json)")
    return "\n".join(lines)


@app.command()
def batch(
    inputs: Annotated[list[str], typer.Argument(metavar="INPUT...", help="Videos, image folders, folders of those, "
                                                "glob patterns (quoted), or manifests: a .txt with one path per line, "
                                                "or a .csv with a 'path' column and optional 'name' and per-video "
                                                "options (focal, fov, intrinsics, start, end, stride, max_frames, "
                                                "resolution, flow_target, image_names, refine, frames, every, "
                                                "downscales).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Batch folder: one result folder per input, logs/, and "
                                                          "the report batch.json + batch.csv.")],
    jobs: Annotated[int, typer.Option(min=1, help="Videos processed at once (worker processes, each loading the "
                                                  "model once).")] = 1,
    threads: BatchThreads = None,
    shard: Annotated[Optional[str], typer.Option(help="Only shard i of N ('i/N', 1-based: every N-th input from "
                                                      "the i-th), for job arrays; each shard writes its own report.")] = None,
    engine: Annotated[str, typer.Option(help="'local' (processes on this machine) or 'ray' (a local Ray, or the "
                                             "cluster at --ray-address; needs flowcam-cli[ray]).")] = "local",
    ray_address: Annotated[Optional[str], typer.Option(help="Join this Ray cluster (e.g. ray://head:10001 or "
                                                            "auto) instead of starting a local Ray.")] = None,
    retry_failed: Annotated[bool, typer.Option("--retry-failed", help="Also rerun the inputs that failed in an "
                                                                      "earlier batch into --out.")] = False,
    start: Start = None, end: End = None, max_frames: MaxFrames = None,  # which frames (shared by the commands
    resolution: Resolution = None, stride: Stride = None, flow_target: FlowTarget = None,  # that read videos)
    keep_bars: KeepBars = False,
    focal: Annotated[Optional[float], typer.Option(help="Known focal length in pixels (all inputs).")] = None,
    fov: Annotated[Optional[float], typer.Option(help="Known horizontal field of view in degrees (all inputs).")] = None,
    model: Annotated[Optional[Path], typer.Option(help="Model checkpoint (default: the one shipped with flowcam).")] = None,
    refine: Annotated[str, typer.Option(help="'ba' or 'none', as for poses.")] = "ba",
    image_size: Annotated[str, typer.Option(help="'original' or 'working', as for poses.")] = "original",
    image_names: Annotated[str, typer.Option(help="'auto', 'source' or 'frame', as for poses.")] = "auto",
    dense_depth: Annotated[bool, typer.Option("--dense-depth", help="Also write COLMAP dense depth maps.")] = False,
    depth_size: Annotated[int, typer.Option(min=0, help="Long side of the written depth maps, as for poses "
                                                        "(0: the working size).")] = 0,
    downscales: Downscales = 3,
    frames: Frames = "keyframes",
    every: Every = 1,
    max_memory: MaxMemory = None,
    device: Device = "cpu",
    json_out: JsonOut = False,
    quiet: Quiet = False,
    verbose: Verbose = False,
) -> None:
    """Run 'flowcam poses' on many inputs into --out/NAME, with a report.

    Done results (same settings) are skipped, killed ones resume, those made with other settings
    are made again from the stages the new ones leave unchanged, failed ones are retried only
    with --retry-failed; one bad input never stops the others; Ctrl-C stops cleanly and a rerun
    continues. Exit code 1 when any input failed."""
    from .commands.batch import BatchOptions, run_batch

    reporter = TerminalReporter(quiet)
    with _errors(verbose):
        options = poses_options(start=start, end=end, max_frames=max_frames, resolution=resolution, stride=stride,
                                flow_target=flow_target, keep_bars=keep_bars, focal=focal, fov=fov, model=model,
                                refine=refine,
                                image_size=image_size, image_names=image_names, dense_depth=dense_depth,
                                depth_size=depth_size, downscales=downscales, frames=frames, every=every,
                                max_memory=max_memory, device=device)
        report = run_batch(inputs, out, options, BatchOptions(jobs=jobs, threads=threads, shard=shard, engine=engine,
                                                              ray_address=ray_address, retry_failed=retry_failed),
                           reporter)
        if json_out:
            typer.echo(json.dumps(report, default=str))
        elif not quiet:
            counts = ", ".join(f"{n} {status}" for status, n in sorted(report["counts"].items()))
            typer.echo(f"batch of {report['inputs']} input(s) in {report['seconds']:.0f} s: {counts}; report in "
                       f"{out}/{'batch.json' if not shard else 'batch.shard-*.json'}")
            for row in report["videos"]:
                if row["status"] == "failed":
                    typer.echo(f"  failed  {row['name']}: {row.get('error')}")
        if report["counts"].get("failed"):
            raise typer.Exit(1)


@app.command()
def train(
    data: Annotated[
        Optional[Path],
        typer.Argument(help="A folder of videos and/or image-sequence folders (optional with --synthetic)."),
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Checkpoint to write (.pt); also the --resume point.")] = Path("flowcam.pt"),
    steps: Annotated[int, typer.Option(min=1, help="Total optimisation steps, counting resumed ones.")] = 2000,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the checkpoint at --out.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Start over and replace the flowcam checkpoint at --out "
                                            "(and its kept step checkpoints); a file flowcam did not write is never "
                                            "replaced.")] = False,
    init: Annotated[Optional[Path], typer.Option(help="Start from this checkpoint's weights (e.g. the shipped model).")] = None,
    synthetic: Annotated[bool, typer.Option("--synthetic/--no-synthetic",
                                            help="Also draw clips from synthetic scenes generated on the fly.")] = True,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 3e-4,
    lr_final: Annotated[
        Optional[float], typer.Option(min=0.0, show_default=False, help="Decay the learning rate along a cosine to "
                                      "this value by the last of --steps (default: constant).")
    ] = None,
    clip_frames: Annotated[int, typer.Option(min=3, help="Keyframes per training clip.")] = 6,
    width: Annotated[int, typer.Option(min=32, help="Training image width in pixels (the network later runs at this size).")] = 128,
    height: Annotated[int, typer.Option(min=24, help="Training image height in pixels.")] = 96,
    depth_weight: Annotated[
        float, typer.Option(help="Weight of the scale-invariant ground-truth depth loss on synthetic clips (0 = purely self-supervised).")
    ] = 0.0,
    encoder: Annotated[str, typer.Option(help="Encoder of a new model: 'small' (CPU) or 'resnet34'.")] = "small",
    imagenet_weights: Annotated[
        Optional[Path], typer.Option(help="Local torchvision resnet34 ImageNet weights for --encoder resnet34.")
    ] = None,
    checkpoint_every: Annotated[int, typer.Option(min=1, help="Save a checkpoint every N steps.")] = 100,
    keep_every: Annotated[int, typer.Option(min=0, help="Also keep the checkpoint of every N-th step beside --out "
                                            "(NAME.step001000.pt), to choose one afterwards (0 = keep only the latest).")] = 0,
    augment: Annotated[bool, typer.Option("--augment/--no-augment", help="Photometric augmentation of synthetic "
                                          "clips: per-clip camera response, drifting exposure, noise, JPEG.")] = False,
    validate_every: Annotated[int, typer.Option(min=0, help="Pose error on held-out synthetic clips every N steps (0 = never).")] = 250,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    device: Device = "auto",
    quiet: Quiet = False,
    verbose: Verbose = False,
) -> None:
    """Train the FlowCam network self-supervised on videos and/or synthetic scenes.

    Multi-GPU or multi-node: launch under torchrun (e.g. torchrun --nproc-per-node 4 -m
    flowcam_cli train ...); each process draws its own clips and rank 0 writes checkpoints.
    Ctrl-C saves a checkpoint and exits; --resume continues."""
    from . import training
    from .model import ModelConfig, resolve_device

    with _errors(verbose):
        config = training.TrainConfig(
            steps=steps, lr=lr, lr_final=lr_final, keep_every=keep_every, augment=augment, clip_frames=clip_frames,
            width=width, height=height, synthetic=synthetic,
            checkpoint_every=checkpoint_every, validate_every=validate_every, seed=seed,
            losses=training.LossWeights(depth=depth_weight),
        )
        model_config = ModelConfig(encoder=encoder)
        bar = None
        if not quiet:
            from tqdm import tqdm

            bar = tqdm(total=steps, desc="train", unit="step", file=sys.stderr, dynamic_ncols=True)

        def on_step(step, parts):
            if bar is not None:
                bar.n = step
                bar.set_postfix(loss=f"{parts['loss']:.4f}", flow=f"{parts['flow']:.3f}", rgb=f"{parts['rgb_multi']:.3f}")
                bar.refresh()

        def on_validate(step, summary):
            if not quiet:
                typer.echo(
                    f"step {step}: validation ATE {summary['all']['ate_pct']:.2f} % of path, "
                    f"relative rotation error {summary['all']['rpe_rot_deg']:.3f} deg",
                    err=True,
                )

        result = training.train(
            out, config, data=data, model_config=model_config, resume=resume, overwrite=overwrite, init=init,
            device=str(resolve_device(device)), on_step=on_step, on_validate=on_validate,
            imagenet_weights=imagenet_weights,
        )
        if bar is not None:
            bar.close()
        last = result.history[-1] if result.history else {}
        if result.interrupted:
            typer.secho(
                f"interrupted at step {result.step}: checkpoint saved to {result.checkpoint} "
                f"(continue with --resume)", fg="yellow", err=True,
            )
            raise typer.Exit(130)
        if not quiet:
            typer.echo(
                f"trained to step {result.step} in {result.seconds:.0f} s; final loss "
                f"{last.get('loss', float('nan')):.4f}; checkpoint {result.checkpoint}"
            )


@app.command("eval")
def eval_command(
    pred: Annotated[
        Path,
        typer.Argument(
            metavar="PRED",
            help="The estimate: a flowcam output folder, a COLMAP model folder, a TUM or KITTI file.",
        ),
    ],
    gt: Annotated[
        Path, typer.Option("--gt", help="Ground truth: a sequence folder (gt_poses.txt), a TUM or KITTI file, a COLMAP model.")
    ],
    plot: Annotated[
        Optional[Path],
        typer.Option(help="Where to write the plot PNG (default: eval.png in PRED's folder, or beside PRED's file; "
                    "a file there that flowcam did not write is kept, and the plot named eval-2.png, ...)."),
    ] = None,
    no_plot: Annotated[bool, typer.Option("--no-plot", help="Do not write the plot.")] = False,
    json_out: JsonOut = False,
    verbose: Verbose = False,
) -> None:
    """Score a trajectory against ground truth: Sim(3)-aligned ATE (GT units and % of path),
    rotation and relative-pose errors, and the FlowCam paper's normalised ATE. Frames are
    matched by source frame number (for a flowcam folder from its summary; otherwise the last
    number of an image name)."""
    from . import evaluation

    with _errors(verbose):
        estimate = evaluation.read_trajectory(pred)
        truth = evaluation.read_trajectory(gt)
        estimated = evaluation.estimated_frame_count(pred)
        result = evaluation.evaluate_trajectory(estimate, truth)
        metrics = {k: result[k] for k in evaluation.METRIC_KEYS}
        metrics["estimated"] = estimated
        if not no_plot:
            plot = evaluation.plot_path(pred, plot)
            evaluation.claim_plot(plot)
            evaluation.plot_trajectories(
                result["gt_centres"], result["est_centres_aligned"], plot, title=f"{pred.name} vs {gt.name}"
            )
            metrics["plot"] = str(plot)
        if json_out:
            typer.echo(json.dumps(metrics))
            return
        registered = (f"{metrics['registered']} of {estimated} estimated frames have a pose and ground truth"
                      if estimated is not None else f"{metrics['registered']} frames with a pose and ground truth")
        rows = [
            ("frames scored", f"{registered} (the ground truth has {len(truth)} frames)"),
            ("ATE RMSE (GT units)", f"{metrics['ate_rmse']:.4f}"),
            ("ATE (% of path)", _fmt(metrics["ate_pct_path"], "{:.3f} %")),
            ("GT path length", f"{metrics['gt_path_length']:.3f}"),
            ("rotation error (mean)", f"{metrics['rot_err_deg_mean']:.3f} deg"),
            ("relative rotation error", f"{metrics['rpe_rot_deg_mean']:.3f} deg"),
            ("relative transl. direction", _fmt(metrics["rpe_tdir_deg_median"], "{:.2f} deg (median)")),
            ("paper ATE (whole)", _fmt(metrics["paper_ate"], "{:.4f}")),
            ("paper ATE (20-frame clips)", _fmt(metrics["paper_ate_20"], "{:.4f}")),
            ("Sim(3) scale", f"{metrics['sim3_scale']:.4g}"),
        ]
        width = max(len(name) for name, _ in rows)
        for name, value in rows:
            typer.echo(f"{name:<{width}}  {value}")
        if "plot" in metrics:
            typer.echo(f"{'plot':<{width}}  {metrics['plot']}")


def _fmt(value, pattern: str) -> str:
    return "n/a" if value is None else pattern.format(value)


@app.command()
def finetune(
    folder: Annotated[Path, typer.Argument(metavar="DIR", help="A folder written by 'flowcam poses'.")],
    steps: Annotated[
        Optional[int], typer.Option(min=1, show_default=False,
                                    help="Optimisation steps, counting resumed ones. Default: 200 when --time is not given.")
    ] = None,
    time_budget: Annotated[
        Optional[str], typer.Option("--time", help="Wall-clock budget, e.g. 90s, 10m, 1h30m (stops at whichever of --steps/--time comes first).")
    ] = None,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 5e-5,
    clip_frames: Annotated[int, typer.Option(min=3, help="Keyframes per fine-tuning sub-clip.")] = 6,
    checkpoint_every: Annotated[int, typer.Option(min=1, help="Save DIR/finetune/checkpoint.pt every N steps.")] = 50,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from DIR/finetune/checkpoint.pt.")] = False,
    hold_out: Annotated[int, typer.Option(min=0, help="Leave the last N keyframes out of the fine-tuning (to "
                                                      "measure novel views on them honestly).")] = 0,
    device: Device = "auto",
    threads: Threads = None,
    json_out: JsonOut = False,
    quiet: Quiet = False,
    verbose: Verbose = False,
) -> None:
    """Fine-tune the network on the scene in DIR (test-time adaptation, FlowCam §3.5), then
    re-estimate and rewrite poses, depth and every export (a --frames all result's frames are
    registered again, from its input video). The previous result stays in place until the new
    one is complete; summary.json records both and the losses. Ctrl-C (or SIGTERM) saves the
    checkpoint and leaves DIR as it was (continue with --resume)."""
    from .commands.finetune import FinetuneCommand, run_finetune

    reporter = TerminalReporter(quiet)
    with _errors(verbose):
        if steps is None and time_budget is None:
            steps = 200
        command = FinetuneCommand(steps=steps, time=time_budget, lr=lr, clip_frames=clip_frames,
                                  checkpoint_every=checkpoint_every, resume=resume, device=device, threads=threads,
                                  hold_out=hold_out)
        result = run_finetune(folder, command, reporter)
        info = result.report
        if result.interrupted:
            signum = info.get("interrupted_by") or signal.SIGINT
            typer.secho(f"interrupted ({signal_name(signum)}) at step {info['steps']}: checkpoint saved to "
                        f"{folder / info['checkpoint']}; the results in {folder} are unchanged (continue with --resume)",
                        fg="yellow", err=True)
            raise typer.Exit(128 + signum)
        summary = result.summary
        if json_out:
            typer.echo(json.dumps(summary.to_dict(), default=str))
        elif not quiet:
            before = summary.previous["refinement"]
            after = summary.refinement
            if info["loss_first"] is None:
                losses = "no steps taken"
            elif info["loss_last"] is None:
                losses = f"loss {info['loss_first']:.4f} (one step)"
            else:
                losses = (f"loss {info['loss_first']:.4f} → {info['loss_last']:.4f}, means of the first and last "
                          f"{info['loss_window']} steps")
            typer.echo(
                f"fine-tuned {info['steps_this_run']} steps in {info['seconds']:.0f} s ({losses}); rewrote {folder}/\n"
                f"  reprojection error before bundle adjustment {before['reprojection_error_px_before']:.2f} px → "
                f"{after.reprojection_error_px_before:.2f} px"
            )


@app.command()
def render(
    folder: Annotated[Path, typer.Argument(metavar="DIR", help="A folder written by 'flowcam poses' (or finetune).")],
    trajectory: Annotated[
        str,
        typer.Option(help="Camera path: orbit, spiral (forward captures), interp (through the cameras), "
                          "input (the keyframe cameras), or a TUM file of camera-to-world poses."),
    ] = "orbit",
    frames: Annotated[int, typer.Option(min=1, help="Frames on generated paths.")] = 120,
    degrees: Annotated[Optional[float], typer.Option(show_default=False, help="Orbit: the arc in degrees. Default: "
                                                     "the arc the cameras cover (360 for a full circle).")] = None,
    radius_scale: Annotated[Optional[float], typer.Option(show_default=False, help="Orbit/spiral: scale of the "
                                                          "radius taken from the cameras. Default: 1.")] = None,
    elevation: Annotated[
        Optional[float], typer.Option(show_default=False, help="Orbit: elevation in degrees above the focus point. "
                                                               "Default: the cameras' mean.")
    ] = None,
    size: Annotated[
        Optional[str], typer.Option(show_default=False, help="Frame size: WIDTHxHEIGHT or a long side in pixels. "
                                                             "Default: the working size (128 px for nerf).")
    ] = None,
    resolution: Annotated[Optional[int], typer.Option(min=16, hidden=True, help="The long side (use --size).")] = None,
    fps: Annotated[float, typer.Option(help="Frame rate of the written videos.")] = 24.0,
    context: Annotated[
        Optional[str], typer.Option(show_default=False, help="Context keyframes for --renderer nerf: source frame "
                                                             "numbers, e.g. 0,40,80. Default: first, middle, last.")
    ] = None,
    renderer: Annotated[
        str, typer.Option(help="'ibr': the nearest keyframes warped by their depth and blended (sharp, about 0.2 s "
                               "a frame); 'nerf': the radiance field (slow, soft); 'points': depth maps splatted.")
    ] = "ibr",
    out: Annotated[Optional[Path], typer.Option("--out", "-o", show_default=False,
                                                help="Output folder. Default: DIR/render/TRAJECTORY "
                                                     "(TRAJECTORY_nerf, TRAJECTORY_points for those renderers).")] = None,
    device: Device = "auto",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing render folder.")] = False,
    json_out: JsonOut = False,
    quiet: Quiet = False,
    verbose: Verbose = False,
) -> None:
    """Render novel views of the scene in DIR along a camera path: render.mp4, depth.mp4
    (colour-mapped), frames/*.png, depth/*.npy (z-depth) and cameras.tum. A generated orbit or
    spiral is drawn toward the filmed cameras until no view shows more than 5% of space nobody
    filmed; with --degrees, --radius-scale or --elevation it goes where asked, and the video
    marks each view where more was never filmed."""
    from .commands.render import RenderCommand, run_render

    reporter = TerminalReporter(quiet)
    with _errors(verbose):
        command = RenderCommand(
            trajectory=trajectory, frames=frames, degrees=_number("degrees", degrees), radius_scale=radius_scale,
            elevation=elevation, size=size, resolution=resolution, fps=fps, context=context, renderer=renderer, out=out,
            device=device, overwrite=overwrite,
        )
        record = run_render(folder, command, reporter)
        if json_out:
            typer.echo(json.dumps(record, default=str))
        elif not quiet:
            typer.echo(f"rendered {record['frames']} frames at {record['size'][0]}x{record['size'][1]} "
                       f"({record['renderer']}, {record['seconds_per_frame']:.2f} s per frame) to {record['out']}/")


def main(argv: list[str] | None = None) -> None:
    """The `flowcam` entry point: one red line per error (option errors included), and exit
    codes 1 (bad input, failed estimate), 2 (bad options), 128 + N after signal N."""
    install_signal_handlers()
    try:
        code = app(args=argv, standalone_mode=False, prog_name="flowcam")
    except click_errors.NoArgsIsHelpError as exc:
        typer.echo(exc.ctx.get_help())
        code = 0
    except click_errors.UsageError as exc:
        where = f"flowcam {exc.ctx.info_name}: " if exc.ctx is not None and exc.ctx.parent is not None else ""
        hint = f" (see 'flowcam {exc.ctx.info_name} --help')" if exc.ctx is not None and exc.ctx.parent is not None \
            else " (see 'flowcam --help')"
        typer.secho(f"error: {where}{exc.format_message()}{hint}", fg="red", err=True)
        code = exc.exit_code
    except typer.Abort:  # Ctrl-C or a signal outside a command's own handling
        signum = SIGNALS["last"] or signal.SIGINT
        typer.secho(f"error: {INTERRUPTED.format(signal_name(signum))}", fg="red", err=True)
        code = 128 + signum
    except click_errors.ClickException as exc:
        typer.secho(f"error: {exc.format_message()}", fg="red", err=True)
        code = exc.exit_code
    sys.exit(code or 0)
