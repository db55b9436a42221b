"""flowcam-cli: camera poses, intrinsics and depth from ordinary video (FlowCam)."""

import os
import sys
import warnings
from pathlib import Path

__version__ = "0.1.0.dev0"
DEFAULT_CHECKPOINT = Path(__file__).parent / "weights" / "default.pt"  # the shipped model

# FFmpeg's own complaints about a broken file go to stderr beside flowcam's one-line error:
# keep them out unless asked for (set OPENCV_FFMPEG_LOGLEVEL to see them)
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

if "pycolmap" in sys.modules and "cv2" not in sys.modules:
    # too late to load OpenCV first (`colmap._import_pycolmap`): say so instead of crashing later
    warnings.warn("pycolmap was imported before OpenCV (cv2): OpenCV's PNG writer may then corrupt memory and "
                  "abort the process; import cv2 or flowcam_cli before pycolmap", RuntimeWarning, stacklevel=2)
