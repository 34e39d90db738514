"""Benchmark: closed-loop reachability (`spvt_rl.verify.reach`) of this tree against a git ref.

Times `verify_controller` (the SPV reach of `python -m spvt_rl.verify`) on the same initial
states, once with this working tree and once with a checkout of `--ref` (default HEAD~1, made
with `git worktree` in a temporary folder and removed afterwards), each in its own subprocess,
one after the other, so both figures come from the same machine state. Prints milliseconds per
propagated state-step, the ratio, and whether the verified-step counts agree (an exact speed-up
gives the same counts; sound but tighter or looser bounds may move a few).

    python tools/bench_reach.py --generator results/lane/generator.pt \\
        --controller results/lane/spvt.pt --task lane --n 250 --k 15 --threads 2
    python tools/bench_reach.py ... --workers 2 --n 500   # this tree's reach processes too

Run it on an otherwise idle machine: two torch jobs on 2 cores slow each other 3x to 5x.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]

# runs inside the measured tree (its spvt_rl first on sys.path); prints one JSON line
_CHILD = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
import torch
from spvt_rl.config import compose_with
from spvt_rl.models.checkpoint import load_module
from spvt_rl.tasks import make_task
from spvt_rl.verify import spv
args = json.loads(sys.argv[2])
torch.set_num_threads(args["threads"])
task = make_task(compose_with({"task": args["task"]}, {}).task)
device = torch.device(args["device"])
g = load_module(args["generator"]).to(device, torch.float64).eval()
c = load_module(args["controller"]).to(device, torch.float64).eval()
states = task.sample_initial_states(args["n"], torch.Generator().manual_seed(args["seed"]))
states = states.to(device, torch.float64)
kw = dict(chunk_size=args["chunk_size"], progress=False, bound_options=args["bound_options"])
t0 = time.perf_counter()
if args["workers"] > 1:
    with spv.reach_pool(args["workers"]) as pool:
        steps = spv.verify_controller(g, c, task, states, args["k"], "crown", pool=pool, **kw)
else:
    steps = spv.verify_controller(g, c, task, states, args["k"], "crown", **kw)
if device.type == "cuda":
    torch.cuda.synchronize(device)
seconds = time.perf_counter() - t0
# boxes bounded: a state is propagated at step k while it was verified for k steps
bounded = int(sum(min(int(s) + 1, args["k"]) for s in steps if s >= 0))
import spvt_rl
print(json.dumps({"seconds": seconds, "bounded": bounded, "steps": [int(s) for s in steps],
                  "package": spvt_rl.__file__}))
"""


def measure(tree: Path, args: dict) -> dict:
    """One child run of the reach in `tree`; its JSON result."""
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(tree), json.dumps(args)],
        check=True, capture_output=True, text=True, cwd=REPO_ROOT,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def checkout(ref: str, where: Path) -> None:
    subprocess.run(
        ["git", "worktree", "add", "--detach", str(where), ref],
        check=True, capture_output=True, cwd=REPO_ROOT,
    )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--generator", required=True)
    parser.add_argument("--controller", required=True)
    parser.add_argument("--task", default="lane")
    parser.add_argument("--n", type=int, default=250)
    parser.add_argument("--k", type=int, default=15)
    parser.add_argument("--chunk-size", type=int, default=250)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--workers", type=int, default=1, help="this tree's reach processes")
    parser.add_argument("--ref", default="HEAD~1", help="git ref to compare against")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--row-precision", default="float32", choices=("float32", "same"))
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (both trees)")
    opts = parser.parse_args()
    args = {
        "task": opts.task,
        "generator": str(Path(opts.generator).resolve()),
        "controller": str(Path(opts.controller).resolve()),
        "n": opts.n,
        "k": opts.k,
        "chunk_size": opts.chunk_size,
        "threads": opts.threads,
        "seed": opts.seed,
        "device": opts.device,
        "bound_options": {"row_precision": opts.row_precision},
    }
    with tempfile.TemporaryDirectory(prefix="bench_reach_") as tmp:
        ref_tree = Path(tmp) / "ref"
        checkout(opts.ref, ref_tree)
        try:
            ref = measure(ref_tree, {**args, "workers": 1})
            if not ref["package"].startswith(str(ref_tree)):
                raise SystemExit(f"the ref run imported {ref['package']}, not the checkout")
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(ref_tree)],
                check=False, capture_output=True, cwd=REPO_ROOT,
            )  # fmt: skip
        new = measure(REPO_ROOT, {**args, "workers": 1})
        rows = [(f"{opts.ref}", ref), ("this tree", new)]
        if opts.workers > 1:
            rows.append(
                (
                    f"this tree, {opts.workers} processes",
                    measure(REPO_ROOT, {**args, "workers": opts.workers}),
                )
            )
    print(
        f"{opts.task}: {Path(opts.controller).name} on {Path(opts.generator).name}, N={opts.n}, "
        f"K={opts.k}, {opts.threads} torch threads, row precision {opts.row_precision}, "
        f"device {opts.device}"
    )
    print("| run | wall s | ms per state-step | speed-up | verified steps equal to ref |")
    print("| --- | ---: | ---: | ---: | --- |")
    for name, res in rows:
        per_step = 1e3 * res["seconds"] / max(res["bounded"], 1)
        equal = sum(a == b for a, b in zip(res["steps"], ref["steps"], strict=True))
        print(
            f"| {name} | {res['seconds']:.1f} | {per_step:.2f} | "
            f"{ref['seconds'] / res['seconds']:.2f}x | {equal}/{opts.n} |"
        )


if __name__ == "__main__":
    main()
