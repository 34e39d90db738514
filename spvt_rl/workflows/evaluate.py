"""The body of `python -m spvt_rl.evaluate`: roll out the named controllers and write the
evaluation files (`spvt_rl.reports.evaluation`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from spvt_rl.artifacts.models import load_controllers, load_models, parse_controller_specs
from spvt_rl.reports.evaluation import write_evaluation
from spvt_rl.runtime import resolve_device
from spvt_rl.tasks import make_task
from spvt_rl.tasks.rollout import evaluate_controllers

log = logging.getLogger(__name__)


def controller_specs(cfg: DictConfig) -> Sequence[str]:
    """`controllers=[...]` on the command line, else `evaluate.controllers` (default anchor)."""
    specs = cfg.get("controllers")
    if specs is None:
        specs = cfg.evaluate.get("controllers")
    return list(specs or [])


def run_evaluation(cfg: DictConfig, out_dir: Path) -> dict[str, dict[str, float]]:
    """Evaluate `controller_specs(cfg)` as `cfg.evaluate` asks; returns the summary table."""
    task = make_task(cfg.task)
    ev = cfg.evaluate
    specs = controller_specs(cfg)
    need_anchor = any(path is None for _, path in parse_controller_specs(specs))
    need_generator = ev.obs == "generator"
    generator, anchor = (None, None)
    if need_anchor or need_generator:
        generator, anchor = load_models(cfg, task, need_anchor=need_anchor)
    controllers = load_controllers(cfg, task, specs, anchor)
    t0 = time.perf_counter()
    results = evaluate_controllers(
        task,
        controllers,
        episodes=int(ev.episodes),
        steps=int(ev.steps),
        seed=int(cfg.seed) + int(ev.seed_offset),
        obs=str(ev.obs),
        generator=generator if need_generator else None,
        device=resolve_device(cfg.device),
        progress=bool(ev.progress),
    )
    meta: dict[str, Any] = {
        "task": task.name,
        "episodes": int(ev.episodes),
        "steps": int(ev.steps),
        "seed": int(cfg.seed) + int(ev.seed_offset),
        "obs": str(ev.obs),
        "seconds": time.perf_counter() - t0,
    }
    summary = write_evaluation(out_dir, task, results, meta, int(ev.examples))
    for name, row in summary.items():
        log.info(
            f"evaluate {name}: mean return {row['mean_return']:.2f} "
            f"(std {row['std_return']:.2f}), violations {row['violations']}/{row['episodes']}"
        )
    log.info(f"evaluation written to {out_dir}")
    return summary
