"""The Assumption-1 files of `python -m spvt_rl.invert`: per-image residuals, the table over
latent sizes and the paper's MSE-against-latent-dimension figure."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from matplotlib.figure import Figure  # no pyplot: the caller's backend stays

_TABLE_KEYS = (
    "latent_dim",
    "mse_mean",
    "mse_median",
    "mse_max",
    "linf_q50",
    "linf_q95",
    "linf_max",
)


def write_per_image(path: Path, per_image: dict[str, torch.Tensor]) -> None:
    """One row per inverted held-out image: its dataset index and residual norms."""
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["dataset_index", "mse", "linf", "l2"])
        for row in zip(*(per_image[k].tolist() for k in ("index", "mse", "linf", "l2"))):
            writer.writerow([row[0], *(f"{v:.6g}" for v in row[1:])])


def plot_mse_vs_latent_dim(path: Path, rows: list[dict[str, Any]], task_name: str) -> Path:
    """The paper's Assumption-1 figure: held-out inversion MSE against latent dimension."""
    rows = sorted(rows, key=lambda r: r["latent_dim"])
    dims = [r["latent_dim"] for r in rows]
    fig = Figure(figsize=(4.5, 3.2))
    ax = fig.subplots()
    ax.plot(dims, [r["mse_mean"] for r in rows], "o-", label="mean MSE")
    ax.plot(dims, [r["mse_max"] for r in rows], "s--", alpha=0.6, label="max MSE")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xticks(dims)
    ax.set_xticklabels([str(d) for d in dims])
    ax.set_xlabel("latent dimension")
    ax.set_ylabel("held-out inversion MSE")
    ax.set_title(f"Assumption 1 check: {task_name}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def write_latent_table(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """`mse_vs_latent_dim.csv`: one row per latent size, sorted."""
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(_TABLE_KEYS)
        for r in sorted(rows, key=lambda r: r["latent_dim"]):
            writer.writerow([r["latent_dim"], *(f"{r[k]:.6g}" for k in _TABLE_KEYS[1:])])
