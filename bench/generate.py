"""Synthetic broadcast-like captures with ground truth: the add-on's generator (``addon/synthesis.py``).

    .venv/bin/python -m bench.generate OUT --clip data/mocap/cmu_mb/09_01.bvh --cameras 3 --frames 60
    .venv/bin/python -m bench.generate OUT --preset lab --frames 60      # like real_lab_4cam (addon.synthesis.lab_spec)
"""
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture, lab_spec, main  # noqa: E402,F401

if __name__ == "__main__":
    sys.exit(main())
