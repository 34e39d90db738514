"""`python -m spvt_rl.pipeline task=X preset=quick`: every stage, one report.

collect -> fit_generator -> invert -> pretrain -> train -> verify -> evaluate, each in its own
sub-folder of the run directory and each reusing the stage cache, then `report.md` linking the
PNGs the stages wrote: dataset preview, real vs generated images, the Assumption-1 table and
epsilon, anchor vs SPVT returns, SPV curves (Hoeffding, Clopper-Pearson, falsified fraction) and
the run time of every stage. Tasks that ship their models (carla_ref) skip the first four stages
and are evaluated on generator images (they have no true camera).
"""

from __future__ import annotations

import csv
import json
import os
import platform
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from spvt_rl import atomic, collect, evaluate, fit_generator, invert, pretrain, train
from spvt_rl.config import hydra_command
from spvt_rl.evaluate import has_camera
from spvt_rl.tasks import make_task
from spvt_rl.tasks.base import Task
from spvt_rl.verify import command as verify_command
from spvt_rl.verify.report import (
    SUMMARY_JSON,
    informativeness_lines,
    read_curve_csv,
    read_spv_summary,
)

STAGES = ("collect", "fit_generator", "invert", "pretrain", "train", "verify", "evaluate")
REPORT_FILE = "report.md"
TIMINGS_FILE = "timings.csv"
SPV_STATES_FILE = "spv_states.pt"
REPORT_KS = (5, 10, 15, 20, 50)


def _with(cfg: DictConfig, **updates: Any) -> DictConfig:
    """A copy of `cfg` with dotted keys replaced (the pipeline's per-stage settings)."""
    out = cfg.copy()
    for key, value in updates.items():
        OmegaConf.update(out, key.replace("__", "."), value, merge=False)
    return out


def _read_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


class _Clock:
    """Runs the stages and remembers how long each took."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str, body: Callable[[Path], Any]) -> Any:
        stage_dir = self.out_dir / name
        stage_dir.mkdir(parents=True, exist_ok=True)
        print(f"[spvt-rl] pipeline: stage {name}")
        t0 = time.perf_counter()
        result = body(stage_dir)
        self.seconds[name] = time.perf_counter() - t0
        print(f"[spvt-rl] pipeline: stage {name} took {self.seconds[name]:.1f} s")
        return result


def run(cfg: DictConfig, out_dir: Path) -> dict[str, Any]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    task = make_task(cfg.task)
    ships_models = task.pretrained_generator() is not None
    clock = _Clock(out_dir)
    OmegaConf.save(cfg, out_dir / "config.yaml")

    if not ships_models:
        clock("collect", lambda d: collect.run(cfg, d))
        clock("fit_generator", lambda d: fit_generator.run(cfg, d))
        if bool(cfg.pipeline.invert):
            clock("invert", lambda d: invert.run(cfg, d))
        clock("pretrain", lambda d: pretrain.run(cfg, d))

    # SPV states: the training command's held-out stream, saved so `verify` sees the same ones.
    _, spv_states, spv_source = train.split_initial_states(cfg, task)
    states_file = out_dir / SPV_STATES_FILE
    torch.save(task.to_user_units(spv_states.cpu()), states_file)

    clock("train", lambda d: train.run(_with(cfg, train__spv=False), d))
    controller_file = out_dir / "train" / train.CONTROLLER_FILE
    controllers = ["anchor", f"spvt:{controller_file}"]
    clock(
        "verify",
        lambda d: verify_command.run(
            _with(
                cfg,
                verify__initial_states=str(states_file),
                verify__controllers=controllers,
            ),
            d,
        ),
    )
    obs = "camera" if has_camera(task) else "generator"
    clock(
        "evaluate",
        lambda d: evaluate.run(_with(cfg, controllers=controllers, evaluate__obs=obs), d),
    )
    total = time.perf_counter() - t_start
    with atomic.atomic_open(out_dir / TIMINGS_FILE, newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["stage", "seconds"])
        for name, seconds in clock.seconds.items():
            writer.writerow([name, f"{seconds:.1f}"])
        writer.writerow(["total", f"{total:.1f}"])
    report = write_report(out_dir, cfg, task, clock.seconds, total, spv_source, obs)
    print(f"[spvt-rl] pipeline: {total:.1f} s; report {report}")
    return {"seconds": clock.seconds, "total_seconds": total, "report": str(report)}


# ---- the report ----------------------------------------------------------------------------------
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
    cfg: DictConfig,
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
        f"{torch.get_num_threads()} threads, device {cfg.device}"
    )
    lines = [
        f"# spvt-rl pipeline report: {task.name}",
        "",
        f"- preset: `{cfg.get('preset_name', 'custom')}`, seed {cfg.seed}, {now}",
        f"- machine: {machine}",
        f"- total wall time: {total / 60:.1f} min ({total:.0f} s)",
        f"- verifier: `{cfg.bounds.method}`, N = {cfg.verify.n}, K up to {cfg.verify.k_max}, "
        f"delta = {cfg.verify.delta}; SPV states: {spv_source}",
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
            f"Verification used `verify.image_eps = {cfg.verify.image_eps}` (`auto` reads the "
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
        for row in rows:
            if row["k"] in REPORT_KS:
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
        f"`{cfg.home}`; a stage that found its artifact there took only the time to load it.",
        "",
    ]
    path = out_dir / REPORT_FILE
    atomic.write_text(path, "\n".join(lines))
    return path


main = hydra_command(run)

if __name__ == "__main__":
    main()
