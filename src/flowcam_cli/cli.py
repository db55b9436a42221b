"""The `flowcam` command line: parses options, calls the pipeline, reports (the typer home)."""

from __future__ import annotations

import contextlib
import json
import sys
import traceback
from pathlib import Path
from typing import Annotated, Optional

import typer

from . import __version__
from .errors import ConfigError, FlowcamError, NotImplementedYet
from .pipeline import DEFAULT_RESOLUTION, Reporter
from .keyframes import DEFAULT_TARGET_FRACTION

app = typer.Typer(
    name="flowcam",
    help="Camera poses, intrinsics and depth from ordinary video (FlowCam), written for COLMAP, "
    "NeRF and Gaussian-splatting tools.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


class TqdmReporter(Reporter):
    """Progress bars and warnings on stderr."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.warnings: list[str] = []

    @contextlib.contextmanager
    def stage(self, name, total=None):
        if self.quiet:
            yield lambda n=1: None
            return
        from tqdm import tqdm

        with tqdm(total=total, desc=f"{name:>14}", unit="it", file=sys.stderr, leave=False, dynamic_ncols=True) as bar:
            yield bar.update

    def warn(self, message):
        self.warnings.append(message)
        if not self.quiet:
            typer.secho(f"warning: {message}", fg="yellow", err=True)


def _fail(exc: BaseException, verbose: bool) -> None:
    if verbose:
        traceback.print_exception(exc, file=sys.stderr)
    code = exc.exit_code if isinstance(exc, FlowcamError) else 1
    message = str(exc) if isinstance(exc, FlowcamError) else f"internal error: {exc!r} (rerun with --verbose)"
    typer.secho(f"error: {message}", fg="red", err=True)
    raise typer.Exit(code)


@contextlib.contextmanager
def _errors(verbose: bool):
    try:
        yield
    except typer.Exit:
        raise
    except KeyboardInterrupt:
        typer.secho("interrupted", fg="red", err=True)
        raise typer.Exit(130) from None
    except FlowcamError as exc:
        _fail(exc, verbose)
    except Exception as exc:  # a bug: say so, traceback only when asked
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
    int, typer.Option(min=32, help="Working resolution: long side in pixels (never upscaled).")
]
Stride = Annotated[
    Optional[int], typer.Option(min=1, help="Fixed keyframe stride in frames instead of the dynamic choice.")
]
FlowTarget = Annotated[
    float,
    typer.Option(help="Dynamic frame skip: mean optical flow between keyframes, as a fraction of the image diagonal."),
]
FlowMethod = Annotated[str, typer.Option("--flow", help="Optical flow: 'dis' (OpenCV, CPU) or 'raft' (needs --flow-weights).")]
FlowWeights = Annotated[
    Optional[Path], typer.Option(help="Local torchvision RAFT weights file for --flow raft (never downloaded).")
]
Verbose = Annotated[bool, typer.Option("--verbose", "-v", help="Show tracebacks and more detail.")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or warnings on stderr.")]
JsonOut = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")]


def _parse_intrinsics(text: str | None):
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise ConfigError(f"--intrinsics {text!r}: expected four numbers fx,fy,cx,cy in pixels of the input")
    return values


@app.command()
def poses(
    video_path: Annotated[Path, typer.Argument(metavar="VIDEO", help="A video file or a folder of images.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (COLMAP model, depth, trajectory).")],
    start: Start = None,
    end: End = None,
    max_frames: MaxFrames = None,
    resolution: Resolution = DEFAULT_RESOLUTION,
    stride: Stride = None,
    flow_target: FlowTarget = DEFAULT_TARGET_FRACTION,
    flow: FlowMethod = "dis",
    flow_weights: FlowWeights = None,
    focal: Annotated[Optional[float], typer.Option(help="Known focal length in pixels of the input video.")] = None,
    fov: Annotated[Optional[float], typer.Option(help="Known horizontal field of view in degrees.")] = None,
    intrinsics: Annotated[
        Optional[str], typer.Option(help="Known intrinsics 'fx,fy,cx,cy' in pixels of the input video.")
    ] = None,
    model: Annotated[Optional[Path], typer.Option(help="Model checkpoint (default: the one shipped with flowcam).")] = None,
    device: Annotated[str, typer.Option(help="'auto' (CUDA when available), 'cpu' or 'cuda'.")] = "auto",
    window: Annotated[int, typer.Option(min=3, help="Keyframes per feed-forward window.")] = 15,
    overlap: Annotated[int, typer.Option(min=2, help="Keyframes shared by consecutive windows (Sim(3)-chained).")] = 3,
    refine: Annotated[
        str, typer.Option(help="'ba': bundle adjustment over flow tracks (removes drift); 'none': feed-forward poses.")
    ] = "ba",
    finetune_steps: Annotated[int, typer.Option(min=0, help="Test-time fine-tuning steps before estimating (0 = off).")] = 0,
    image_size: Annotated[
        str, typer.Option(help="Size of the written images and camera: 'original' (input size) or 'working'.")
    ] = "original",
    depth_size: Annotated[int, typer.Option(min=16, help="Long side of the rendered depth maps before upsampling (the network sees 128 px).")] = 64,
    text: Annotated[bool, typer.Option("--text", help="Also write the COLMAP model as text files.")] = False,
    dense_depth: Annotated[
        bool, typer.Option("--dense-depth", help="Also write COLMAP dense depth maps (stereo/depth_maps/*.geometric.bin).")
    ] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder written by flowcam.")] = False,
    json_out: JsonOut = False,
    quiet: Quiet = False,
    verbose: Verbose = False,
) -> None:
    """Estimate camera poses, intrinsics and depth for VIDEO and write them to --out
    (COLMAP model in sparse/0, images, depth maps, transforms.json, trajectory.tum, summary.json)."""
    from .pipeline import PosesOptions, run_poses

    reporter = TqdmReporter(quiet)
    with _errors(verbose):
        options = PosesOptions(
            start=start, end=end, max_frames=max_frames, resolution=resolution, stride=stride,
            flow_target=flow_target, flow=flow, flow_weights=flow_weights, focal=focal, fov=fov,
            intrinsics=_parse_intrinsics(intrinsics), model=model, device=device, window=window, overlap=overlap,
            refine=refine, finetune_steps=finetune_steps, image_size=image_size, depth_size=depth_size,
            text=text, dense_depth=dense_depth, overwrite=overwrite,
        )
        summary = run_poses(video_path, out, options, reporter)
        if json_out:
            typer.echo(json.dumps(summary, default=str))
        elif not quiet:
            typer.echo(_poses_report(out, summary))


def _poses_report(out: Path, summary: dict) -> str:
    k = summary["keyframes"]
    intr = {**summary["intrinsics"], "written": summary["intrinsics_written"], "fov_deg": summary["fov_deg"]}
    ref = summary["refinement"]
    lines = [
        f"wrote {out}/",
        f"  keyframes      {len(k['indices'])} of {summary['input']['frames_in_range']} frames ({k['method']}), "
        f"all registered",
        f"  intrinsics     fx {intr['written']['fx']:.1f}  fy {intr['written']['fy']:.1f}  "
        f"({intr['fov_deg']:.1f}° horizontal; {intr['method'].split(':')[0]})",
        f"  sparse model   {ref['points3D']} points from {ref['tracks']} flow tracks; reprojection error "
        f"{ref['reprojection_error_px_before']:.2f} px → {ref['reprojection_error_px_after']:.2f} px"
        + (" (bundle adjusted)" if ref["mode"] == "ba" else ""),
        f"  images         {summary['written_image_size'][0]}x{summary['written_image_size'][1]}; depth maps "
        f"{summary['depth_size'][0]}x{summary['depth_size'][1]}",
        f"  time           {summary['timings_s']['total']:.1f} s ("
        + ", ".join(f"{name} {value:.1f}" for name, value in summary["timings_s"].items() if name != "total")
        + ")",
    ]
    if summary["warnings"]:
        lines.append(f"  warnings       {len(summary['warnings'])} (see summary.json)")
    return "\n".join(lines)


def _not_yet(command: str):
    def run(verbose: Verbose = False) -> None:
        with _errors(verbose):
            raise NotImplementedYet(f"'flowcam {command}' is not implemented yet")

    return run


@app.command()
def train(
    data: Annotated[
        Optional[Path],
        typer.Argument(help="A folder of videos and/or image-sequence folders (optional with --synthetic)."),
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Checkpoint to write (.pt); also the --resume point.")] = Path("flowcam.pt"),
    steps: Annotated[int, typer.Option(min=1, help="Total optimisation steps (counting resumed ones).")] = 2000,
    resume: Annotated[bool, typer.Option(help="Continue from the checkpoint at --out.")] = False,
    init: Annotated[Optional[Path], typer.Option(help="Start from this checkpoint's weights (e.g. the shipped model).")] = None,
    synthetic: Annotated[bool, typer.Option(help="Also draw clips from synthetic scenes generated on the fly.")] = True,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 3e-4,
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
    validate_every: Annotated[int, typer.Option(min=0, help="Pose error on held-out synthetic clips every N steps (0 = never).")] = 250,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    device: Annotated[str, typer.Option(help="'auto', 'cpu' or 'cuda'.")] = "auto",
    quiet: Quiet = False,
    verbose: Verbose = False,
) -> None:
    """Train the FlowCam network self-supervised on videos and/or synthetic scenes.

    Multi-GPU or multi-node: launch under torchrun (e.g. torchrun --nproc-per-node 4 -m
    flowcam_cli train ...); each process draws its own clips and rank 0 writes checkpoints.
    Ctrl-C saves a checkpoint and exits; --resume continues."""
    from . import training
    from .model import ModelConfig, ResNet34Encoder, resolve_device

    with _errors(verbose):
        config = training.TrainConfig(
            steps=steps, lr=lr, clip_frames=clip_frames, width=width, height=height, synthetic=synthetic,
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
            out, config, data=data, model_config=model_config, resume=resume, init=init,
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
        typer.Option(help="Where to write the plot PNG (default: eval.png in PRED's folder, or beside PRED's file)."),
    ] = None,
    no_plot: Annotated[bool, typer.Option("--no-plot", help="Do not write the plot.")] = False,
    json_out: JsonOut = False,
    verbose: Verbose = False,
) -> None:
    """Score a trajectory against ground truth: Sim(3)-aligned ATE (GT units and % of path),
    rotation and relative-pose errors, and the FlowCam paper's normalised ATE. Frames are
    matched by source frame number (the last number of an image name)."""
    from . import evaluation

    with _errors(verbose):
        estimate = evaluation.read_trajectory(pred)
        truth = evaluation.read_trajectory(gt)
        frames_dir = gt / "frames" if gt.is_dir() else None
        n_frames = len(list(frames_dir.iterdir())) if frames_dir is not None and frames_dir.is_dir() else None
        result = evaluation.evaluate_trajectory(estimate, truth, n_frames=n_frames)
        metrics = {k: result[k] for k in evaluation.METRIC_KEYS}
        if not no_plot:
            plot = plot or (pred / "eval.png" if pred.is_dir() else pred.with_name(pred.stem + "_eval.png"))
            evaluation.plot_trajectories(
                result["gt_centres"], result["est_centres_aligned"], plot, title=f"{pred.name} vs {gt.name}"
            )
            metrics["plot"] = str(plot)
        if json_out:
            typer.echo(json.dumps(metrics))
            return
        rows = [
            ("frames registered", f"{metrics['registered']} / {metrics['frames']}"),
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


for _name, _help in (
    ("finetune", "Fine-tune the model on one scene written by 'flowcam poses' (test-time adaptation)."),
    ("render", "Render novel views of a scene written by 'flowcam poses'."),
):
    app.command(_name, help=_help)(_not_yet(_name))


def main() -> None:
    app()
