"""PPO + safety SPVT (the drone): ClipPPOLoss + GAE + SafetyLoss in one optimiser step.

Each update collects `frames_per_batch` environment steps with a TorchRL `Collector` (the actor
wraps the controller, so the deployed policy is exactly the verified one), computes GAE and runs
`ppo_epochs` passes of minibatch PPO. Every minibatch step also draws `safety_batch_size` initial
states from the adaptive set (Algorithm 1) and adds lambda_2 L_safety, computed through the
frozen generator, the controller and the sound dynamics: the optimiser steps on the sum of all
`loss_*` entries. The horizon follows the curriculum over updates; p moves against a reward
target (90% of the reward per step of the first batch, i.e. of the anchor's own behaviour).

Checkpoints after every update: actor/critic (the loss module), optimiser, adaptive set, frames,
history and RNG states. A resumed run continues at the next update with freshly reset
environments (episodes in flight are not restored).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from spvt_rl.objectives import SafetyLoss, SafetyTermSettings
from spvt_rl.tasks.base import Task
from spvt_rl.trainers.collector_loop import CollectorLoop
from spvt_rl.trainers.curriculum import Curriculum
from spvt_rl.trainers.ppo_common import PPOObjectiveSettings, ppo_modules_for, ppo_update
from spvt_rl.trainers.resumable import trainable_copy
from spvt_rl.trainers.supervised import AdaptiveSettings, StateDraw


@dataclass
class PPOSafetySettings(PPOObjectiveSettings, SafetyTermSettings):
    """Hyperparameters of PPO + safety (defaults: the paper's SPVT table for the drone)."""

    total_steps: int = 100_000
    frames_per_batch: int = 1000
    ppo_epochs: int = 20
    safety_batch_size: int = 32
    init_scale: float = 0.1
    num_envs: int = 8
    obs: str = "camera"
    reward_target: float = 0.9
    progress: bool = True

    def __post_init__(self) -> None:
        if self.frames_per_batch < 1 or self.total_steps < self.frames_per_batch:
            raise ValueError(
                "PPO + safety needs frames_per_batch >= 1 and total_steps >= frames_per_batch "
                f"(got {self.frames_per_batch}, {self.total_steps})"
            )
        if self.obs not in ("camera", "generator"):
            raise ValueError(f"trainer.obs must be camera or generator, got {self.obs!r}")
        if self.safety_batch_size < 1 or self.minibatch_size < 1 or self.ppo_epochs < 1:
            raise ValueError("safety_batch_size, minibatch_size and ppo_epochs must be >= 1")

    @property
    def updates(self) -> int:
        return self.total_steps // self.frames_per_batch


class PPOSafetySPVT(CollectorLoop):
    """PPO + safety loop; `fit()` returns the trained controller (eval mode)."""

    CHECKPOINT_KIND = "ppo-safety-spvt"
    CHECKPOINT_WHAT = "a PPO + safety SPVT checkpoint"
    LOOP_NAME = "PPO + safety updates"
    LOG_PREFIX = "spvt/"

    def __init__(
        self,
        task: Task,
        generator: nn.Module,
        anchor: nn.Module,
        settings: PPOSafetySettings,
        adaptive: AdaptiveSettings,
        curriculum: Curriculum,
        draw_states: StateDraw,
        *,
        seed: int = 0,
        checkpoint: Path | None = None,
        logger: Any | None = None,
        bound_options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.task = task
        self.generator = generator
        self.settings = s = settings
        self.curriculum = curriculum
        self.checkpoint = checkpoint
        self.logger = logger
        self.seed = int(seed)
        self.device = torch.device(device)
        self.controller = trainable_copy(anchor)
        self.modules = ppo_modules_for(self.controller, task.action_dim, task.state_dim, s)
        self.modules.loss.to(self.device)
        self.optimizer = torch.optim.Adam(self.modules.loss.parameters(), lr=s.lr)
        self.safety = SafetyLoss.from_settings(
            generator, self.controller, task, s, horizon=curriculum.k_at(0),
            bound_options=bound_options,
        )  # fmt: skip
        self.data_rng = torch.Generator().manual_seed(self.seed)
        self.ppo_rng = torch.Generator().manual_seed(self.seed + 1)
        # the p rule's target is set from the first batch's reward (see module docstring)
        self.data = adaptive.build(draw_states, self.data_rng, threshold=math.inf)
        self.reward_threshold: float | None = None
        self._safety_sums: dict[str, float] = {}
        self.total_batches, self.frames_per_batch = s.updates, s.frames_per_batch
        self.num_envs, self.obs, self.progress = s.num_envs, s.obs, s.progress
        self.init_loop()

    # ---- bookkeeping -------------------------------------------------------------------------
    def describe(self) -> str:
        s = self.settings
        return (
            f"{s.updates} updates x {s.frames_per_batch} steps, {s.ppo_epochs} epochs per update, "
            f"minibatch {s.minibatch_size}, safety batch {s.safety_batch_size}, loss bounds "
            f"{s.bounds}, lambda_safety {s.lambda_safety}, lr {s.lr:g}, K stages "
            f"{list(self.curriculum.stages)}"
        )

    def checkpointed(self) -> dict[str, Any]:
        return {"loss": self.modules.loss, "optimizer": self.optimizer, "data": self.data}

    def rng_generators(self) -> tuple[torch.Generator, ...]:
        return (self.ppo_rng,)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "reward_threshold": self.reward_threshold}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        self.reward_threshold = state["reward_threshold"]
        if self.reward_threshold is not None and self.data.p_rule is not None:
            self.data.p_rule.target = float(self.reward_threshold)

    # ---- training ----------------------------------------------------------------------------
    def safety_term(self, minibatch: TensorDictBase) -> TensorDictBase:
        """`extra_loss` for `ppo_update`: lambda_2 L_safety on adaptive initial states."""
        batch = self.data.sample(self.settings.safety_batch_size)
        td = TensorDict({"state": batch.get("state").to(self.device)}, batch.batch_size)
        out = self.safety(td)
        self.data.update(batch, td.get("eta"))
        for key in ("safety",):
            self._safety_sums[key] = self._safety_sums.get(key, 0.0) + float(out[key])
        self._safety_sums["n"] = self._safety_sums.get("n", 0.0) + 1
        self._safety_sums["verified"] = self._safety_sums.get("verified", 0.0) + float(
            (out["verified_steps"] >= self.safety.horizon).float().mean()
        )
        return out.select("loss_safety")

    def collector_policy(self) -> nn.Module:
        return self.modules.actor

    def learn(self, batch: TensorDictBase) -> dict[str, float]:
        s = self.settings
        k = self.curriculum.k_at(self.batches_done)
        self.safety.horizon = k
        reward = float(batch["next", "reward"].mean())
        if self.reward_threshold is None:
            # p down while reward < reward_target x the first batch's (perf loss = -reward)
            base = s.reward_target * reward if reward > 0 else reward / s.reward_target
            self.reward_threshold = -base
            if self.data.p_rule is not None:
                self.data.p_rule.target = self.reward_threshold
        self._safety_sums = {}
        losses = ppo_update(
            batch, self.modules, self.optimizer, epochs=s.ppo_epochs,
            minibatch_size=s.minibatch_size, max_grad_norm=s.max_grad_norm,
            generator=self.ppo_rng, extra_loss=self.safety_term,
        )  # fmt: skip
        p_used = self.data.p
        self.data.end_epoch(perf_loss=-reward)
        n = max(1.0, self._safety_sums.get("n", 0.0))
        return {
            "K": k, "p": p_used, "reward_per_step": reward,
            "safety": self._safety_sums.get("safety", 0.0) / n,
            "train_verified_fraction": self._safety_sums.get("verified", 0.0) / n,
            "hard_states": self.data.hard_size, **losses,
        }  # fmt: skip

    def postfix(self, record: dict[str, float]) -> dict[str, str]:
        return {
            "K": str(int(record["K"])), "r": f"{record['reward_per_step']:.3f}",
            "safety": f"{record['safety']:.4f}",
        }  # fmt: skip
