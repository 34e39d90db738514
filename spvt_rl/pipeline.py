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
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from spvt_rl import atomic
from spvt_rl.artifacts.anchor import publish_anchor
from spvt_rl.artifacts.assumption1 import publish_assumption1
from spvt_rl.artifacts.dataset import publish_dataset
from spvt_rl.artifacts.generator import publish_generator
from spvt_rl.config import hydra_command, with_values
from spvt_rl.reports.pipeline import RunFacts, write_report
from spvt_rl.tasks import make_task
from spvt_rl.tasks.rollout import has_camera
from spvt_rl.verify.states import StateSelection, split_initial_states
from spvt_rl.workflows.evaluate import run_evaluation
from spvt_rl.workflows.train import CONTROLLER_FILE, run_training
from spvt_rl.workflows.verify import run_verify

log = logging.getLogger(__name__)

TIMINGS_FILE = "timings.csv"
SPV_STATES_FILE = "spv_states.pt"


class _Clock:
    """Runs the stages and remembers how long each took."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str, body: Callable[[Path], Any]) -> Any:
        stage_dir = self.out_dir / name
        stage_dir.mkdir(parents=True, exist_ok=True)
        log.info(f"pipeline: stage {name}")
        t0 = time.perf_counter()
        result = body(stage_dir)
        self.seconds[name] = time.perf_counter() - t0
        log.info(f"pipeline: stage {name} took {self.seconds[name]:.1f} s")
        return result


def run(cfg: DictConfig, out_dir: Path) -> dict[str, Any]:
    """Every stage in its own sub-folder of `out_dir`, then `timings.csv` and `report.md`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    task = make_task(cfg.task)
    ships_models = task.pretrained_generator() is not None
    clock = _Clock(out_dir)
    OmegaConf.save(cfg, out_dir / "config.yaml")

    if not ships_models:
        clock("collect", lambda d: publish_dataset(cfg, d))
        clock("fit_generator", lambda d: publish_generator(cfg, d))
        if bool(cfg.pipeline.invert):
            clock("invert", lambda d: publish_assumption1(cfg, d))
        clock("pretrain", lambda d: publish_anchor(cfg, d))

    # SPV states: the training command's held-out stream, saved so `verify` sees the same ones.
    _, spv_states, spv_source = split_initial_states(StateSelection.from_config(cfg), task)
    states_file = out_dir / SPV_STATES_FILE
    torch.save(task.to_user_units(spv_states.cpu()), states_file)

    clock("train", lambda d: run_training(with_values(cfg, {"train.spv": False}), d))
    controller_file = out_dir / "train" / CONTROLLER_FILE
    controllers = ["anchor", f"spvt:{controller_file}"]
    clock(
        "verify",
        lambda d: run_verify(
            with_values(
                cfg,
                {"verify.initial_states": str(states_file), "verify.controllers": controllers},
            ),
            d,
        ),
    )
    obs = "camera" if has_camera(task) else "generator"
    clock(
        "evaluate",
        lambda d: run_evaluation(
            with_values(cfg, {"controllers": controllers, "evaluate.obs": obs}), d
        ),
    )
    total = time.perf_counter() - t_start
    with atomic.atomic_open(out_dir / TIMINGS_FILE, newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["stage", "seconds"])
        for name, seconds in clock.seconds.items():
            writer.writerow([name, f"{seconds:.1f}"])
        writer.writerow(["total", f"{total:.1f}"])
    report = write_report(
        out_dir, RunFacts.from_config(cfg), task, clock.seconds, total, spv_source, obs
    )
    log.info(f"pipeline: {total:.1f} s; report {report}")
    return {"seconds": clock.seconds, "total_seconds": total, "report": str(report)}


main = hydra_command(run)

if __name__ == "__main__":
    main()
