"""`python -m flowcam_cli` (also what torchrun launches with -m)."""

from .cli import main

main()
