"""The SPVT trainer a config asks for (`trainer.kind`: supervised or ppo)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from torch import nn

from spvt_rl.config import to_container
from spvt_rl.runtime import derived_seed
from spvt_rl.tasks.base import Task
from spvt_rl.trainers.curriculum import Curriculum
from spvt_rl.trainers.ppo_safety import PPOSafetySPVT
from spvt_rl.trainers.supervised import AdaptiveSettings, SupervisedSettings, SupervisedSPVT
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
) -> SupervisedSPVT | PPOSafetySPVT:
    """The configured trainer, starting from `anchor`, drawing training states from `draw`."""
    kind = str(cfg.trainer.kind)
    bound_options = to_container(cfg.loss.get("bound_options")) or {}
    if kind == "supervised":
        settings = SupervisedSettings.from_mapping({**_merged(cfg), "image_eps": image_eps})
        curriculum = Curriculum.from_config(to_container(cfg.curriculum), total=settings.epochs)
        return SupervisedSPVT(
            task, generator, anchor, settings,
            AdaptiveSettings.from_mapping(to_container(cfg.adaptive)), curriculum, draw,
            seed=derived_seed(int(cfg.seed), "spvt-train"), checkpoint=checkpoint,
            logger=logger, bound_options=bound_options,
        )  # fmt: skip
    if kind == "ppo":
        return PPOSafetySPVT.from_config(
            cfg, task, generator, anchor, draw, checkpoint=checkpoint, logger=logger,
            image_eps=image_eps, bound_options=bound_options,
        )  # fmt: skip
    raise ValueError(f"unknown trainer.kind {kind!r}; choose supervised or ppo")
