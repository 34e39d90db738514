"""The trainer a config asks for (`trainer.kind`): SPVT (supervised, ppo) or a baseline
(sac_rcbf, respo, vsrl)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from torch import Tensor, nn

from spvt_rl.config import to_container
from spvt_rl.data import dataset as ds
from spvt_rl.runtime import derived_seed
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.rollout import has_camera
from spvt_rl.trainers.curriculum import Curriculum
from spvt_rl.trainers.ppo_safety import PPOSafetySPVT
from spvt_rl.trainers.respo import RESPOTrainer
from spvt_rl.trainers.sac_rcbf import SACRCBFTrainer
from spvt_rl.trainers.supervised import AdaptiveSettings, SupervisedSettings, SupervisedSPVT
from spvt_rl.trainers.vsrl import VSRLTrainer, check_whole_input
from spvt_rl.verify.states import StateDraw


def _merged(cfg: DictConfig) -> dict[str, Any]:
    values: dict[str, Any] = {}
    for section in ("trainer", "train", "loss"):
        values.update(to_container(cfg.get(section)) or {})
    return values


def build_trainer(
    cfg: DictConfig,
    task: Task,
    generator: nn.Module,
    anchor: nn.Module,
    draw: StateDraw,
    checkpoint: Path,
    logger: Any,
    image_eps: float,
) -> SupervisedSPVT | PPOSafetySPVT | SACRCBFTrainer | RESPOTrainer | VSRLTrainer:
    """The configured trainer, starting from `anchor`, drawing training states from `draw`."""
    kind = str(cfg.trainer.kind)
    bound_options = to_container(cfg.loss.get("bound_options")) or {}
    if kind == "vsrl":
        check_whole_input(task, int(cfg.trainer.max_input_dim))
    if kind in ("supervised", "vsrl"):
        settings = SupervisedSettings.from_mapping({**_merged(cfg), "image_eps": image_eps})
        curriculum = Curriculum.from_config(to_container(cfg.curriculum), total=settings.epochs)
        adaptive = AdaptiveSettings.from_mapping(to_container(cfg.adaptive))
        common = {
            "seed": derived_seed(int(cfg.seed), "spvt-train"), "checkpoint": checkpoint,
            "logger": logger, "bound_options": bound_options,
        }  # fmt: skip
        if kind == "vsrl":
            return VSRLTrainer.from_config(
                cfg, task, generator, anchor, settings, adaptive, curriculum, draw, **common,
                perf_data=perf_pairs(cfg, task, settings),
            )  # fmt: skip
        return SupervisedSPVT(
            task, generator, anchor, settings, adaptive, curriculum, draw, **common,
            perf_data=perf_pairs(cfg, task, settings),
        )  # fmt: skip
    if kind == "ppo":
        return PPOSafetySPVT.from_config(
            cfg, task, generator, anchor, draw, checkpoint=checkpoint, logger=logger,
            image_eps=image_eps, bound_options=bound_options,
        )  # fmt: skip
    baselines = {"sac_rcbf": SACRCBFTrainer, "respo": RESPOTrainer}
    if kind in baselines:
        return baselines[kind].from_config(
            cfg, task, generator, anchor, seed=derived_seed(int(cfg.seed), f"baseline-{kind}"),
            checkpoint=checkpoint, logger=logger,
        )  # fmt: skip
    raise ValueError(
        f"unknown trainer.kind {kind!r}; choose supervised, ppo, sac_rcbf, respo or vsrl"
    )


def perf_pairs(
    cfg: DictConfig, task: Task, settings: SupervisedSettings
) -> tuple[Tensor, Tensor] | None:
    """`loss.perf_images=dataset`: the anchor's own (true image, state) pairs, else None; `auto`:
    the pairs where the task has true images (a camera, or `data.source=folder`)."""
    if settings.perf_images == "generator":
        return None
    if settings.perf_images == "auto" and not (
        has_camera(task) or str(cfg.data.source) == "folder"
    ):
        return None
    data = ds.ensure_dataset(ds.imitation_data_config(cfg))
    return ds.dataset_tensors(data)
