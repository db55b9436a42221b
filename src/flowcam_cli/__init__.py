"""flowcam-cli: camera poses, intrinsics and depth from ordinary video (FlowCam)."""

__version__ = "0.1.0.dev0"
