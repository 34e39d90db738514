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

    lines += ["## Dataset", ""]
    meta = _read_json(out_dir / "collect" / "dataset.json")
    if meta is None:
        lines += ["_The task ships its own generator; no dataset was collected._", ""]
    else:
        lines += [
            f"{meta.get('n', '?')} images {tuple(meta.get('image_shape', ()))} from the "
            f"`{meta.get('source', '?')}` source (rows: states, columns: environment variation "
            "omega).",
            "",
        ]
        _image(lines, out_dir, "collect/preview.png", "dataset preview")

    lines += ["## Generator: real vs generated", ""]
    metrics = _read_json(out_dir / "fit_generator" / "metrics.json")
    if metrics is None:
        lines += ["_The task ships its own generator (not retrained)._", ""]
    else:
        lines += [
            "| held-out reconstruction MSE | best-of-k MSE | mean-image baseline MSE |",
            "| --- | --- | --- |",
            f"| {_fmt(metrics.get('recon_mse'), 5)} | {_fmt(metrics.get('best_of_k_mse'), 5)} "
            f"| {_fmt(metrics.get('mean_image_mse'), 5)} |",
            "",
        ]
        _image(lines, out_dir, "fit_generator/generated_vs_real.png", "real vs generated")

    lines += ["## Assumption 1 (latent inversion of held-out real images)", ""]
    a1 = _read_json(out_dir / "invert" / "assumption1.json")
    if a1 is None:
        lines += ["_Not run (no held-out real images for this task)._", ""]
    else:
        lines += [
            "| latent dim | MSE mean | MSE median | MSE max | L-inf q50 | L-inf q95 | "
            "epsilon (L-inf max) |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            f"| {a1.get('latent_dim')} | {_fmt(a1.get('mse_mean'), 5)} | "
            f"{_fmt(a1.get('mse_median'), 5)} | {_fmt(a1.get('mse_max'), 5)} | "
            f"{_fmt(a1.get('linf_q50'))} | {_fmt(a1.get('linf_q95'))} | "
            f"{_fmt(a1.get('epsilon_linf'))} |",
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
            "| controller | imitation MSE on g |",
            "| --- | --- |",
        ]
        for name, row in results.get("controllers", {}).items():
            lines.append(f"| {name} | {_fmt(row.get('imitation_mse'), 5)} |")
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
            "| controller | mean return | std | min | safety violations |",
            "| --- | --- | --- | --- | --- |",
        ]
        for name, row in ev.items():
            lines.append(
                f"| {name} | {_fmt(row['mean_return'], 2)} | {_fmt(row['std_return'], 2)} | "
                f"{_fmt(row['min_return'], 2)} | {row['violations']}/{row['episodes']} |"
            )
        lines.append("")
        _image(lines, out_dir, "evaluate/eval_returns.png", "returns box plot")
        _image(lines, out_dir, "evaluate/eval_trajectories.png", "example trajectories")

    lines += ["## Semi-probabilistic verification", ""]
    rows = _spv_rows(out_dir / "verify" / "spv_curve.csv")
    if rows:
        lines += [
            "| controller | K | verified fraction | Hoeffding LB | Clopper-Pearson LB | "
            "falsified fraction (lower bound on the unsafe share) |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        shown = table_ks(max(row["k"] for row in rows))
        for row in rows:
            if row["k"] in shown:
                lines.append(
                    f"| {row['controller']} | {row['k']} | {_fmt(row['verified_fraction'])} | "
                    f"{_fmt(row['hoeffding_lb'])} | {_fmt(row['clopper_pearson_lb'])} | "
                    f"{_fmt(row['falsified_fraction'])} |"
                )
        lines.append("")
        lines += _spv_verdict_lines(out_dir / "verify")
        _image(lines, out_dir, "verify/spv_curve.png", "SPV curves")

    lines += ["## Run time per stage", "", "| stage | seconds |", "| --- | --- |"]
    for name in STAGES:
        if name in seconds:
            lines.append(f"| {name} | {seconds[name]:.1f} |")
    lines += [f"| **total** | **{total:.1f}** |", ""]
    lines += [
        "Stages reuse the cache under "
        f"`{run.home}`; a stage that found its artifact there took only the time to load it.",
        "",
    ]
    path = out_dir / REPORT_FILE
    atomic.write_text(path, "\n".join(lines))
    return path
