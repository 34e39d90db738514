"""Benchmark: `python -m spvt_rl.verify` on the authors' CARLA models, one run per bound method.

Prints the wall and CPU time of each run (the issue's target: N=2000, K=50, CROWN within 3 minutes
on a 2-core CPU; on a shared machine the CPU time of a `verify.threads=1` run is the steadier
figure) and the verified fraction, Hoeffding lower bound and falsified fraction at
K = 5, 10, 15, 20, 50. Each run also leaves its four result files in --out/<method>/.

    python tools/bench_verify.py --reference-dir ../shared/reference/spvt_carla
    python tools/bench_verify.py --methods crown --n 2000 --k 50
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from spvt_rl.config import compose_with
from spvt_rl.verify import stats
from spvt_rl.verify.command import run

KS = (5, 10, 15, 20, 50)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reference-dir", default="../shared/reference/spvt_carla")
    parser.add_argument("--methods", nargs="+", default=["ibp", "crown_ibp", "crown"])
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--k", type=int, default=50)
    parser.add_argument("--delta", type=float, default=0.05)
    parser.add_argument("--no-falsify", action="store_true")
    parser.add_argument("--out", default=None, help="folder for the result files (default: temp)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N | auto (config key)")
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides of other keys")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    out_root = Path(args.out or tempfile.mkdtemp(prefix="bench_verify_"))
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}; "
        f"results in {out_root}"
    )
    rows = []
    for method in args.methods:
        values = {
            "task.reference_dir": str(args.reference_dir),
            "verify.n": args.n,
            "verify.k_max": args.k,
            "verify.delta": args.delta,
            "verify.falsify.enabled": not args.no_falsify,
            "device": args.device,
        }
        cfg = compose_with({"task": "carla_ref", "bounds": method}, values, args.overrides)
        t0, c0 = time.perf_counter(), time.process_time()
        results = run(cfg, out_root / method)
        seconds = time.perf_counter() - t0
        cpu = time.process_time() - c0
        res = results["anchor"]
        frac = stats.verified_fraction(res.verified_steps, args.k)
        hoeff = stats.hoeffding_lb(frac, args.n, args.delta)
        fu = res.first_unsafe
        rows.append((method, seconds, cpu, res.seconds, frac, hoeff, fu))
    print()
    print(f"carla_ref anchor, N={args.n}, K={args.k}, delta={args.delta}")
    for method, seconds, cpu, parts, frac, hoeff, fu in rows:
        detail = ", ".join(f"{k} {v:.1f}s" for k, v in parts.items())
        print(f"\n{method}: total {seconds:.1f} s wall, {cpu:.1f} s CPU ({detail})")
        print("   K  verified  hoeffding_lb  falsified")
        for k in KS:
            if k > args.k:
                continue
            fal = "n/a" if fu is None else f"{np.mean((fu >= 0) & (fu <= k)):.4f}"
            print(f"  {k:2d}  {frac[k]:.4f}    {hoeff[k]:.4f}        {fal}")


if __name__ == "__main__":
    main()
