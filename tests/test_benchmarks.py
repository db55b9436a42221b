"""Benchmarks that cannot rot: every script in benchmarks/ starts and explains itself (`--help`),
so that an API it uses cannot move without a test noticing."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO

SCRIPTS = sorted(p for p in (REPO / "benchmarks").glob("*.py") if p.name != "common.py")


def test_every_benchmark_script_starts_and_explains_itself():
    assert len(SCRIPTS) >= 10
    running = {p.name: subprocess.Popen([sys.executable, str(p), "--help"], stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True, cwd=p.parent) for p in SCRIPTS}
    for name, process in running.items():
        stdout, stderr = process.communicate(timeout=120)
        assert process.returncode == 0, f"{name}: {stderr[-2000:]}"
        assert stdout.startswith("usage:"), f"{name}: {stdout[:200]}"


def test_every_name_a_benchmark_imports_from_flowcam_exists():
    """The scripts import much of flowcam inside their functions (`--help` stays quick): each of
    those names must still be where the script looks for it."""
    import ast
    import importlib

    missing = []
    for path in SCRIPTS:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("flowcam_cli"):
                if not _is_module(node.module):
                    missing.append(f"{path.name}: {node.module}")
                    continue
                module = importlib.import_module(node.module)
                missing += [f"{path.name}: {node.module}.{a.name}" for a in node.names
                            if not hasattr(module, a.name) and not _is_module(f"{node.module}.{a.name}")]
            elif isinstance(node, ast.Import):
                missing += [f"{path.name}: {a.name}" for a in node.names
                            if a.name.startswith("flowcam_cli") and not _is_module(a.name)]
    assert not missing, missing


def _is_module(name: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False
