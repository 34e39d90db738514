"""The trainer a config asks for (`trainer.kind`): SPVT (supervised, ppo) or a baseline
(sac_rcbf, respo, vsrl), built from the config in this one place (`trainers.settings` turns the
config sections into each trainer's typed settings; the trainers never read a config)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from torch import Tensor, nn

from spvt_rl.artifacts.dataset import ensure_dataset, imitation_data_config
from spvt_rl.config import to_container
from spvt_rl.data import dataset as ds
from spvt_rl.runtime import derived_seed
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.rollout import has_camera
from spvt_rl.trainers.curriculum import Curriculum
from spvt_rl.trainers.ppo_safety import PPOSafetySettings, PPOSafetySPVT
from spvt_rl.trainers.respo import RESPOTrainer
from spvt_rl.trainers.sac_rcbf import SACRCBFTrainer
from spvt_rl.trainers.settings import section_values, settings_from
from spvt_rl.trainers.supervised import AdaptiveSettings, SupervisedSettings, SupervisedSPVT
from spvt_rl.trainers.vsrl import VSRLTrainer, check_whole_input
from spvt_rl.verify.states import StateDraw


def _values(cfg: DictConfig) -> dict[str, Any]:
    """The flat values every trainer's settings read: `train:`, `loss:`, then the trainer's
    own file (which wins: SAC-RCBF's replay `batch_size` is not SPVT's `train.batch_size`)."""
    sections = ("train", "loss", "trainer")
    return section_values({name: to_container(cfg.get(name)) for name in sections}, *sections)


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
    """The configured trainer, starting from `anchor`, drawing training states from `draw`.

    This is where the trainer's config becomes typed settings (`trainers.settings`); the
    trainers themselves take only those objects."""
    kind = str(cfg.trainer.kind)
    values = _values(cfg)
    bound_options = to_container(cfg.loss.get("bound_options")) or {}
    adaptive = settings_from(AdaptiveSettings, to_container(cfg.adaptive))
    common = {"checkpoint": checkpoint, "logger": logger}
    if kind == "vsrl":
        check_whole_input(task, int(cfg.trainer.max_input_dim))
    if kind in ("supervised", "vsrl"):
        settings = settings_from(SupervisedSettings, values, image_eps=image_eps)
        curriculum = Curriculum.from_config(to_container(cfg.curriculum), total=settings.epochs)
        args = (task, generator, anchor, settings, adaptive, curriculum, draw)
        common |= {
            "seed": derived_seed(int(cfg.seed), "spvt-train"), "bound_options": bound_options,
            "perf_data": perf_pairs(cfg, task, settings),
        }  # fmt: skip
        if kind == "vsrl":
            return VSRLTrainer(*args, max_input_dim=int(cfg.trainer.max_input_dim), **common)
        return SupervisedSPVT(*args, **common)
    device = str(cfg.device)
    if kind == "ppo":
        settings = settings_from(PPOSafetySettings, values, image_eps=image_eps)
        curriculum = Curriculum.from_config(to_container(cfg.curriculum), total=settings.updates)
        return PPOSafetySPVT(
            task, generator, anchor, settings, adaptive, curriculum, draw,
            seed=derived_seed(int(cfg.seed), "spvt-ppo"), bound_options=bound_options,
            device=device, **common,
        )  # fmt: skip
    baselines = {"sac_rcbf": SACRCBFTrainer, "respo": RESPOTrainer}
    if kind in baselines:
        trainer = baselines[kind]
        return trainer(
            task, generator, anchor, settings_from(trainer.SETTINGS, values),
            seed=derived_seed(int(cfg.seed), f"baseline-{kind}"), device=device, **common,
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
    data = ensure_dataset(imitation_data_config(cfg))
    return ds.dataset_tensors(data)
