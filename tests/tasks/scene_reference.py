"""Reference frames of every task's MuJoCo camera, to hold the scenes' construction fixed.

`render_reference()` renders fixed states and omegas of each task as full-resolution luma
(before downsampling and sensor noise). `python -m tests.tasks.scene_reference` rewrote
`tests/tasks/scene_luma.npz` from the hand-written MJCF builder, before the scenes moved to
`dm_control.mjcf`; `test_render.py` holds today's scenes to it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from spvt_rl.tasks import make_task

TASKS = ("taxi", "lane", "minicity", "drone")
REFERENCE = Path(__file__).resolve().parent / "scene_luma.npz"
FRAMES = 6


def render_reference(task_name: str) -> np.ndarray:
    """Luma [FRAMES, H*f, W*f] (uint8 levels as float) of fixed data states and omegas."""
    task = make_task({"name": task_name})
    camera = task.make_camera()
    g = torch.Generator().manual_seed(11)
    states = task.sample_data_states(FRAMES, g)
    omega = camera.sample_omega(FRAMES, g)
    return np.asarray(camera.render_gray(states, omega), dtype=np.float32)


def main() -> None:
    np.savez_compressed(
        REFERENCE, **{name: np.rint(render_reference(name)).astype(np.uint8) for name in TASKS}
    )
    print(f"wrote {REFERENCE}")


if __name__ == "__main__":
    main()
