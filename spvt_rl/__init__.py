"""spvt-rl: vision-based neural-network controllers with semi-probabilistic safety guarantees.

Layers (data flows one way, see DESIGN.md): tasks -> data -> models -> bounds + verify ->
objectives + trainers; the `python -m spvt_rl.<verb>` entry points tie them together.
"""

import os

# MuJoCo picks its GL backend at import time; offscreen EGL is the one that works headless.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
