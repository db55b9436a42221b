"""flowcam-cli: camera poses, intrinsics and depth from ordinary video (FlowCam)."""

import os
from pathlib import Path

__version__ = "0.1.0.dev0"
DEFAULT_CHECKPOINT = Path(__file__).parent / "weights" / "default.pt"  # the shipped model

# FFmpeg's own complaints about a broken file go to stderr beside flowcam's one-line error:
# keep them out unless asked for (set OPENCV_FFMPEG_LOGLEVEL to see them)
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
