"""Does a refactor leave every result as it was? Runs `flowcam poses` (through the command line)
on the bundled example and on synthetic orbit, forward and shake clips, each without and with
`--intrinsics`, and compares two such runs file by file:

- the COLMAP models (every sparse/N): cameras, image poses and points equal to --tolerance
  (1e-9 by default), the same point tracks;
- the depth folder, images and every other written file byte-equal;
- summary.json and transforms.json equal as data, apart from timings (keys named *seconds*,
  timings_s) and the code version (flowcam_version, schema_version).

    python benchmarks/same_results.py run --work W --name before     # on the old code
    python benchmarks/same_results.py run --work W --name after      # on the new code
    python benchmarks/same_results.py compare W/before W/after       # exit 1 on any difference

`run` writes the synthetic inputs once into W/inputs (both runs read the same files) and one
output folder per case into W/NAME; `run --against W/before` compares as it goes. Runs use
--threads 1 so that the adjustment is repeatable to the last bit.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
KINDS = ("orbit", "forward", "shake")
SIZE = (192, 144)  # small clips: every stage runs, in seconds
FRAMES = 36
IGNORED = {"timings_s", "flowcam_version", "schema_version"}


def cases(inputs: Path) -> dict[str, tuple[Path, list[str]]]:
    """name → (input, extra flags)."""
    out = {"example": (REPO / "examples" / "orbit_room.mp4", [])}
    for kind in KINDS:
        folder = inputs / kind
        k = [float(v) for v in (folder / "intrinsics.txt").read_text().split()[:4]]
        out[kind] = (folder / "video.mp4", [])
        out[f"{kind}_k"] = (folder / "video.mp4", ["--intrinsics", ",".join(f"{v:.10g}" for v in k)])
    return out


def make_inputs(inputs: Path) -> None:
    from flowcam_cli.training import synthetic

    for n, kind in enumerate(KINDS):
        folder = inputs / kind
        if (folder / "video.mp4").is_file():
            continue
        seq = synthetic.render_sequence(kind, "room", n_frames=FRAMES, width=SIZE[0], height=SIZE[1], seed=40 + n)
        synthetic.write_sequence(seq, folder)


def run(work: Path, name: str, only: list[str] | None, against: Path | None, new_keys: bool = False) -> int:
    inputs = work / "inputs"
    make_inputs(inputs)
    target = work / name
    target.mkdir(parents=True, exist_ok=True)
    failures = 0
    for case, (path, flags) in cases(inputs).items():
        if only and case not in only:
            continue
        out = target / case
        tick = time.perf_counter()
        cmd = [sys.executable, "-m", "flowcam_cli", "poses", str(path), "--out", str(out), "--overwrite",
               "--threads", "1", "--quiet", *flags]
        done = subprocess.run(cmd, capture_output=True, text=True)
        row = {"case": case, "rc": done.returncode, "seconds": round(time.perf_counter() - tick, 1)}
        if done.returncode:
            row["stderr"] = done.stderr.strip().splitlines()[-1:]
        if against is not None:
            problems = compare(against / case, out, new_keys=new_keys)
            row["same"] = not problems
            row["differences"] = problems[:10]
            failures += bool(problems)
        print(json.dumps(row), flush=True)
    return failures


# -- the comparison ---------------------------------------------------------------------------


def _strip(value):
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if k not in IGNORED and "seconds" not in k}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    return value


def _json_differences(a, b, where: str) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{where}.{k}: only in the first" for k in a.keys() - b.keys()]
        out += [f"{where}.{k}: only in the second" for k in b.keys() - a.keys()]
        for k in sorted(a.keys() & b.keys()):
            out += _json_differences(a[k], b[k], f"{where}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for n, (x, y) in enumerate(zip(a, b)) for d in _json_differences(x, y, f"{where}[{n}]")]
    same = a == b or (isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b))
    return [] if same else [f"{where}: {str(a)[:60]} != {str(b)[:60]}"]


def _model(folder: Path) -> dict:
    import pycolmap

    rec = pycolmap.Reconstruction(str(folder))
    cameras = {cid: np.array(c.params) for cid, c in rec.cameras.items()}
    images = {im.name: (im.camera_id, np.array(im.cam_from_world().matrix())) for im in rec.images.values()}
    names = {iid: im.name for iid, im in rec.images.items()}
    points = sorted((tuple(sorted((names[e.image_id], e.point2D_idx) for e in p.track.elements)), p.xyz.copy(),
                     tuple(p.color), p.error) for p in rec.points3D.values())
    return {"cameras": cameras, "images": images, "points": points}


def _model_differences(a: Path, b: Path, tolerance: float) -> list[str]:
    ma, mb = _model(a), _model(b)
    out = []
    if ma["cameras"].keys() != mb["cameras"].keys() or any(
            not np.allclose(ma["cameras"][c], mb["cameras"][c], rtol=0, atol=tolerance) for c in ma["cameras"]):
        out.append(f"{a.name}: cameras differ")
    if ma["images"].keys() != mb["images"].keys():
        out.append(f"{a.name}: other images")
    else:
        worst = max((np.abs(ma["images"][n][1] - mb["images"][n][1]).max() for n in ma["images"]), default=0.0)
        if worst > tolerance:
            out.append(f"{a.name}: image poses differ by up to {worst:.3g}")
    if len(ma["points"]) != len(mb["points"]):
        out.append(f"{a.name}: {len(ma['points'])} != {len(mb['points'])} points")
    elif any(pa[0] != pb[0] or pa[2] != pb[2] for pa, pb in zip(ma["points"], mb["points"])):
        out.append(f"{a.name}: point tracks or colours differ")
    else:
        worst = max((np.abs(pa[1] - pb[1]).max() for pa, pb in zip(ma["points"], mb["points"])), default=0.0)
        if worst > tolerance:
            out.append(f"{a.name}: points differ by up to {worst:.3g}")
    return out


def compare(a: Path, b: Path, tolerance: float = 1e-9, new_keys: bool = False) -> list[str]:
    """What differs between two `flowcam poses` folders (empty: the same results); with
    `new_keys`, keys only the second's JSON files hold (a change that adds a figure) are not
    differences."""
    if not (a / "summary.json").is_file() or not (b / "summary.json").is_file():
        return [f"{a if not (a / 'summary.json').is_file() else b}: no result"]
    out = []
    files_a = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    files_b = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    skip = lambda p: p.parts[0] in ("work",) or p.name.startswith(".flowcam")  # noqa: E731 (stage results differ in keys)
    out += [f"{p}: only in the first" for p in sorted(files_a - files_b) if not skip(p)]
    out += [f"{p}: only in the second" for p in sorted(files_b - files_a) if not skip(p)]
    models = set()
    for rel in sorted(files_a & files_b):
        if skip(rel):
            continue
        if rel.parts[0] == "sparse" and rel.suffix == ".bin":
            models.add(rel.parent)
            continue
        if rel.suffix == ".json":
            left, right = (_strip(json.loads((root / rel).read_text())) for root in (a, b))
            out += [d for d in _json_differences(left, right, str(rel))
                    if not (new_keys and d.endswith("only in the second"))]
        elif (a / rel).read_bytes() != (b / rel).read_bytes():
            out.append(f"{rel}: bytes differ")
    for model in sorted(models):
        out += _model_differences(a / model, b / model, tolerance)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    runner = sub.add_parser("run", help="run every case into WORK/NAME")
    runner.add_argument("--work", type=Path, required=True, help="scratch folder (inputs and runs are kept)")
    runner.add_argument("--name", required=True, help="this run's folder under --work")
    runner.add_argument("--cases", nargs="*", default=None, help="only these cases (example, orbit, orbit_k, ...)")
    runner.add_argument("--against", type=Path, default=None, help="compare each case with this earlier run")
    runner.add_argument("--new-keys", action="store_true", help="keys only the new run's JSON holds are no difference")
    comparer = sub.add_parser("compare", help="compare two runs; exit 1 when anything differs")
    comparer.add_argument("first", type=Path)
    comparer.add_argument("second", type=Path)
    comparer.add_argument("--tolerance", type=float, default=1e-9)
    comparer.add_argument("--new-keys", action="store_true", help="keys only the second run's JSON holds are no difference")
    args = parser.parse_args()
    if args.command == "run":
        return 1 if run(args.work, args.name, args.cases, args.against, args.new_keys) else 0
    failures = 0
    for case in sorted(p.name for p in args.first.iterdir() if (p / "summary.json").is_file()):
        problems = compare(args.first / case, args.second / case, args.tolerance, args.new_keys)
        print(json.dumps({"case": case, "same": not problems, "differences": problems[:20]}), flush=True)
        failures += bool(problems)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
