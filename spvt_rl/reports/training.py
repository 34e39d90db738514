"""What a training run reports: results.json fields per controller, the summary.md section
and the console lines."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from spvt_rl import atomic
from spvt_rl.verify import stats
from spvt_rl.verify.report import TABLE_KS, table_ks, vacuity_fields

log = logging.getLogger(__name__)


def spv_fields(curves: Mapping[str, Any], k_max: int, delta: float) -> dict[str, dict[str, Any]]:
    """results.json fields per controller: verified, Hoeffding, dynamics-only and vacuity."""
    out: dict[str, dict[str, Any]] = {}
    for name, r in curves.items():
        steps = np.asarray(r.verified_steps)
        row = {}
        for k in table_ks(k_max):
            frac = float(np.mean(steps >= k))
            row[f"verified_K{k}"] = frac
            row[f"hoeffding_lb_K{k}"] = float(stats.hoeffding_lb(frac, steps.size, delta))
        out[name] = {**row, **vacuity_fields(r, k_max, delta)}
    return out


def append_summary(out_dir: Path, results: Mapping[str, Any]) -> None:
    """The training section of `summary.md` (after the SPV report, when there is one)."""
    lines = ["", "## SPVT training", ""]
    lines.append(f"- trainer: {results['trainer']}, wall time {results['train_seconds']:.1f} s")
    lines.append(f"- SPV states: {results['spv_states']}")
    lines += ["", "| controller | imitation MSE | episode reward (g) | safe episodes (g) |"]
    lines.append("| --- | --- | --- | --- |")
    for name, r in results["controllers"].items():
        mse = r.get("imitation_mse")
        mse_s = "n/a" if mse is None else f"{mse:.3e}"
        lines.append(
            f"| {name} | {mse_s} | {r['mean_episode_reward']:.2f} | {r['safe_episodes']:.3f} |"
        )
    lines.append(f"\nTotal wall time of `spvt_rl.train`: {results['total_seconds']:.1f} s\n")
    summary = out_dir / "summary.md"
    before = summary.read_text() if summary.is_file() else ""  # none with train.spv=false
    atomic.write_text(summary, before + "\n".join(lines))


def print_results(results: Mapping[str, Any]) -> None:
    """One console line per controller: Hoeffding bounds, imitation MSE, reward."""
    for name, r in results["controllers"].items():
        lbs = ", ".join(
            f"K={k}: {r[f'hoeffding_lb_K{k}']:.3f}" for k in TABLE_KS if f"hoeffding_lb_K{k}" in r
        )
        mse = r.get("imitation_mse")
        log.info(
            f" {name}: Hoeffding LB {lbs or 'n/a'}; imitation MSE "
            f"{'n/a' if mse is None or math.isnan(mse) else f'{mse:.3e}'}; "
            f"reward {r['mean_episode_reward']:.2f}"
        )
