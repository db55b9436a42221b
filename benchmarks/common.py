"""What the benchmark scripts share: where the shared data and the referee are, the scratch
folder and JSON options, and result rows printed as they come and kept as JSON."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
TRAJEVAL = SHARED.parent / "tools" / "trajeval.py"


def add_output_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (kept); default a temporary one")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")


def work_folder(path: Path | None, prefix: str) -> Path:
    work = path or Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    return work


class Rows(list):
    """Result rows: each printed as a JSON line when added, and all rewritten to `path` (if any),
    so that a benchmark stopped half-way keeps what it measured."""

    def __init__(self, path: Path | None):
        super().__init__()
        self.path = path

    def add(self, row: dict, shown: dict | None = None) -> None:
        self.append(row)
        print(json.dumps(row if shown is None else shown), flush=True)
        if self.path:
            self.path.write_text(json.dumps(self, indent=1))


def parse_with_output(parser: argparse.ArgumentParser, prefix: str):
    """The output options added and the arguments parsed: (args, scratch folder, rows)."""
    add_output_options(parser)
    args = parser.parse_args()
    return args, work_folder(args.work, prefix), Rows(args.json)

