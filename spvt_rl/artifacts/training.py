"""The `spvt-train` stage: where SPVT training keeps its per-epoch checkpoints.

The folder is keyed by the training, trainer, loss, adaptive-sampling and curriculum configs,
the seed and the identities of the generator and anchor it starts from, so that
`train.resume=true` finds the checkpoint of the same run from any run directory.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig
from torch import nn

from spvt_rl.config import to_container
from spvt_rl.stages import make_stage, task_key
from spvt_rl.tasks.base import Task

CHECKPOINT_FILE = "checkpoint.pt"

# training-config entries that do not change what is trained (excluded from the checkpoint key)
_NOT_IN_KEY = ("resume", "spv", "spv_seed", "threads", "progress", "stop_after")


def _identity(module: nn.Module, task: Task) -> str:
    """A model's part of the key: its artifact folder's name, or the task's released models."""
    folder = getattr(module, "artifact_dir", None)
    if folder is not None:
        return Path(folder).name
    return f"{task.name}:{getattr(task, 'reference_dir', 'released')}"


def checkpoint_path(cfg: DictConfig, task: Task, generator: nn.Module, anchor: nn.Module) -> Path:
    """Config-keyed checkpoint location in the stage cache (stable across run directories)."""
    train = {k: v for k, v in (to_container(cfg.train) or {}).items() if k not in _NOT_IN_KEY}
    parts = [
        task_key(cfg.task), train, to_container(cfg.trainer), to_container(cfg.loss),
        to_container(cfg.adaptive), to_container(cfg.curriculum), int(cfg.seed),
        _identity(generator, task), _identity(anchor, task),
    ]  # fmt: skip
    return make_stage(cfg.home, task.name, "spvt-train", *parts).path / CHECKPOINT_FILE


def resolve_resume(cfg: DictConfig, default: Path) -> Path | None:
    """`train.resume`: false (None), true (the keyed checkpoint) or a checkpoint file / folder."""
    value = cfg.train.resume
    if value in (False, None, "false", "False"):
        return None
    if value in (True, "true", "True"):
        return default
    path = Path(str(value))
    return path / CHECKPOINT_FILE if path.is_dir() else path
