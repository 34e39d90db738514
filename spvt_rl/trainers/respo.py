"""The RESPO baseline (Ganai et al. 2023): PPO with a learned reachability estimate that
switches the policy between reward and safety (`spvt_rl.objectives.respo.RESPOLoss`).

Each update collects `train.frames_per_batch` env steps (camera observations, a TorchRL
`Collector`; the actor wraps the controller as in `trainers/ppo_common.py`), marks the steps
that end in a violation as cost 1 (the env terminates them), computes GAE for reward and cost,
the reachability targets, and runs `train.ppo_epochs` passes of minibatch RESPO steps (the
first `critic_warmup_updates` fit only the critics and p, so fresh critics do not drag the
anchor's actor around; the actor then learns at `actor_lr`). After
each update the Lagrange multiplier takes a dual-ascent step on the batch's violation rate
above `cost_limit`. The actor starts from the anchor, like SPVT.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives.value import GAE

from spvt_rl.objectives.respo import RESPOLoss, reach_targets
from spvt_rl.trainers.collector_loop import BaselineLoop, LoopSettings
from spvt_rl.trainers.ppo_common import (
    PPOModules,
    actor_critic_adam,
    ppo_modules_for,
    ppo_update,
)

COST_KEY = "cost"


@dataclass(frozen=True, kw_only=True)
class RESPOSettings(LoopSettings):
    """Hyperparameters (`conf/trainer/respo.yaml` names their sources)."""

    TRAINER: ClassVar[str] = "RESPO"

    ppo_epochs: int
    minibatch_size: int
    critic_warmup_updates: int
    clip_epsilon: float
    gae_lambda: float
    reach_gamma: float
    entropy_coeff: float
    critic_coeff: float
    lagrange_init: float
    lagrange_lr: float
    lagrange_max: float
    cost_limit: float

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.reach_gamma <= 1.0:
            raise ValueError(f"trainer.reach_gamma must be in (0, 1], got {self.reach_gamma}")


def _state_mlp(in_dim: int, hidden: tuple[int, ...]) -> MLP:
    return MLP(in_features=in_dim, out_features=1, num_cells=list(hidden), activation_class=nn.Tanh)


class RESPOTrainer(BaselineLoop):
    """RESPO from the anchor; `fit()` returns the trained controller (eval mode)."""

    CHECKPOINT_KIND = "respo"
    CHECKPOINT_WHAT = "a RESPO checkpoint"
    SETTINGS = RESPOSettings
    LOOP_NAME = "RESPO updates"
    LOG_PREFIX = "respo/"

    def build(self) -> None:
        """The networks, loss and optimiser (after `BaselineLoop.__init__`'s common part)."""
        s, task = self.settings, self.task
        ppo = ppo_modules_for(self.controller, task.action_dim, task.state_dim, s)
        self.reward_gae = ppo.advantage
        self.reward_gae.set_keys(advantage="reward_advantage")
        self.cost_critic = ValueOperator(
            _state_mlp(task.state_dim, s.critic_hidden), in_keys=["state"],
            out_keys=["cost_value"],
        )  # fmt: skip
        self.cost_gae = GAE(
            gamma=s.gamma, lmbda=s.gae_lambda, value_network=self.cost_critic, average_gae=False
        )
        self.cost_gae.set_keys(
            reward=COST_KEY, value="cost_value", advantage="cost_advantage",
            value_target="cost_value_target",
        )  # fmt: skip
        self.reach = ValueOperator(
            _state_mlp(task.state_dim, s.critic_hidden), in_keys=["state"],
            out_keys=["reach_logit"],
        )  # fmt: skip
        self.loss = RESPOLoss(ppo.loss, self.cost_critic, self.reach, lagrange=s.lagrange_init)
        self.loss.to(self.device)
        self.modules = PPOModules(
            self.controller, ppo.actor, ppo.critic, self.loss, self.targets
        )  # ppo_update runs `targets` then this loss
        self.optimizer = actor_critic_adam(self.loss, ppo.actor, actor_lr=s.actor_lr, lr=s.lr)

    # ---- bookkeeping -------------------------------------------------------------------------
    def describe(self) -> str:
        s = self.settings
        return (
            f"RESPO: {s.batches} updates x {s.frames_per_batch} steps, {s.ppo_epochs} epochs per "
            f"update, minibatch {s.minibatch_size}, lr {s.lr:g}, reach gamma {s.reach_gamma}, "
            f"lambda {float(self.loss.lagrange):.3g}"
        )

    def checkpointed(self) -> dict[str, Any]:
        return {"loss": self.loss, "optimizer": self.optimizer}

    def rng_generators(self) -> tuple[torch.Generator, ...]:
        return (self.rng,)

    # ---- training ----------------------------------------------------------------------------
    def targets(self, batch: TensorDictBase) -> None:
        """Cost, reward and cost GAE, and reachability targets, written into `batch`."""
        batch.set(("next", COST_KEY), batch.get(("next", "terminated")).to(torch.float32))
        self.reward_gae(batch)
        self.cost_gae(batch)
        batch.set(
            "reach_target", reach_targets(self.reach, batch, COST_KEY, self.settings.reach_gamma)
        )

    def collector_policy(self) -> nn.Module:
        return self.modules.actor

    def learn(self, batch: TensorDictBase) -> dict[str, float]:
        s = self.settings
        self.loss.train_actor = self.batches_done >= s.critic_warmup_updates
        losses = ppo_update(
            batch, self.modules, self.optimizer, epochs=s.ppo_epochs,
            minibatch_size=s.minibatch_size, max_grad_norm=s.max_grad_norm, generator=self.rng,
        )  # fmt: skip
        cost_rate = float(batch["next", COST_KEY].mean())
        lam = float(self.loss.lagrange) + s.lagrange_lr * (cost_rate - s.cost_limit)
        self.loss.lagrange.fill_(min(max(lam, 0.0), s.lagrange_max))
        with torch.no_grad():
            reach = torch.sigmoid(self.reach(batch.copy())["reach_logit"]).mean()
        return {
            "reward_per_step": float(batch["next", "reward"].mean()),
            "violations": float(batch["next", COST_KEY].sum()),
            "reach_prob": float(reach), "lagrange": float(self.loss.lagrange), **losses,
        }  # fmt: skip

    def postfix(self, record: dict[str, float]) -> dict[str, str]:
        return {"r": f"{record['reward_per_step']:.3f}", "lam": f"{record['lagrange']:.3f}"}
