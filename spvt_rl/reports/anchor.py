"""The anchor artifact's closed-loop summary: rollout.json, rollout.md, rollout_episodes.csv."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from spvt_rl.reports.tables import write_rows_csv

ROLLOUT_FILE = "rollout.json"
ROLLOUT_MD = "rollout.md"
EPISODES_FILE = "rollout_episodes.csv"


def rollout_summary(rows: Sequence[Mapping[str, Any]], steps: int) -> dict[str, float]:
    """Reward statistics and the number of episodes that stayed safe throughout."""
    rewards = torch.tensor([r["reward"] for r in rows], dtype=torch.float64)
    safe = [r["stayed_safe"] for r in rows]
    return {
        "episodes": len(rows),
        "steps": steps,
        "mean_reward": float(rewards.mean()),
        "std_reward": float(rewards.std()) if len(rows) > 1 else 0.0,
        "min_reward": float(rewards.min()),
        "mean_length": float(sum(r["length"] for r in rows) / len(rows)),
        "stayed_safe": int(sum(safe)),
        "stayed_safe_fraction": float(sum(safe) / len(rows)),
    }


def write_rollout_files(
    out: Path,
    task_name: str,
    rows: Sequence[Mapping[str, Any]],
    summary: Mapping[str, Any],
    episodes: int,
    steps: int,
) -> None:
    """The summary as JSON, the episodes as CSV and one markdown table for people."""
    (out / ROLLOUT_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    write_rows_csv(out / EPISODES_FILE, rows)
    (out / ROLLOUT_MD).write_text(
        f"# Anchor closed loop: {task_name}\n\n"
        f"{episodes} true-camera episodes of up to {steps} steps, deterministic controller.\n\n"
        "| mean episode reward | std | min | mean length | stayed safe |\n"
        "| --- | --- | --- | --- | --- |\n"
        f"| {summary['mean_reward']:.2f} | {summary['std_reward']:.2f} | "
        f"{summary['min_reward']:.2f} | {summary['mean_length']:.1f} | "
        f"{summary['stayed_safe']}/{episodes} |\n"
    )
