"""Supervised SPVT (path following): lambda_1 L_perf + lambda_2 L_safety on adaptive batches.

Per epoch e: K = curriculum.k_at(e); for each batch from the adaptive set (Algorithm 1) one
Adam step on `loss_perf + loss_safety` (TorchRL loss modules), a cosine learning-rate step, and
the batch's eta values go back to the adaptive set (S_A refresh, hardest S_0 states offered to
S_A). After the epoch p moves against the performance target and a checkpoint is written with
everything needed to continue bit for bit: controller, optimiser, scheduler, S_0/S_A (+ writer
heap), p, epoch (= curriculum position), the RNG states and the history.

The controller starts from the anchor and stays in eval mode: BatchNorm keeps the anchor's
running statistics (bounds need them; its affine parameters train), dropout is off. The
generator is frozen.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn
from tqdm.auto import tqdm

from spvt_rl.data.adaptive import AdaptiveTrainingSet, PTarget
from spvt_rl.loggers import log_scalars
from spvt_rl.models.nuisance import LatentProjection
from spvt_rl.objectives import ImitationLoss, SafetyLoss, SafetyTermSettings
from spvt_rl.tasks.base import Task
from spvt_rl.trainers.curriculum import Curriculum
from spvt_rl.trainers.resumable import Resumable, rng_states, set_rng_states, trainable_copy

StateDraw = Callable[[int, torch.Generator], torch.Tensor]
PERF_IMAGES = ("generator", "dataset", "auto")


@dataclass
class SupervisedSettings(SafetyTermSettings):
    """Hyperparameters of supervised SPVT (defaults: the paper's table, as in `conf/`)."""

    epochs: int = 100
    batch_size: int = 256
    batches_per_epoch: int | None = None
    lr: float = 8e-5
    lr_final: float = 1e-5
    weight_decay: float = 0.0
    max_grad_norm: float = 0.0
    lambda_perf: float = 0.25
    perf_target: str = "anchor"
    perf_images: str = "auto"
    project_latent: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(
                f"need epochs >= 1 and batch_size >= 1, got {self.epochs}, {self.batch_size}"
            )
        if self.lr <= 0 or self.lr_final < 0:
            raise ValueError(f"learning rates must be positive, got {self.lr} -> {self.lr_final}")
        if self.lambda_perf < 0 or self.lambda_safety < 0:
            raise ValueError("lambda_perf and lambda_safety must be >= 0")
        if self.perf_images not in PERF_IMAGES:
            raise ValueError(
                f"loss.perf_images must be one of {PERF_IMAGES}, got {self.perf_images!r}"
            )


@dataclass
class AdaptiveSettings:
    """The adaptive training set (Algorithm 1); `enabled=False` samples S_0 uniformly."""

    enabled: bool = True
    s0_size: int = 30000
    capacity: int = 4000
    alpha: float = 1.0
    p: float = 0.5
    p_step: float = 0.05
    p_min: float = 0.0
    p_max: float = 0.9
    perf_target: float = 2.0
    perf_floor: float = 1e-3
    warmup_epochs: int = 1
    hard_fraction: float = 0.1

    def build(self, draw: StateDraw, generator: torch.Generator, threshold: float):
        """The `AdaptiveTrainingSet`; the p rule uses `threshold` as performance target."""
        return AdaptiveTrainingSet(
            draw,
            int(self.s0_size),
            capacity=int(self.capacity),
            alpha=float(self.alpha),
            p=float(self.p) if self.enabled else 0.0,
            p_rule=PTarget(threshold, self.p_step, self.p_min, self.p_max)
            if self.enabled
            else None,
            warmup_epochs=int(self.warmup_epochs) if self.enabled else 0,
            hard_fraction=float(self.hard_fraction) if self.enabled else 0.0,
            generator=generator,
        )


class SupervisedSPVT(Resumable):
    """The supervised SPVT loop; `fit()` returns the trained controller (eval mode)."""

    CHECKPOINT_KIND = "supervised-spvt"
    CHECKPOINT_WHAT = "a supervised SPVT checkpoint"

    def __init__(
        self,
        task: Task,
        generator: nn.Module,
        anchor: nn.Module,
        settings: SupervisedSettings,
        adaptive: AdaptiveSettings,
        curriculum: Curriculum,
        draw_states: StateDraw,
        *,
        seed: int = 0,
        checkpoint: Path | None = None,
        logger: Any | None = None,
        bound_options: Mapping[str, Any] | None = None,
        perf_data: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        """`perf_data`: (true images [M, C, H, W], their states [M, state_dim]) for
        `settings.perf_images == "dataset"`; L_perf then draws its batches from these pairs."""
        self.task = task
        self.perf_data = _checked_perf_data(settings, perf_data, task)
        self.settings = settings
        self.curriculum = curriculum
        self.checkpoint = checkpoint
        self.logger = logger
        self.controller = trainable_copy(anchor)
        # projected gradient descent: the first layer stays orthogonal to g's latent directions
        self.projection = LatentProjection(generator) if settings.project_latent else None
        if self.projection is not None:
            self.projection.project_(self.controller)
        self.device = next(self.controller.parameters()).device
        self.data_rng = torch.Generator().manual_seed(int(seed))
        self.latent_rng = torch.Generator().manual_seed(int(seed) + 1)
        self.perf_rng = torch.Generator().manual_seed(int(seed) + 2)
        self.imitation = ImitationLoss(
            generator, self.controller, task, target=settings.perf_target, anchor=anchor,
            weight=settings.lambda_perf, generator_rng=self.latent_rng,
        )  # fmt: skip
        self.safety = SafetyLoss.from_settings(
            generator, self.controller, task, settings, horizon=curriculum.k_at(0),
            bound_options=bound_options,
        )  # fmt: skip
        self.perf_threshold = self._performance_threshold(adaptive, draw_states, anchor)
        self.data = adaptive.build(draw_states, self.data_rng, self.perf_threshold)
        self.batches_per_epoch = int(
            settings.batches_per_epoch or max(1, adaptive.s0_size // settings.batch_size)
        )
        self.optimizer = torch.optim.Adam(
            self.controller.parameters(), lr=settings.lr, weight_decay=settings.weight_decay
        )
        total = settings.epochs * self.batches_per_epoch
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
            self.optimizer, T_max=max(1, total), eta_min=settings.lr_final
        )
        self.epoch = 0
        self.history: list[dict[str, float]] = []

    def _performance_threshold(
        self, adaptive: AdaptiveSettings, draw: StateDraw, anchor: nn.Module
    ) -> float:
        """p-rule target: perf_target x the anchor's own L_perf (at least perf_floor)."""
        g = torch.Generator().manual_seed(12345)
        states = draw(min(1024, max(64, adaptive.s0_size)), g).to(self.device)
        probe = ImitationLoss(
            self.imitation.generator, anchor, self.task, target=self.settings.perf_target,
            anchor=anchor, generator_rng=torch.Generator().manual_seed(1),
        )  # fmt: skip
        if self.perf_data is not None:
            images, data_states = self.perf_data
            pick = torch.randperm(images.shape[0], generator=g)[: min(1024, images.shape[0])]
            td = TensorDict({"state": data_states[pick], "image": images[pick]}, [pick.numel()])
        else:
            td = TensorDict({"state": states}, [states.shape[0]])
        with torch.no_grad():
            base = float(probe(td.to(self.device))["perf_mse"])
        self.anchor_perf_mse = base
        return max(adaptive.perf_target * base, adaptive.perf_floor)

    @property
    def finished(self) -> bool:
        return self.epoch >= self.settings.epochs

    def describe(self) -> str:
        s = self.settings
        return (
            f"{s.epochs} epochs x {self.batches_per_epoch} batches of {s.batch_size}, "
            f"loss bounds {s.bounds}, lambda_perf {s.lambda_perf}, lambda_safety "
            f"{s.lambda_safety}, lr {s.lr:g} -> {s.lr_final:g} (cosine), K stages "
            f"{list(self.curriculum.stages)}"
        )

    # ---- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "epoch": self.epoch,
            "controller": self.controller.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "data": self.data.state_dict(),
            "rng": rng_states(self.latent_rng, self.perf_rng),
            "history": list(self.history),
            "perf_threshold": self.perf_threshold,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.controller.load_state_dict(state["controller"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.data.load_state_dict(state["data"])  # also restores data_rng (shared by S_A)
        set_rng_states(state["rng"], self.latent_rng, self.perf_rng)
        self.history = [dict(h) for h in state["history"]]
        self.perf_threshold = float(state["perf_threshold"])
        self.epoch = int(state["epoch"])

    # ---- training ----------------------------------------------------------------------------
    def train_epoch(self) -> dict[str, float]:
        s = self.settings
        k = self.curriculum.k_at(self.epoch)
        self.safety.horizon = k
        sums: dict[str, float] = {}
        verified = 0
        seen = 0
        t0 = time.perf_counter()
        bar = tqdm(
            range(self.batches_per_epoch), desc=f"epoch {self.epoch + 1} (K={k})",
            leave=False, disable=not s.progress, unit="batch",
        )  # fmt: skip
        for _ in bar:
            batch = self.data.sample(s.batch_size)
            states = batch.get("state").to(self.device)
            td = TensorDict({"state": states}, batch_size=batch.batch_size, device=self.device)
            losses = self.safety(td).update(self.imitation(self._perf_batch(td)))
            total = sum(v for key, v in losses.items() if key.startswith("loss_"))
            if not torch.isfinite(total):
                raise FloatingPointError(f"SPVT loss is not finite at epoch {self.epoch + 1}")
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            if s.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(self.controller.parameters(), s.max_grad_norm)
            self.optimizer.step()
            if self.projection is not None:
                self.projection.project_(self.controller)
            self.scheduler.step()
            self.data.update(batch, td.get("eta"))
            for key in ("loss_safety", "loss_perf", "safety", "perf_mse"):
                sums[key] = sums.get(key, 0.0) + float(losses[key].detach())
            verified += int((losses["verified_steps"] >= k).sum())
            seen += batch.shape[0]
            bar.set_postfix(
                safety=f"{float(losses['safety']):.4f}", mse=f"{float(losses['perf_mse']):.2e}"
            )
        n = self.batches_per_epoch
        metrics = {key: v / n for key, v in sums.items()}
        p_used = self.data.p
        self.data.end_epoch(perf_loss=metrics["perf_mse"])
        metrics.update(
            epoch=self.epoch + 1, K=k, p=p_used, hard_states=self.data.hard_size,
            train_verified_fraction=verified / max(1, seen),
            lr=self.optimizer.param_groups[0]["lr"], seconds=time.perf_counter() - t0,
        )  # fmt: skip
        self.epoch += 1
        return metrics

    def _perf_batch(self, td: TensorDict) -> TensorDict:
        """L_perf's input: the batch's states (generated images), or as many true (image,
        state) pairs drawn from `perf_data`."""
        if self.perf_data is None:
            return td
        images, states = self.perf_data
        pick = torch.randint(images.shape[0], (td.shape[0],), generator=self.perf_rng)
        return TensorDict(
            {"state": states[pick], "image": images[pick]}, batch_size=td.batch_size
        ).to(self.device)

    def fit(self, stop_after: int | None = None) -> nn.Module:
        """Train to `settings.epochs` (or stop after `stop_after` more epochs: interruption)."""
        bar = tqdm(
            total=self.settings.epochs, initial=self.epoch, desc="SPVT epochs",
            disable=not self.settings.progress, unit="epoch",
        )  # fmt: skip
        done = 0
        while self.epoch < self.settings.epochs:
            if stop_after is not None and done >= stop_after:
                break
            metrics = self.train_epoch()
            self.history.append(metrics)
            log_scalars(self.logger, metrics, step=int(metrics["epoch"]), prefix="spvt/")
            self.save()
            bar.update(1)
            bar.set_postfix(
                K=metrics["K"], safety=f"{metrics['safety']:.4f}",
                mse=f"{metrics['perf_mse']:.2e}", p=f"{metrics['p']:.2f}",
            )  # fmt: skip
            done += 1
        bar.close()
        return self.controller.eval()


def _checked_perf_data(
    settings: SupervisedSettings,
    perf_data: tuple[torch.Tensor, torch.Tensor] | None,
    task: Task,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The (images, states) pairs L_perf uses with perf_images=dataset, checked; else None
    (auto: the pairs when given, else generated images)."""
    if settings.perf_images == "generator" or (
        settings.perf_images == "auto" and perf_data is None
    ):
        return None
    if perf_data is None:
        raise ValueError("loss.perf_images=dataset needs the task's (image, state) dataset")
    images, states = perf_data
    if images.ndim != 4 or states.shape != (images.shape[0], task.state_dim):
        raise ValueError(
            f"perf_images=dataset needs images [M, C, H, W] and states [M, {task.state_dim}], "
            f"got {tuple(images.shape)} and {tuple(states.shape)}"
        )
    if not (torch.isfinite(images).all() and torch.isfinite(states).all()):
        raise ValueError("the perf_images=dataset pairs contain NaN or infinite values")
    return images, states
