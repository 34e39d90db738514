"""Describe a cached artifact in a run directory: what `publish_*` does after building it."""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from spvt_rl.tasks import make_task
from spvt_rl.tasks.base import Task

log = logging.getLogger(__name__)


def task_to_publish(cfg: DictConfig, out_dir: Path, stage: str) -> Task | None:
    """Make the run directory and the task of a `publish_*` call; None (with a log line) when
    the task ships its own `stage` ("generator" or "anchor") and there is nothing to train."""
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    task = make_task(cfg.task)
    shipped = task.pretrained_generator() if stage == "generator" else task.pretrained_anchor()
    if shipped is not None:
        log.info(f"{stage}: task {task.name} ships its own {stage}; nothing to train")
        return None
    return task


def copy_into_run(artifact: Path, out_dir: Path, files: Sequence[str], cfg: DictConfig) -> None:
    """Copy the artifact's summary `files` (those it has) into `out_dir`, record the artifact's
    folder in `artifact.txt` and save the run's config, so the run directory is self-contained."""
    for name in files:
        if (artifact / name).is_file():
            shutil.copy2(artifact / name, out_dir / name)
    (out_dir / "artifact.txt").write_text(f"{artifact}\n")
    OmegaConf.save(cfg, out_dir / "config.yaml")


def publish_stage(
    cfg: DictConfig,
    out_dir: Path,
    stage: str,
    build: Callable[..., Path],
    files: Sequence[str],
) -> tuple[Task, Path, float] | None:
    """The body of a `publish_*`: build or reuse the stage (`build(cfg, log_dir=out_dir)`), copy
    its summary `files` into `out_dir`; (task, artifact folder, seconds), or None when the task
    ships its own `stage`."""
    out_dir = Path(out_dir)
    task = task_to_publish(cfg, out_dir, stage)
    if task is None:
        return None
    t0 = time.perf_counter()
    path = build(cfg, log_dir=out_dir)
    copy_into_run(path, out_dir, files, cfg)
    return task, path, time.perf_counter() - t0
