"""flowcam-cli: camera poses, intrinsics and depth from ordinary video (FlowCam)."""

from pathlib import Path

__version__ = "0.1.0.dev0"
DEFAULT_CHECKPOINT = Path(__file__).parent / "weights" / "default.pt"  # the shipped model
