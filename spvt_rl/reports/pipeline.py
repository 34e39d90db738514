"""The pipeline's `report.md`: links and tables from the files every stage wrote into its
sub-folder of the run directory (dataset preview, real vs generated images, the Assumption-1
table, anchor vs SPVT returns, SPV curves and the run time of every stage)."""

from __future__ import annotations

import json
import os
import platform
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from spvt_rl import atomic
from spvt_rl.reports.tables import markdown_table
from spvt_rl.tasks.base import Task
from spvt_rl.verify.report import (
    SUMMARY_JSON,
    informativeness_lines,
    read_curve_csv,
    read_spv_summary,
    table_ks,
)

STAGES = ("collect", "fit_generator", "invert", "pretrain", "train", "verify", "evaluate")
REPORT_FILE = "report.md"


@dataclass(frozen=True)
class RunFacts:
    """What the report says about the run's settings (from the validated run config)."""

    preset: str
    seed: int
    device: str
    bound_method: str
    n: int
    k_max: int
    delta: float
    image_eps: Any
    home: str

    @classmethod
    def from_config(cls, cfg: Any) -> RunFacts:
        return cls(
            preset=str(cfg.get("preset_name", "custom")), seed=int(cfg.seed),
            device=str(cfg.device), bound_method=str(cfg.bounds.method), n=int(cfg.verify.n),
            k_max=int(cfg.verify.k_max), delta=float(cfg.verify.delta),
            image_eps=cfg.verify.image_eps, home=str(cfg.home),
        )  # fmt: skip


def _read_json(path: Path) -> dict[str, Any] | None:
    """A stage's JSON file, or None when the stage did not write it."""
    return json.loads(path.read_text()) if path.is_file() else None


def _section(lines: list[str], title: str, path: Path, missing: str) -> dict[str, Any] | None:
    """Append the heading `title`; return the stage's JSON at `path`, or append `missing` (in
    italics) and return None where the stage wrote none."""
    lines += [f"## {title}", ""]
    data = _read_json(path)
    if data is None:
        lines += [f"_{missing}_", ""]
    return data


def _image(lines: list[str], out_dir: Path, rel: str, alt: str) -> None:
    if (out_dir / rel).is_file():
        lines += [f"![{alt}]({rel})", ""]
    else:
        lines += [f"_({alt}: not produced in this run)_", ""]


def _spv_rows(path: Path) -> list[dict[str, Any]]:
    return read_curve_csv(path) if path.is_file() else []


def _spv_verdict_lines(verify_dir: Path) -> list[str]:
    """The verify stage's dynamics-only line, vacuity verdicts and action widths."""
    verdicts = read_spv_summary(verify_dir / SUMMARY_JSON)
    return [] if verdicts is None else informativeness_lines(verdicts, level=3)


def _fmt(value: Any, digits: int = 3) -> str:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    return "n/a" if v != v else f"{v:.{digits}f}"


def write_report(
    out_dir: Path,
    run: RunFacts,
    task: Task,
    seconds: dict[str, float],
    total: float,
    spv_source: str,
    obs: str,
) -> Path:
    """`report.md` in the run directory from the files the stages wrote."""
    now = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    machine = (
        f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, device {run.device}"
    )
    lines = [
        f"# spvt-rl pipeline report: {task.name}",
        "",
        f"- preset: `{run.preset}`, seed {run.seed}, {now}",
        f"- machine: {machine}",
        f"- total wall time: {total / 60:.1f} min ({total:.0f} s)",
        f"- verifier: `{run.bound_method}`, N = {run.n}, K up to {run.k_max}, "
        f"delta = {run.delta}; SPV states: {spv_source}",
        "",
    ]

    meta = _section(
        lines, "Dataset", out_dir / "collect" / "dataset.json",
        "The task ships its own generator; no dataset was collected.",
    )  # fmt: skip
    if meta is not None:
        lines += [
            f"{meta.get('n', '?')} images {tuple(meta.get('image_shape', ()))} from the "
            f"`{meta.get('source', '?')}` source (rows: states, columns: environment variation "
            "omega).",
            "",
        ]
        _image(lines, out_dir, "collect/preview.png", "dataset preview")

    metrics = _section(
        lines, "Generator: real vs generated", out_dir / "fit_generator" / "metrics.json",
        "The task ships its own generator (not retrained).",
    )  # fmt: skip
    if metrics is not None:
        keys = ("recon_mse", "best_of_k_mse", "mean_image_mse")
        lines += markdown_table(
            ("held-out reconstruction MSE", "best-of-k MSE", "mean-image baseline MSE"),
            [[_fmt(metrics.get(k), 5) for k in keys]],
        )
        lines.append("")
        _image(lines, out_dir, "fit_generator/generated_vs_real.png", "real vs generated")

    a1 = _section(
        lines, "Assumption 1 (latent inversion of held-out real images)",
        out_dir / "invert" / "assumption1.json", "Not run (no held-out real images for this task).",
    )  # fmt: skip
    if a1 is not None:
        mse = [_fmt(a1.get(k), 5) for k in ("mse_mean", "mse_median", "mse_max")]
        linf = [_fmt(a1.get(k)) for k in ("linf_q50", "linf_q95", "epsilon_linf")]
        lines += markdown_table(
            ("latent dim", "MSE mean", "MSE median", "MSE max", "L-inf q50", "L-inf q95",
             "epsilon (L-inf max)"),
            [[a1.get("latent_dim"), *mse, *linf]],
        )  # fmt: skip
        lines += [
            "",
            f"Verification used `verify.image_eps = {run.image_eps}` (`auto` reads the "
            "epsilon above).",
            "",
        ]

    lines += ["## Anchor and SPVT controllers", ""]
    rollout = _read_json(out_dir / "pretrain" / "rollout.json")
    if rollout is not None:
        lines += [
            f"Anchor closed loop on the true camera: mean episode reward "
            f"{_fmt(rollout.get('mean_reward'), 2)} over {rollout.get('episodes')} episodes, "
            f"stayed safe in {rollout.get('stayed_safe')}/{rollout.get('episodes')}.",
            "",
        ]
    results = _read_json(out_dir / "train" / "results.json")
    if results is not None:
        lines += [
            f"SPVT training (`trainer={results.get('trainer')}`) took "
            f"{_fmt(results.get('train_seconds'), 1)} s.",
            "",
        ]
        lines += markdown_table(
            ("controller", "imitation MSE on g"),
            [
                (n, _fmt(r.get("imitation_mse"), 5))
                for n, r in results.get("controllers", {}).items()
            ],
        )
        lines.append("")

    lines += [
        f"## Empirical performance ({'true camera' if obs == 'camera' else 'generator images'})",
        "",
    ]
    ev = _read_json(out_dir / "evaluate" / "eval_summary.json")
    if ev is not None:
        ev_meta = ev.pop("meta", {})
        lines += [
            f"{ev_meta.get('episodes')} episodes of up to {ev_meta.get('steps')} steps from the "
            "same seeded initial states; undiscounted return.",
            "",
        ]
        lines += markdown_table(
            ("controller", "mean return", "std", "min", "safety violations"),
            [
                [name, *(_fmt(row[k], 2) for k in ("mean_return", "std_return", "min_return")),
                 f"{row['violations']}/{row['episodes']}"]
                for name, row in ev.items()
            ],
        )  # fmt: skip
        lines.append("")
        _image(lines, out_dir, "evaluate/eval_returns.png", "returns box plot")
        _image(lines, out_dir, "evaluate/eval_trajectories.png", "example trajectories")

    lines += ["## Semi-probabilistic verification", ""]
    rows = _spv_rows(out_dir / "verify" / "spv_curve.csv")
    if rows:
        shown = table_ks(max(row["k"] for row in rows))
        fractions = (
            "verified_fraction",
            "hoeffding_lb",
            "clopper_pearson_lb",
            "falsified_fraction",
        )
        lines += markdown_table(
            ("controller", "K", "verified fraction", "Hoeffding LB", "Clopper-Pearson LB",
             "falsified fraction (lower bound on the unsafe share)"),
            [[row["controller"], row["k"], *(_fmt(row[f]) for f in fractions)]
             for row in rows if row["k"] in shown],
        )  # fmt: skip
        lines.append("")
        lines += _spv_verdict_lines(out_dir / "verify")
        _image(lines, out_dir, "verify/spv_curve.png", "SPV curves")

    lines += ["## Run time per stage", ""]
    lines += markdown_table(
        ("stage", "seconds"),
        [
            *((n, f"{seconds[n]:.1f}") for n in STAGES if n in seconds),
            ("**total**", f"**{total:.1f}**"),
        ],
    )
    lines.append("")
    lines += [
        "Stages reuse the cache under "
        f"`{run.home}`; a stage that found its artifact there took only the time to load it.",
        "",
    ]
    path = out_dir / REPORT_FILE
    atomic.write_text(path, "\n".join(lines))
    return path
