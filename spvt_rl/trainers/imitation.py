"""Anchor pretraining by imitation: regress the expert's controller output from true images.

The paper's path-following anchors: an MLP (hidden 128-64-32-8, ReLU, Tanh output) trained with
MSE on (image, expert action) pairs, Adam lr 5e-4, batch 256, 200 epochs. The target is the
task's `expert_output(s)` in [-1, 1], the same normalised action the controller outputs.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm.auto import tqdm

from spvt_rl import atomic

log = logging.getLogger(__name__)


@dataclass
class ImitationSettings:
    """Hyperparameters of the imitation anchor (defaults: the paper's table)."""

    epochs: int = 200
    batch_size: int = 256
    lr: float = 5e-4
    weight_decay: float = 0.0
    val_fraction: float = 0.1

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch_size < 1:
            raise ValueError("imitation epochs must be >= 0 and batch_size >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")


class ImitationTrainer:
    """MSE regression of controller(image) onto targets; checkpoints (and resumes) per epoch."""

    def __init__(
        self,
        controller: nn.Module,
        settings: ImitationSettings,
        rng: torch.Generator,
        logger: Any | None = None,
        after_step: Callable[[nn.Module], Any] | None = None,
        penalty: Callable[[nn.Module], Tensor] | None = None,
    ) -> None:
        """`after_step(controller)` runs after every optimiser step (projected gradient, e.g.
        `LatentProjection.project_`); `penalty(controller)`, a scalar added to each batch's
        MSE (e.g. `LatentWidthPenalty`)."""
        self.controller = controller
        self.after_step = after_step
        self.penalty = penalty
        self.settings = settings
        self.rng = rng
        self.logger = logger
        self.opt = torch.optim.Adam(
            controller.parameters(), lr=settings.lr, weight_decay=settings.weight_decay
        )
        self.epoch = 0
        self.history: list[dict[str, float]] = []

    def state_dict(self) -> dict[str, Any]:
        return {
            "controller": self.controller.state_dict(),
            "opt": self.opt.state_dict(),
            "epoch": self.epoch,
            "rng": self.rng.get_state(),
            "history": self.history,
            "settings": asdict(self.settings),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("settings") != asdict(self.settings):
            raise ValueError(
                f"imitation checkpoint has other settings ({state.get('settings')}); "
                "delete it or use the same settings"
            )
        self.controller.load_state_dict(state["controller"])
        self.opt.load_state_dict(state["opt"])
        self.epoch = int(state["epoch"])
        self.rng.set_state(state["rng"])
        self.history = list(state["history"])

    @torch.no_grad()
    def evaluate(self, images: Tensor, targets: Tensor, chunk: int = 4096) -> float:
        """Mean squared error of the controller (eval mode) on a set of pairs."""
        was = self.controller.training
        self.controller.eval()
        total = 0.0
        for i in range(0, images.shape[0], chunk):
            pred = self.controller(images[i : i + chunk])
            total += float(F.mse_loss(pred, targets[i : i + chunk], reduction="sum"))
        self.controller.train(was)
        return total / max(1, targets.numel())

    def fit(
        self,
        images: Tensor,
        targets: Tensor,
        *,
        val_images: Tensor | None = None,
        val_targets: Tensor | None = None,
        checkpoint_path: str | Path | None = None,
        progress: bool = True,
    ) -> list[dict[str, float]]:
        """Train for `settings.epochs` epochs; returns one record per epoch."""
        if images.ndim != 4 or targets.ndim != 2 or images.shape[0] != targets.shape[0]:
            raise ValueError(
                f"need images [N, C, H, W] and targets [N, action_dim]; got "
                f"{tuple(images.shape)} and {tuple(targets.shape)}"
            )
        if not torch.isfinite(images).all() or not torch.isfinite(targets).all():
            raise ValueError("imitation images or targets contain NaN or infinite values")
        if targets.abs().max() > 1.0 + 1e-6:
            raise ValueError("imitation targets must be normalised controller outputs in [-1, 1]")
        s = self.settings
        ckpt = Path(checkpoint_path) if checkpoint_path is not None else None
        if ckpt is not None and ckpt.is_file():
            self.load_state_dict(torch.load(ckpt, map_location="cpu", weights_only=True))
            log.info(f"anchor: resuming imitation at epoch {self.epoch} from {ckpt}")
        n = images.shape[0]
        # BatchNorm needs at least two samples per batch: drop a trailing singleton batch.
        n_batches = max(1, math.ceil(n / s.batch_size))
        bar = tqdm(
            total=s.epochs, initial=self.epoch, desc="imitation epochs", disable=not progress
        )
        while self.epoch < s.epochs:
            self.controller.train()
            order = torch.randperm(n, generator=self.rng).to(images.device)
            total, count = 0.0, 0
            for b in range(n_batches):
                idx = order[b * s.batch_size : (b + 1) * s.batch_size]
                if idx.numel() < 2 and n > 1:
                    continue
                mse = F.mse_loss(self.controller(images[idx]), targets[idx])
                loss = mse if self.penalty is None else mse + self.penalty(self.controller)
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                if self.after_step is not None:
                    self.after_step(self.controller)
                total += float(mse.detach()) * idx.numel()
                count += idx.numel()
            self.epoch += 1
            record = {"epoch": self.epoch, "train_mse": total / max(1, count)}
            if val_images is not None and val_targets is not None and val_images.shape[0] > 0:
                record["val_mse"] = self.evaluate(val_images, val_targets)
            if not all(math.isfinite(v) for v in record.values()):
                raise FloatingPointError(f"imitation diverged at epoch {self.epoch}: {record}")
            self.history.append(record)
            if self.logger is not None:
                for k, v in record.items():
                    if k != "epoch":
                        self.logger.log_scalar(f"anchor/{k}", v, step=self.epoch)
            if ckpt is not None:
                atomic.torch_save(self.state_dict(), ckpt)
            bar.set_postfix(mse=f"{record['train_mse']:.5f}", refresh=False)
            bar.update(1)
        bar.close()
        self.controller.eval()
        return self.history
