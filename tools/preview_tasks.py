"""One figure of all four stand-in cameras (docs/tasks_preview.png for the README).

    python tools/preview_tasks.py --out docs/tasks_preview.png

Per task one row of camera views (a state from the initial distribution, four perceptual
environments omega) and below it the grayscale images the controller and the generator see.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

import spvt_rl  # noqa: F401  (sets MUJOCO_GL=egl before mujoco is imported)
from spvt_rl.tasks import make_task

TITLES = {
    "taxi": "taxi (X-Plane runway)",
    "lane": "lane (CARLA towns)",
    "minicity": "minicity (F1Tenth mat)",
    "drone": "drone (AirSim neighbourhood)",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/tasks_preview.png"))
    parser.add_argument("--omegas", type=int, default=4)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(TITLES)
    cols = args.omegas
    # every image fills its cell's width: 2:1 rows for the path tasks, 1:1 for the drone
    ratios = [1.0, 1.0] * (len(names) - 1) + [2.0, 2.0]
    fig, axes = plt.subplots(
        2 * len(names),
        cols,
        figsize=(1.9 * cols, 1.9 * 0.5 * sum(ratios) * 1.12),
        gridspec_kw={"height_ratios": ratios},
        squeeze=False,
    )
    g = torch.Generator().manual_seed(args.seed)
    for r, name in enumerate(names):
        task = make_task({"name": name})
        camera = task.make_camera()
        state = task.sample_initial_states(1, g).repeat(cols, 1)
        omega = camera.sample_omega(cols, g)
        _, h, w = task.image_shape
        size = (80, 160) if w > h else (110, 110)
        views = camera.render_rgb(state, omega, size=size)
        small = camera.render(state, omega=omega)
        camera.close()
        for c in range(cols):
            axes[2 * r, c].imshow(views[c])
            axes[2 * r + 1, c].imshow(
                small[c, 0].numpy(), cmap="gray", vmin=-1, vmax=1, interpolation="nearest"
            )
        axes[2 * r, 0].set_title(f"{TITLES[name]}: camera views", fontsize=7, loc="left")
        axes[2 * r + 1, 0].set_title(f"{h}x{w} gray images", fontsize=6, loc="left")
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout(pad=0.2, h_pad=0.3, w_pad=0.2)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
