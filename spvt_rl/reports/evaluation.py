"""The files of an empirical evaluation (`python -m spvt_rl.evaluate`), in the run directory:

* `eval_returns.csv` - one column per controller, one row per episode;
* `eval_summary.csv` / `eval_summary.md` / `eval_summary.json` - mean, std, median, min return
  and safety violations;
* `eval_returns.png` - box plot of the returns per controller;
* `eval_trajectories.png` - the safety score (e.g. d) over time for a few episodes.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping
from pathlib import Path

import torch
from matplotlib.figure import Figure

from spvt_rl import atomic
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.rollout import Rollouts

RETURNS_CSV = "eval_returns.csv"
SUMMARY_CSV = "eval_summary.csv"
SUMMARY_MD = "eval_summary.md"
SUMMARY_JSON = "eval_summary.json"
BOXPLOT_PNG = "eval_returns.png"
TRAJECTORIES_PNG = "eval_trajectories.png"


def summarise(results: Mapping[str, Rollouts]) -> dict[str, dict[str, float]]:
    """Per controller: return statistics, violations and mean episode length."""
    out: dict[str, dict[str, float]] = {}
    for name, r in results.items():
        ret = r.returns
        out[name] = {
            "episodes": int(ret.numel()),
            "mean_return": float(ret.mean()),
            "std_return": float(ret.std()) if ret.numel() > 1 else 0.0,
            "median_return": float(ret.median()),
            "min_return": float(ret.min()),
            "max_return": float(ret.max()),
            "violations": int(r.violated.sum()),
            "mean_length": float(r.lengths.double().mean()),
        }
    return out


def write_returns_csv(path: Path, results: Mapping[str, Rollouts]) -> None:
    names = list(results)
    columns = [results[n].returns.tolist() for n in names]
    with atomic.atomic_open(path, newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["episode", *names])
        for i, row in enumerate(zip(*columns)):
            writer.writerow([i, *(f"{v:.4f}" for v in row)])


def write_summary(out_dir: Path, summary: Mapping[str, Mapping[str, float]], meta: dict) -> None:
    keys = list(next(iter(summary.values())))
    with atomic.atomic_open(out_dir / SUMMARY_CSV, newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["controller", *keys])
        for name, row in summary.items():
            writer.writerow([name, *(row[k] for k in keys)])
    atomic.write_text(
        out_dir / SUMMARY_JSON, json.dumps({"meta": meta, **summary}, indent=2) + "\n"
    )
    lines = [
        f"# Empirical performance: {meta['task']}",
        "",
        f"{meta['episodes']} episodes of up to {meta['steps']} steps from the same seeded "
        f"initial states (seed {meta['seed']}), observations from the "
        f"{'true camera' if meta['obs'] == 'camera' else 'generator'}; undiscounted return. "
        f"Took {meta['seconds']:.1f} s.",
        "",
        "| controller | mean return | std | median | min | safety violations | mean length |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, row in summary.items():
        lines.append(
            f"| {name} | {row['mean_return']:.2f} | {row['std_return']:.2f} | "
            f"{row['median_return']:.2f} | {row['min_return']:.2f} | "
            f"{row['violations']}/{row['episodes']} | {row['mean_length']:.1f} |"
        )
    lines += ["", f"![returns]({BOXPLOT_PNG})", "", f"![trajectories]({TRAJECTORIES_PNG})", ""]
    atomic.write_text(out_dir / SUMMARY_MD, "\n".join(lines))


def plot_returns(path: Path, results: Mapping[str, Rollouts], task: Task, steps: int) -> None:
    names = list(results)
    fig = Figure(figsize=(1.6 + 1.4 * len(names), 3.6))
    ax = fig.subplots()
    ax.boxplot([results[n].returns.numpy() for n in names], showmeans=True)
    ax.set_xticks(range(1, len(names) + 1), names)
    ax.set_ylabel("episode return")
    ax.set_title(f"{task.name}: returns over {len(results[names[0]].returns)} episodes")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)


def plot_trajectories(
    path: Path, results: Mapping[str, Rollouts], task: Task, examples: int
) -> None:
    """The first safety score (d for path following) over time, a few episodes each."""
    names = list(results)
    beta = float(torch.as_tensor(task.safety_beta).reshape(-1)[0])
    fig = Figure(figsize=(4.2 * len(names), 3.2))
    axes = fig.subplots(1, len(names), squeeze=False)
    for ax, name in zip(axes[0], names):
        states = results[name].states
        for i in range(min(examples, states.shape[0])):
            traj = states[i]
            keep = ~torch.isnan(traj).any(dim=1)
            score = task.safety_score(traj[keep])[:, 0]
            ax.plot(torch.arange(int(keep.sum())).numpy(), score.numpy(), lw=1.2)
        for sign in (-1, 1):
            ax.axhline(sign * beta, color="red", ls="--", lw=0.8)
        ax.set_title(name)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"safety score ({task.state_names[0]})")
    fig.suptitle(f"{task.name}: example trajectories (dashed: safety threshold)")
    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)


def write_evaluation(
    out_dir: Path, task: Task, results: Mapping[str, Rollouts], meta: dict, examples: int
) -> dict[str, dict[str, float]]:
    """All evaluation files for `results`; returns the summary table."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarise(results)
    write_returns_csv(out_dir / RETURNS_CSV, results)
    write_summary(out_dir, summary, meta)
    plot_returns(out_dir / BOXPLOT_PNG, results, task, meta["steps"])
    plot_trajectories(out_dir / TRAJECTORIES_PNG, results, task, examples)
    return summary
