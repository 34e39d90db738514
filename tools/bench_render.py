"""Frames per second of each task's true camera (MuJoCo offscreen, EGL, software rasteriser here).

    python tools/bench_render.py                 # all tasks, 512 frames each
    python tools/bench_render.py --tasks drone --frames 1024 --factor 1

Prints wall-clock and process-CPU frames/s for `Camera.render` (states from the data range, one
omega per image, grayscale, area-downsampled, sensor noise) and the time split between the
scene plan (numpy), MuJoCo (update + draw + read-back) and the post-processing. The machine is
shared: wall-clock numbers drop when other jobs run, the CPU-time column moves less.
"""

from __future__ import annotations

import argparse
import time

import torch

import spvt_rl  # noqa: F401  (sets MUJOCO_GL=egl before mujoco is imported)
from spvt_rl.tasks import make_task


def bench(name: str, frames: int, factor: int | None, tiles: int | None) -> dict[str, float]:
    task = make_task({"name": name})
    options = {}
    if factor is not None:
        options["factor"] = factor
    if tiles is not None:
        options["tiles"] = tiles
    camera = task.make_camera(**options)
    g = torch.Generator().manual_seed(0)
    states = task.sample_data_states(frames, g)
    omega = camera.sample_omega(frames, g)
    camera.render(states[:32], omega=omega[:32])  # contexts, first-frame costs
    wall, cpu = time.perf_counter(), time.process_time()
    camera.render(states, omega=omega)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    # split: plan only (numpy), then the full frame pipeline without the camera's post-processing
    scene = camera.scenes[0]
    s_np = states.double().numpy()
    o_np = {k: v.numpy() for k, v in omega.items()}
    t = time.perf_counter()
    scene.plan(s_np, o_np)
    plan = time.perf_counter() - t
    h, w = camera.render_size
    t = time.perf_counter()
    if len(camera.scenes) == 1:
        scene.render_frames(s_np, o_np, h, w, camera.tiles, gray=True)
    frames_time = time.perf_counter() - t if len(camera.scenes) == 1 else float("nan")
    camera.close()
    return {
        "fps_wall": frames / wall,
        "fps_cpu": frames / cpu,
        "ms_plan": 1e3 * plan / frames,
        "ms_frames": 1e3 * frames_time / frames,
        "ms_total": 1e3 * wall / frames,
        "render": f"{h}x{w}",
        "image": "x".join(str(x) for x in task.image_shape[1:]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["taxi", "lane", "minicity", "drone"])
    parser.add_argument("--frames", type=int, default=512)
    parser.add_argument("--factor", type=int, default=None, help="render factor (task default)")
    parser.add_argument("--tiles", type=int, default=None, help="frames per read-back")
    args = parser.parse_args()
    print(
        f"{'task':9s} {'image':>6s} {'render':>8s} {'fps wall':>9s} {'fps cpu':>8s} "
        f"{'ms/frame':>9s} {'plan':>6s} {'mujoco+haze':>11s}"
    )
    for name in args.tasks:
        r = bench(name, args.frames, args.factor, args.tiles)
        print(
            f"{name:9s} {r['image']:>6s} {r['render']:>8s} {r['fps_wall']:9.0f} "
            f"{r['fps_cpu']:8.0f} {r['ms_total']:9.2f} {r['ms_plan']:6.3f} {r['ms_frames']:11.2f}"
        )


if __name__ == "__main__":
    main()
