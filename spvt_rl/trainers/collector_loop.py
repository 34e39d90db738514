"""The loop every env-collecting trainer shares (PPO + safety, SAC-RCBF, RESPO).

A TorchRL `Collector` over the task's env (`trainers/ppo_common.make_collector`) yields
`frames_per_batch` steps at a time; `learn(batch)` (the subclass's one job) trains on them and
returns the batch's metrics. After each batch the loop syncs the collector's policy weights,
counts frames, checks the metrics are finite, logs them, writes the checkpoint (`Resumable`) and
moves the progress bar. `fit(stop_after)` stops after that many batches (a resumable stop).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from spvt_rl.loggers import log_scalars
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.env import make_task_env
from spvt_rl.trainers.ppo_common import make_collector
from spvt_rl.trainers.resumable import Resumable, rng_states, set_rng_states, trainable_copy


class CollectorLoop(Resumable):
    """Subclasses set `LOOP_NAME` (progress bar and errors), `LOG_PREFIX`, and the attributes
    `task`, `generator`, `controller`, `seed`, `device`, `logger`, and provide `total_batches`,
    `frames_per_batch`, `num_envs`, `obs`, `progress`, `collector_policy()` and `learn(batch)`."""

    LOOP_NAME: str
    LOG_PREFIX: str
    task: Task
    generator: nn.Module
    controller: nn.Module
    seed: int
    device: torch.device
    logger: Any
    total_batches: int
    frames_per_batch: int
    num_envs: int
    obs: str
    progress: bool

    def init_loop(self) -> None:
        """Counters and history of a fresh run (call at the end of `__init__`)."""
        self.batches_done = 0
        self.frames = 0
        self.history: list[dict[str, float]] = []

    def checkpointed(self) -> dict[str, Any]:
        """What the checkpoint saves besides the loop's counters: name -> an object with
        `state_dict()` / `load_state_dict()` (losses, optimisers, buffers)."""
        raise NotImplementedError

    def rng_generators(self) -> tuple[torch.Generator, ...]:
        """The generators whose states the checkpoint keeps (with torch's global one)."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        parts = {name: obj.state_dict() for name, obj in self.checkpointed().items()}
        return {
            "batches_done": self.batches_done,
            "frames": self.frames,
            "history": list(self.history),
            **parts,
            "rng": rng_states(*self.rng_generators()),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for name, obj in self.checkpointed().items():
            obj.load_state_dict(state[name])
        set_rng_states(state["rng"], *self.rng_generators())
        self.batches_done = int(state["batches_done"])
        self.frames = int(state["frames"])
        self.history = [dict(h) for h in state["history"]]

    @property
    def epoch(self) -> int:
        """Batches done (the curriculum position), named like the supervised trainer's epochs."""
        return self.batches_done

    @property
    def finished(self) -> bool:
        return self.batches_done >= self.total_batches

    def collector_policy(self) -> nn.Module:
        raise NotImplementedError

    def learn(self, batch: TensorDictBase) -> dict[str, float]:
        raise NotImplementedError

    def postfix(self, record: dict[str, float]) -> dict[str, str]:
        """Progress-bar fields of a batch's record."""
        return {"r": f"{record.get('reward_per_step', math.nan):.3f}"}

    def fit(self, stop_after: int | None = None) -> nn.Module:
        remaining = (self.total_batches - self.batches_done) * self.frames_per_batch
        if remaining <= 0 or stop_after == 0:
            return self.controller.eval()
        env = make_task_env(
            self.task, self.num_envs, obs=self.obs,
            generator=self.generator if self.obs == "generator" else None,
            seed=self.seed + self.batches_done, device=self.device,
        )  # fmt: skip
        collector = make_collector(
            env, self.collector_policy(), self.frames_per_batch, remaining, device=self.device
        )
        bar = tqdm(
            total=self.total_batches, initial=self.batches_done, desc=self.LOOP_NAME,
            disable=not self.progress, unit="batch",
        )  # fmt: skip
        done = 0
        try:
            for batch in collector:
                t0 = time.perf_counter()
                self.controller.eval()  # BatchNorm keeps the anchor's statistics
                metrics = self.learn(batch)
                collector.update_policy_weights_()
                self.frames += batch.numel()
                self.batches_done += 1
                record = {
                    "update": self.batches_done, "frames": self.frames, **metrics,
                    "seconds": time.perf_counter() - t0,
                }  # fmt: skip
                if not all(math.isfinite(float(v)) for v in record.values()):
                    raise FloatingPointError(
                        f"{self.LOOP_NAME} diverged at batch {self.batches_done}: {record}"
                    )
                self.history.append(record)
                log_scalars(self.logger, record, step=self.frames, prefix=self.LOG_PREFIX)
                self.save()
                bar.update(1)
                bar.set_postfix(self.postfix(record))
                done += 1
                if stop_after is not None and done >= stop_after:
                    break
        finally:
            bar.close()
            collector.shutdown()
            if not env.is_closed:
                env.close()
        return self.controller.eval()


@dataclass(frozen=True, kw_only=True)
class LoopSettings:
    """What every baseline's collector loop reads: the env-step budget, the envs, the
    optimiser and the critics (`conf/trainer/<kind>.yaml` and `train:`)."""

    TRAINER: ClassVar[str] = "this trainer"

    total_steps: int
    frames_per_batch: int
    lr: float
    actor_lr: float
    gamma: float
    init_scale: float
    max_grad_norm: float
    critic_hidden: tuple[int, ...]
    num_envs: int
    obs: str
    progress: bool = True

    def __post_init__(self) -> None:
        if self.frames_per_batch < 1 or self.total_steps < self.frames_per_batch:
            raise ValueError(
                f"{self.TRAINER} needs train.frames_per_batch >= 1 and train.total_steps >= "
                f"frames_per_batch (got {self.frames_per_batch}, {self.total_steps})"
            )
        if self.obs not in ("camera", "generator"):
            raise ValueError(f"trainer.obs must be camera or generator, got {self.obs!r}")

    @property
    def batches(self) -> int:
        return self.total_steps // self.frames_per_batch


class BaselineLoop(CollectorLoop):
    """A baseline trainer on its `SETTINGS` (a `LoopSettings`; `artifacts.trainer` builds them
    from the config). The constructor keeps the
    common pieces: a trainable copy of the anchor as `controller`, a seeded `rng`, the loop's
    sizes; then `build()`, the subclass's networks, loss and optimiser."""

    SETTINGS: type[LoopSettings]

    def __init__(
        self,
        task: Task,
        generator: nn.Module,
        anchor: nn.Module,
        settings: LoopSettings,
        *,
        seed: int = 0,
        checkpoint: Path | None = None,
        logger: Any | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.task = task
        self.generator = generator
        self.settings = settings
        self.seed = int(seed)
        self.checkpoint = checkpoint
        self.logger = logger
        self.device = torch.device(device)
        self.rng = torch.Generator().manual_seed(self.seed)
        self.controller = trainable_copy(anchor)
        self.total_batches, self.frames_per_batch = settings.batches, settings.frames_per_batch
        self.num_envs, self.obs, self.progress = settings.num_envs, settings.obs, settings.progress
        self.build()
        self.init_loop()

    def build(self) -> None:
        """The subclass's networks, loss and optimiser."""
        raise NotImplementedError
