"""Benchmark of spvt_rl.bounds.compute_bounds: milliseconds per sample and peak memory.

Cases:
  carla  the authors' CARLA generator + controller (../shared/reference/spvt_carla), batch 2000,
         z in [-0.8, 0.8]^10, state box of width (2 cm, 0.5 deg) around the released states;
  drone  a drone-sized CNN generator (7-dim state + 10-dim latent -> 64x64, base 24 channels,
         2 residual blocks, BatchNorm2d, ConvTranspose2d; the project's CNNGenerator) followed by
         an MLP controller (512, 512, 512, 100) -> 4, batch 32;
  drone-task
         the drone task's own trained pair (`--drone-generator`, `--drone-controller`: the
         generator.pt and anchor.pt of its stage cache or of a run), float32 as the safety
         loss uses it, point states from the task's initial distribution, z in its latent
         box, the task's crown_max_neurons (16); the table adds the median action width
         (max over the 4 outputs; the whole range is 2);
  additive, additive-fused
         a lane-sized AdditiveLatentGenerator(scene_activation="none", hidden (256, 256),
         condition 6, latent 10, 8x16 images) + MLPController (128, 64, 32, 8) -> 1, random
         weights, 200 point states, z in [-1, 1]^10: the plain composition (generic pass) and
         the exact fused dense chain (`perception_module`, through
         `spvt_rl.verify.fusion.bound_composition`: its IBP precondition check included).

`--vs-auto-lirpa` measures what users run instead, against auto_LiRPA in the same process: the
authors' CARLA generator with their anchor (or `--lirpa-controller`, e.g. the README's
results/carla_ref/spvt.pt, whose split verification is the costly one) on `--lirpa-batch` (500)
of the released states, in `--lirpa-dtype` (float64, verify's default: our float32 bounds carry
a rounding budget), on point boxes, on boxes 2 cm x 0.5 deg wide around them (narrower than
the reach boxes, so the bounds are not all the whole action range), on reach-sized boxes (the state boxes of our coupled CROWN
reach at steps 5 and 10) and on the pieces that the split verification bounds (the split reach,
`SPLIT`, at the same steps), z in the latent box. It times our CROWN with the API's defaults
(float64 rows, `intersect_intermediate=True`, `smooth_s_shaped=True`: the tanh relaxation of
auto_LiRPA's newest release), with the classic tanh relaxation (`smooth_s_shaped=False`) and
with verify's settings (`conf/bounds`: `row_precision="float32"`, float32 products for the
intermediate rows, each bound lowered by its float32 rounding budget, and the classic tanh),
auto_LiRPA's CROWN and its IBP (a user intersects the two), and reports ms per box,
the ratio and the share of outputs where ours is looser or tighter than auto_LiRPA CROWN
intersected with IBP. auto_LiRPA is never a dependency: put a checkout on
PYTHONPATH (the run prints a clear line and stops where it is not importable):

    PYTHONPATH=/path/to/auto_LiRPA python tools/bench_bounds.py --vs-auto-lirpa --threads 2

Each (case, method) runs in its own subprocess so its peak resident memory is its own; the
table shows the wall time of the best of `--repeat` runs, the CPU time of the process (all
threads; on a machine shared with other jobs the wall time is inflated), and the peak RSS
above the process's baseline after loading the models. Usage (from the repository root):

    python tools/bench_bounds.py                       # both cases, all four methods
    python tools/bench_bounds.py --cases carla --methods crown --repeat 3
    python tools/bench_bounds.py --cases additive additive-fused --methods crown --threads 1
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

METHODS = ("ibp", "crown", "crown-ibp", "alpha-crown")
# Drone case: CROWN intermediate bounds for its conv layers (6k-25k neurons, each a backward
# pass through the whole generator) would take hours, so CROWN keeps IBP bounds for layers
# with more than 128 unstable neurons and alpha-CROWN optimises over IBP intermediates.
CASES = ("carla", "drone", "drone-task", "additive", "additive-fused")
#: the drone task's own setting (conf/task/drone.yaml, crown_max_neurons 16)
DRONE_TASK_OPTIONS = {"crown": {"crown_max_neurons": 16}, "crown-ibp": {"crown_max_neurons": 16}}
DRONE_METHOD_OPTIONS = {
    "crown": {"crown_max_neurons": 128},
    "alpha-crown": {"intermediate": "ibp"},
}


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


#: the reach-sized CARLA state box (d, psi) in SI: 2 cm x 0.5 deg, centred on a released state
REACH_BOX_WIDTH = (0.02, math.radians(0.5))


def _carla_case(reference_dir: Path, batch: int):
    import torch

    from spvt_rl.models.closed_loop import PerceptionController
    from spvt_rl.models.reference import (
        load_reference_controller,
        load_reference_generator,
        load_reference_states,
    )

    module = PerceptionController(
        load_reference_generator(reference_dir), load_reference_controller(reference_dir)
    ).eval()
    states = load_reference_states(reference_dir)[:batch]
    half = torch.tensor(REACH_BOX_WIDTH) / 2
    z_lo, z_hi = torch.full((batch, 10), -0.8), torch.full((batch, 10), 0.8)
    return module, (z_lo, states - half), (z_hi, states + half)


def _drone_case(batch: int):
    import torch

    from spvt_rl.models.closed_loop import PerceptionController
    from spvt_rl.models.cnn_generator import CNNGenerator
    from spvt_rl.models.controller import MLPController

    torch.manual_seed(0)
    g = CNNGenerator(10, 7, image_shape=(1, 64, 64), embed_dim=128, base_channels=24,
                     n_res_blocks=2)  # fmt: skip
    c = MLPController((1, 64, 64), 4, hidden=(512, 512, 512, 100))
    module = PerceptionController(g, c)
    with torch.no_grad():  # realistic BatchNorm statistics: a few training-mode passes
        module.train()
        for _ in range(3):
            module(torch.rand(64, 10) * 1.6 - 0.8, torch.randn(64, 7) * 0.5)
    module.eval()
    s = torch.randn(batch, 7) * 0.5
    half = torch.full((batch, 7), 0.01)
    z_lo, z_hi = torch.full((batch, 10), -0.8), torch.full((batch, 10), 0.8)
    return module, (z_lo, s - half), (z_hi, s + half)


def _drone_task_case(batch: int, generator: str, controller: str):
    import torch

    from spvt_rl.config import compose_with
    from spvt_rl.models.checkpoint import load_module
    from spvt_rl.models.closed_loop import perception_module
    from spvt_rl.tasks import make_task

    if not (generator and controller):
        raise SystemExit("drone-task needs --drone-generator and --drone-controller")
    task = make_task(compose_with({"task": "drone"}, {}).task)
    g, c = load_module(generator).float().eval(), load_module(controller).float().eval()
    s = task.sample_initial_states(batch, torch.Generator().manual_seed(0)).float()
    c_lo, c_hi = task.condition_bounds(s, s)
    z_lo, z_hi = task.latent_box(batch, device=s.device, dtype=s.dtype)
    return perception_module(g, c, task.latent_bound), (z_lo, c_lo), (z_hi, c_hi)


def _additive_case(batch: int, fused: bool):
    import torch

    from spvt_rl.models.closed_loop import PerceptionController, perception_module
    from spvt_rl.models.controller import MLPController
    from spvt_rl.models.generator import AdditiveLatentGenerator

    torch.manual_seed(0)
    g = AdditiveLatentGenerator(10, 6, (1, 8, 16), hidden=(256, 256), scene_activation="none")
    c = MLPController((1, 8, 16), 1, hidden=(128, 64, 32, 8))
    g, c = g.double().eval(), c.double().eval()
    module = perception_module(g, c, 1.0) if fused else PerceptionController(g, c)
    s = torch.randn(batch, 6, dtype=torch.float64) * 0.3
    z = torch.ones(batch, 10, dtype=torch.float64)
    return module, (-z, s), (z, s)


def worker(args: argparse.Namespace) -> None:
    import torch

    from spvt_rl.runtime import resolve_device, synchronize
    from spvt_rl.verify.fusion import bound_composition

    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    if args.case == "carla":
        module, lo, hi = _carla_case(Path(args.reference_dir), args.batch)
    elif args.case == "drone":
        module, lo, hi = _drone_case(args.batch)
    elif args.case == "drone-task":
        module, lo, hi = _drone_task_case(args.batch, args.drone_generator, args.drone_controller)
    else:
        module, lo, hi = _additive_case(args.batch, fused=args.case == "additive-fused")
    module = module.to(device)
    lo, hi = tuple(t.to(device) for t in lo), tuple(t.to(device) for t in hi)
    options = json.loads(args.options)
    base = _rss_mb()
    times, cpu = [], []
    with torch.no_grad():
        for _ in range(args.repeat):
            synchronize(device)
            t0, c0 = time.perf_counter(), time.process_time()
            # compute_bounds, or the fused chain where its precondition holds
            lb, ub, _, _ = bound_composition(module, lo, hi, args.method, **options)
            synchronize(device)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    batch = lo[0].shape[0]
    peak = (
        torch.cuda.max_memory_allocated(device) / 2**20
        if device.type == "cuda"
        else _peak_rss_mb() - base
    )
    print(
        json.dumps(
            {
                "ms_per_sample": min(times) / batch * 1e3,
                "cpu_ms_per_sample": min(cpu) / batch * 1e3,
                "seconds": min(times),
                "peak_mb": peak,
                "mean_width": float((ub - lb).mean()),
                "median_max_width": float((ub - lb).flatten(1).amax(1).median()),
                "median_ms_per_sample": sorted(times)[len(times) // 2] / batch * 1e3,
            }
        )
    )


#: the state splitting of the README's split verification (`verify.split_widths`,
#: `verify.max_pieces`): its pieces are the boxes that run bounds
SPLIT = {"split_widths": [None, 0.003], "max_pieces": 16}


def _carla_pair(reference_dir: Path, controller: str):
    """The carla_ref task, the authors' generator and the controller to compare with: the
    released anchor, or the checkpoint at `controller` (e.g. results/carla_ref/spvt.pt)."""
    from spvt_rl.models.checkpoint import load_module
    from spvt_rl.tasks import make_task

    task = make_task({"name": "carla_ref", "params": {"reference_dir": str(reference_dir)}})
    c = load_module(controller, what="controller") if controller else task.pretrained_anchor()
    return task, task.pretrained_generator().eval(), c.eval()


def _reach_boxes(task, g, c, batch: int, steps=(0, 5, 10)):
    """{label: (lo, hi)}: the coupled CROWN reach boxes of generator g and controller c
    (float64, SI) from `batch` released point states, at the given steps (step 0: the points),
    of the states that verify bounds there (still safe); and the pieces their split reach
    (`SPLIT`) bounds at the same steps after 0; and boxes 2 cm x 0.5 deg wide around the
    points (`REACH_BOX_WIDTH`). Each set is cycled to `batch` boxes."""
    from spvt_rl.verify.reach import reach

    g, c = copy.deepcopy(g).double(), copy.deepcopy(c).double()
    s0 = task.reference_states[:batch].double()
    res = reach(g, c, task, s0, s0, max(steps), "crown")
    boxes = {}
    for k in steps:  # the boxes verify bounds at step k: rows still safe
        rows = res.propagated[k].nonzero(as_tuple=True)[0]
        if rows.numel() == 0:
            raise RuntimeError(f"no state of the sample is still safe at reach step {k}")
        label = "points" if k == 0 else f"reach step {k}"
        boxes[label] = (_cycle(res.lower[k][rows], batch), _cycle(res.upper[k][rows], batch))
        if k == 0:  # the reach-sized box of the issue that asked for this comparison
            half = s0.new_tensor(REACH_BOX_WIDTH) / 2
            boxes["2 cm x 0.5 deg"] = (s0 - half, s0 + half)
    few = s0[: max(1, batch // 5)]  # the pieces of a fifth of the states fill the batch
    split = reach(g, c, task, few, few, max(steps), "crown", **SPLIT)
    for k in steps[1:]:
        lo, hi, _ = split.pieces[k]
        if lo.shape[0] == 0:
            raise RuntimeError(f"no piece of the split reach is left at step {k}")
        boxes[f"pieces step {k}"] = (_cycle(lo, batch), _cycle(hi, batch))
    return boxes


def _cycle(t, batch: int):
    """The rows of t repeated (in order) to exactly `batch` rows."""
    reps = (batch + t.shape[0] - 1) // t.shape[0]
    return t.repeat(reps, *([1] * (t.dim() - 1)))[:batch]


def _joint_input(module, latent_dim: int, input_dim: int, dtype):
    """module(z, condition) as a function of one input x = [z, condition]: auto_LiRPA cannot
    concatenate two separately perturbed inputs (ours takes the two inputs; the same function
    on the same box). The split is a product with 0/1 selection matrices (exact), since
    auto_LiRPA's slice bound fails in float64."""
    import torch
    from torch import nn

    class JointInput(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.inner = module
            eye = torch.eye(input_dim, dtype=dtype)
            self.register_buffer("take_z", eye[:, :latent_dim].contiguous())
            self.register_buffer("take_c", eye[:, latent_dim:].contiguous())

        def forward(self, x):
            return self.inner(x @ self.take_z, x @ self.take_c)

    return JointInput().eval()


def _lirpa_compare(args: argparse.Namespace) -> None:
    """Our CROWN against auto_LiRPA's on point and reach-sized boxes (see the docstring)."""
    import torch

    try:
        from auto_LiRPA import BoundedModule, BoundedTensor, PerturbationLpNorm
    except ImportError as err:
        print(f"auto_LiRPA is not importable ({err}); put a checkout on PYTHONPATH to compare")
        return
    from spvt_rl.bounds import compute_bounds
    from spvt_rl.models.closed_loop import PerceptionController
    from spvt_rl.runtime import resolve_device, synchronize

    device = resolve_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    reference_dir = Path(args.reference_dir)
    if not (reference_dir / "mlp_generator.pth").is_file():
        print(f"skipping: the authors' CARLA models are not in {reference_dir}")
        return
    task, g, c = _carla_pair(reference_dir, args.lirpa_controller)
    boxes = _reach_boxes(task, g, c, args.lirpa_batch)
    dtype = getattr(torch, args.lirpa_dtype)
    torch.set_default_dtype(dtype)  # auto_LiRPA builds some internal tensors in the default dtype
    module = PerceptionController(g, c).to(device=device, dtype=dtype).eval()
    n = args.lirpa_batch
    zb = float(task.latent_bound)
    z_lo = torch.full((n, task.latent_dim), -zb, dtype=dtype, device=device)
    z_hi = -z_lo

    def best(fn, *a, **kw):
        """fn's result and its best time over `--repeat` calls, in ms per box."""
        out, times = None, []
        for _ in range(args.repeat):
            synchronize(device)
            t0 = time.perf_counter()
            out = fn(*a, **kw)
            synchronize(device)
            times.append(time.perf_counter() - t0)
        return out, min(times) / n * 1e3

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average "
          f"{os.getloadavg()[0]:.2f} at start; {device}, batch {n}, {args.lirpa_dtype}, "
          f"z in [-{zb}, {zb}]^"
          f"{task.latent_dim}")  # fmt: skip
    rows = []
    for name, (lo, hi) in boxes.items():
        c_lo, c_hi = task.condition_bounds(lo.to(device, dtype), hi.to(device, dtype))
        x_lo, x_hi = torch.cat([z_lo, c_lo], 1), torch.cat([z_hi, c_hi], 1)
        joint = _joint_input(module, task.latent_dim, x_lo.shape[1], dtype).to(device)
        bounded = BoundedModule(joint, (x_lo,), device=str(device), verbose=0)
        x = (BoundedTensor((x_lo + x_hi) / 2, PerturbationLpNorm(x_L=x_lo, x_U=x_hi)),)
        with torch.no_grad():
            (l_crown, u_crown), t_lirpa = best(bounded.compute_bounds, x=x, method="CROWN")
            (l_ibp, u_ibp), t_ibp = best(bounded.compute_bounds, x=x, method="IBP")
            ref_lo, ref_hi = torch.maximum(l_crown, l_ibp), torch.minimum(u_crown, u_ibp)
            # the API's default (float64 rows, the smooth tanh relaxation of auto_LiRPA's
            # newest release), the classic tanh relaxation, and verify's settings (conf/bounds:
            # float32 rows, classic tanh)
            for label, opts in (("default", {}), ("classic tanh", {"smooth_s_shaped": False}),
                    ("verify's", {"row_precision": "float32", "smooth_s_shaped": False}),
                    ):  # fmt: skip
                (ours_lo, ours_hi), t_ours = best(
                    compute_bounds, module, (z_lo, c_lo), (z_hi, c_hi), "crown", **opts
                )
                # beyond rounding: our bounds carry a worst-case rounding budget that
                # auto_LiRPA's do not (spvt_rl.bounds.rounding); in float32 it is large on this
                # deep pair, so float64 (what verify uses) is the default here
                tol = 1e-9 * (1 + torch.maximum(ref_lo.abs(), ref_hi.abs()))
                looser = ((ours_lo < ref_lo - tol) | (ours_hi > ref_hi + tol)).float().mean()
                tighter = ((ours_lo > ref_lo + tol) | (ours_hi < ref_hi - tol)).float().mean()
                excess = float(torch.maximum(ref_lo - ours_lo, ours_hi - ref_hi).max())
                width = (hi - lo).median(dim=0).values
                width = f"{100 * float(width[0]):.2f} / {1e3 * float(width[1]):.2f}"
                rows.append((name, width, label, t_ours, t_lirpa,
                             t_ibp, float(looser), float(tighter), excess))  # fmt: skip
    print(f"load average {os.getloadavg()[0]:.2f} at end\n")
    print(
        "| boxes | median width d [cm] / psi [mrad] | ours | ours ms/box | auto_LiRPA CROWN ms/box | "
        "+ IBP ms/box | speed-up (vs CROWN + IBP) | ours looser | ours tighter | max excess |"
    )
    print("| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, width, label, t_ours, t_lirpa, t_ibp, looser, tighter, excess in rows:
        print(f"| {name} | {width} | {label} | {t_ours:.2f} | {t_lirpa:.2f} | {t_ibp:.2f} "
              f"| {t_lirpa / t_ours:.1f}x ({(t_lirpa + t_ibp) / t_ours:.1f}x) | {looser:.1%} "
              f"| {tighter:.1%} | {excess:.2e} |")  # fmt: skip


def _batch(args: argparse.Namespace, case: str) -> int:
    batches = {"carla": args.carla_batch, "drone": args.drone_batch, "drone-task": args.drone_batch}
    return batches.get(case, args.additive_batch)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--reference-dir", default=str(REPO_ROOT.parent / "shared/reference/spvt_carla"),
                        help="folder with the authors' CARLA models (default: ../shared/...)")  # fmt: skip
    parser.add_argument("--cases", nargs="+", default=["carla", "drone"], choices=list(CASES))
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    parser.add_argument("--carla-batch", type=int, default=2000)
    parser.add_argument("--drone-batch", type=int, default=32)
    parser.add_argument("--additive-batch", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=2, help="runs per entry (best is shown)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--options", default="{}", help="JSON keyword options for compute_bounds")
    parser.add_argument("--drone-options", default="{}",
                        help="JSON options added for the drone case (after the built-in "
                             "per-method ones, see DRONE_METHOD_OPTIONS)")  # fmt: skip
    parser.add_argument("--drone-generator", default="", help="drone-task: generator.pt")
    parser.add_argument("--drone-controller", default="", help="drone-task: controller .pt")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds per entry")
    parser.add_argument("--worker", nargs=2, metavar=("CASE", "METHOD"), help=argparse.SUPPRESS)
    parser.add_argument("--vs-auto-lirpa", action="store_true",
                        help="compare with auto_LiRPA on point and reach-sized CARLA boxes")  # fmt: skip
    parser.add_argument("--lirpa-batch", type=int, default=500)
    parser.add_argument("--lirpa-dtype", default="float64", choices=["float32", "float64"])
    parser.add_argument("--lirpa-controller", default="",
                        help="--vs-auto-lirpa: a carla_ref controller checkpoint (default: the "
                             "released anchor), e.g. results/carla_ref/spvt.pt")  # fmt: skip
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N | auto")
    args = parser.parse_args()
    if args.vs_auto_lirpa:
        _lirpa_compare(args)
        return
    if args.worker:
        args.case, args.method = args.worker
        args.batch = _batch(args, args.case)
        worker(args)
        return

    import torch

    print(f"torch {torch.__version__}, {args.threads or torch.get_num_threads()} threads, "
          f"device {args.device}, load average {os.getloadavg()[0]:.2f} at start")  # fmt: skip
    rows = []
    for case in args.cases:
        if case == "carla" and not (Path(args.reference_dir) / "mlp_generator.pth").is_file():
            print(f"skipping carla: reference models not found in {args.reference_dir}")
            continue
        batch = _batch(args, case)
        for method in args.methods:
            options = json.loads(args.options)
            if case == "drone":
                options.update(DRONE_METHOD_OPTIONS.get(method, {}))
                options.update(json.loads(args.drone_options))
            elif case == "drone-task":
                options.update(DRONE_TASK_OPTIONS.get(method, {}))
                options.update(json.loads(args.drone_options))
            cmd = [sys.executable, __file__, "--worker", case, method,
                   "--reference-dir", args.reference_dir, "--carla-batch", str(args.carla_batch),
                   "--drone-batch", str(args.drone_batch), "--repeat", str(args.repeat),
                   "--additive-batch", str(args.additive_batch),
                   "--threads", str(args.threads), "--options", json.dumps(options),
                   "--device", args.device, "--drone-generator", args.drone_generator,
                   "--drone-controller", args.drone_controller]  # fmt: skip
            print(f"  running {case} / {method} (batch {batch}, options {options}) ...", flush=True)
            try:
                done = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
            except subprocess.TimeoutExpired:
                rows.append((case, method, batch, options, None, f"timeout > {args.timeout:.0f} s"))
                continue
            if done.returncode != 0:
                err = done.stderr.strip().splitlines()[-1]
                rows.append((case, method, batch, options, None, err))
                continue
            res = json.loads(done.stdout.strip().splitlines()[-1])
            rows.append((case, method, batch, options, res, ""))
    print(f"\nload average {os.getloadavg()[0]:.2f} at end\n")
    print(
        "| case | method | options | batch | ms/sample | CPU ms/sample | total s | peak MB "
        "| mean width | median max width | median ms/sample |"
    )
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for case, method, batch, options, res, note in rows:
        opts = json.dumps(options) if options else ""
        if res is None:
            print(f"| {case} | {method} | {opts} | {batch} | - | - | - | - | {note} | - | - |")
        else:
            print(
                f"| {case} | {method} | {opts} | {batch} | {res['ms_per_sample']:.3f} "
                f"| {res['cpu_ms_per_sample']:.3f} | {res['seconds']:.2f} | {res['peak_mb']:.0f} "
                f"| {res['mean_width']:.4f} | {res['median_max_width']:.4f} "
                f"| {res['median_ms_per_sample']:.3f} |"
            )


if __name__ == "__main__":
    main()
