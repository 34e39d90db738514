"""Benchmark: the SPVT safety loss (`SafetyLoss`), forward + backward, per state and step.

Loads a task's generator and anchor as the commands do (carla_ref: the authors' released
models; other tasks: the stage cache, or `--generator` / `--controller` files), draws `--batch`
initial states and times `loss(td)["loss_safety"].backward()` at horizon `--k`, best of
`--repeat` runs after one warm-up. The issue's target on carla_ref at K=10: at most 2 ms per
state and step (one SPVT epoch of 30,000 states at K=10 in about 10 minutes).

    python tools/bench_safety_loss.py --task carla_ref \\
        --reference-dir ../shared/reference/spvt_carla --batch 32 --k 10
    python tools/bench_safety_loss.py --task lane --generator results/lane/generator.pt \\
        --controller results/lane/spvt.pt

Run it on an otherwise idle machine: two torch jobs on 2 cores slow each other 3x to 5x.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from spvt_rl.artifacts.models import load_generator_file, load_models
from spvt_rl.config import compose_with, to_container
from spvt_rl.models.checkpoint import load_module
from spvt_rl.objectives import SafetyLoss
from spvt_rl.runtime import resolve_device, synchronize
from spvt_rl.tasks import make_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="carla_ref")
    parser.add_argument("--reference-dir", default=None, help="carla_ref: the released models")
    parser.add_argument("--generator", default=None, help="a generator checkpoint")
    parser.add_argument("--controller", default=None, help="a controller checkpoint")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--bounds", default="crown")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N | auto")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    values = {} if args.reference_dir is None else {"task.reference_dir": args.reference_dir}
    cfg = compose_with({"task": args.task}, values)
    task = make_task(cfg.task)
    if args.generator and args.controller:
        generator = load_generator_file(args.generator, task)
        controller = load_module(args.controller)
    else:
        generator, controller = load_models(cfg, task)
    device = resolve_device(args.device)
    controller = controller.to(device=device, dtype=torch.float32).eval()
    generator = generator.to(device=device, dtype=torch.float32).eval()
    loss = SafetyLoss(
        generator, controller, task, horizon=args.k, bounds=args.bounds,
        bound_options=to_container(cfg.loss.bound_options),  # as the trainers pass them
    )  # fmt: skip
    states = task.sample_initial_states(args.batch, torch.Generator().manual_seed(args.seed))
    td = TensorDict({"state": states.float()}, batch_size=[args.batch], device=device)
    times = []
    for _ in range(args.repeat + 1):  # the first run warms up (traces the bound graph)
        controller.zero_grad(set_to_none=True)
        synchronize(device)
        t0 = time.perf_counter()
        loss(td.clone())["loss_safety"].backward()
        synchronize(device)
        times.append(time.perf_counter() - t0)
    best = min(times[1:])
    per = 1e3 * best / (args.batch * args.k)
    print(
        f"{args.task}: SafetyLoss({args.bounds}) forward + backward, batch {args.batch}, "
        f"K={args.k}, {device}, {torch.get_num_threads()} threads: best {best:.2f} s of "
        f"{args.repeat}, "
        f"{per:.2f} ms per state and step (target on carla_ref at K=10: <= 2 ms)"
    )


if __name__ == "__main__":
    main()
