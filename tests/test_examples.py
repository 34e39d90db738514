"""`tools/examples/`: the SAC agent with SafetyLoss (built from the chain modules) runs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_sac_with_safety_loss_runs() -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools/examples/sac_with_safety_loss.py"), "--frames", "40"],
        capture_output=True, text=True, timeout=300, env=env, cwd=ROOT,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert "loss_safety" in out.stdout and "after:" in out.stdout
