"""The body of `python -m spvt_rl.train task=X`: SPVT training, then SPV of the anchor and the
trained controller.

1. Build or reuse the cached stages the task needs (dataset, generator, anchor); tasks that ship
   their models (carla_ref) use them.
2. Split the initial states: SPV states come from their own seeded stream (`train.spv_seed`), or,
   for tasks whose initial distribution is a finite pool (carla_ref's 20,000 states), from a
   held-out part of the pool that training never sees. Training draws from the rest.
3. Train (`trainer=supervised`: imitation + safety on adaptive batches; `trainer=ppo`: PPO +
   safety) with per-epoch checkpoints under the stage cache (`train.resume=true` continues them).
4. Write `controller.pt`, `training.json`, then `spvt_rl.verify.spv.run_spv` on {anchor, spvt}
   with the configured verifier (`bounds` group, `verify.*`): spv_steps.csv, spv_curve.csv,
   spv_curve.png, summary.md; and `results.json` (lower bounds, imitation error, reward).

Every run also writes its SPV states (`spv_states.pt`, task units). A run stopped early
(`train.stop_after`) writes `controller_at_stop.pt` instead of `controller.pt`, so that
`python -m spvt_rl.verify verify.initial_states=<run>/spv_states.pt` can check the controller of
the stopped run on the same held-out states.
"""

from __future__ import annotations

import json
import logging
import shlex
import time
from pathlib import Path
from typing import Any

import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from spvt_rl import atomic
from spvt_rl.artifacts.models import (
    load_initial_controller,
    load_models,
    resolve_image_eps,
    save_controller,
)
from spvt_rl.artifacts.trainer import build_trainer
from spvt_rl.artifacts.training import checkpoint_path, resolve_resume
from spvt_rl.config import override_arg
from spvt_rl.loggers import close_logger, make_logger
from spvt_rl.reports.training import append_summary, print_results, spv_fields
from spvt_rl.runtime import resolve_device, seed_everything
from spvt_rl.tasks import make_task
from spvt_rl.tasks.base import Task
from spvt_rl.trainers.checks import generator_reward, imitation_error
from spvt_rl.verify.spv import run_spv
from spvt_rl.verify.states import StateSelection, split_initial_states
from spvt_rl.workflows.verify import spv_options

log = logging.getLogger(__name__)

CONTROLLER_FILE = "controller.pt"
STOPPED_CONTROLLER_FILE = "controller_at_stop.pt"
SPV_STATES_FILE = "spv_states.pt"
RESULTS_FILE = "results.json"
TRAINING_FILE = "training.json"

#: command-line override prefixes that verify needs to rebuild the same task and models
_VERIFY_KEYS = ("task", "home", "generator", "controller", "bounds", "device", "seed", "verify.")


def verify_overrides(cfg: DictConfig, task: Task) -> list[str]:
    """The overrides of this run that `spvt_rl.verify` needs too (task, models, bounds), as
    Hydra parses them (`shlex.join` for a shell); `task=<name>` alone outside a Hydra run."""
    given = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    keys = [o.split("=", 1)[0].lstrip("+~") for o in given]
    keep = [
        o
        for o, key in zip(given, keys)
        if key.startswith(_VERIFY_KEYS)
        and key not in ("verify.initial_states", "verify.controllers")
    ]
    if not any(o.startswith("task=") for o in keep):
        keep.insert(0, override_arg("task", task.name))
    ref = cfg.task.get("reference_dir") if "task" in cfg else None
    if ref and not any(o.startswith("task.reference_dir=") for o in keep):
        keep.append(override_arg("task.reference_dir", str(ref)))
    return keep


def trained_name(cfg: DictConfig) -> str:
    """What a run calls the controller it trains: `spvt` for the SPVT trainers (supervised,
    ppo), else the baseline's `trainer.kind` (sac_rcbf, respo, vsrl)."""
    kind = str(cfg.trainer.kind)
    return "spvt" if kind in ("supervised", "ppo") else kind


def run_training(cfg: DictConfig, out_dir: Path) -> dict[str, Any]:
    """Train, save and check the controller as the module docstring says; returns results.json."""
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.train.get("threads"):
        torch.set_num_threads(int(cfg.train.threads))
    seed_everything(int(cfg.seed))
    device = resolve_device(str(cfg.device))
    task = make_task(cfg.task)
    generator, anchor = load_models(cfg, task)
    generator, anchor = generator.to(device).eval(), anchor.to(device).eval()
    image_eps = resolve_image_eps(cfg.verify.get("image_eps", 0.0), task, generator)
    draw, spv_states, spv_source = split_initial_states(StateSelection.from_config(cfg), task)
    torch.save(task.to_user_units(spv_states).cpu(), out_dir / SPV_STATES_FILE)

    ckpt = checkpoint_path(cfg, task, generator, anchor)
    logger = make_logger(cfg.logger, out_dir, "spvt", hparams=cfg)
    trainer = build_trainer(cfg, task, generator, anchor, draw, ckpt, logger, image_eps)
    if cfg.train.get("init"):
        load_initial_controller(trainer.controller, Path(str(cfg.train.init)))
    resume = resolve_resume(cfg, ckpt)
    if resume is not None:
        if trainer.resume_from(resume):
            log.info(f"train: resuming {resume} at epoch {trainer.epoch}")
        else:
            log.info(f"train: no checkpoint at {resume}; starting from the anchor")
    t_train = time.perf_counter()
    controller = trainer.fit(stop_after=cfg.train.get("stop_after"))
    train_seconds = time.perf_counter() - t_train
    close_logger(logger)
    if not trainer.finished:
        path = save_controller(out_dir / STOPPED_CONTROLLER_FILE, controller, task, anchor, cfg)
        verify_args = [
            *verify_overrides(cfg, task),
            override_arg("verify.initial_states", str(out_dir / SPV_STATES_FILE)),
            override_arg("verify.controllers", ["anchor", f"{trained_name(cfg)}:{path}"]),
        ]
        log.info(
            f"train: stopped at epoch {trainer.epoch}; resume with train.resume=true, "
            f"or verify this controller on the run's SPV states: python -m spvt_rl.verify "
            + shlex.join(verify_args)
        )
        return {"stopped_at": trainer.epoch, "checkpoint": str(ckpt), "controller": str(path)}

    history = trainer.history
    save_controller(out_dir / CONTROLLER_FILE, controller, task, anchor, cfg)
    atomic.write_text(
        out_dir / TRAINING_FILE,
        json.dumps({"history": history, "checkpoint": str(ckpt)}, indent=1, default=float),
    )

    results: dict[str, Any] = {
        "task": task.name,
        "trainer": str(cfg.trainer.kind),
        "train_seconds": train_seconds,
        "spv_states": spv_source,
        "controllers": {},
    }
    eval_states = spv_states[: min(100, spv_states.shape[0])].to(device)
    for name, ctrl in (("anchor", anchor), (trained_name(cfg), controller)):
        entry: dict[str, Any] = {
            "imitation_mse": imitation_error(task, generator, ctrl, spv_states.to(device), 7),
            **generator_reward(task, generator, ctrl, eval_states, task.episode_length, 8),
        }
        results["controllers"][name] = entry

    if bool(cfg.train.spv):
        method, options = spv_options(cfg)
        k_max = int(cfg.verify.k_max)
        t_spv = time.perf_counter()
        spv = run_spv(
            generator, {"anchor": anchor, trained_name(cfg): controller}, task, spv_states, k_max,
            method, out_dir, image_eps=image_eps, device=device, **options,
            settings={
                "initial states": spv_source,
                "training": f"{cfg.trainer.kind}, {trainer.describe()}",
                "training wall time": f"{train_seconds:.1f} s",
            },
        )  # fmt: skip
        results["spv_seconds"] = time.perf_counter() - t_spv
        for name, row in spv_fields(spv, k_max, float(cfg.verify.delta)).items():
            results["controllers"][name].update(row)
    results["total_seconds"] = time.perf_counter() - t_start
    atomic.write_text(out_dir / RESULTS_FILE, json.dumps(results, indent=1))
    append_summary(out_dir, results)
    print_results(results)
    return results
