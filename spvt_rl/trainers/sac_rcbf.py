"""The SAC-RCBF baseline (Emam et al. 2022): SAC whose actions pass a robust CBF safety layer.

TorchRL pieces: a `Collector` over the task's env (camera observations, like every other
trainer), a `ReplayBuffer` (`LazyTensorStorage` + `RandomSampler`), `SACLoss` with twin Q
critics and a learned temperature, and `SoftUpdate` for the target critics.

The safety layer (`spvt_rl.tasks.cbf.PathFollowingCBF`, the closed-form projection where the
constraint is one-dimensional) sits between the actor and the env: the collector executes
`cbf(state, a)` and stores that action; the critics score `Q(s, cbf(s, a))`, so the actor's
loss sees the layer and its gradient flows through the projection (the layer is idempotent,
so the stored safe actions are scored unchanged). The actor's mode is the controller's output,
as in `trainers/ppo_common.py`.

What differs from the original here, on purpose: the layer reads the true state, which a camera
controller does not have once deployed, and `verify` / `evaluate` check the *network* (the
certificate is about the image controller). So the loss adds `distill_weight` x the squared
distance between the network's output and its CBF-corrected value, which teaches the network
the layer's corrections (0 switches it off: plain SAC-RCBF, whose network alone is unchecked).
The actor starts from the anchor, like SPVT, and trains for `train.total_steps` env steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from spvt_rl.tasks.cbf import PathFollowingCBF
from spvt_rl.trainers.collector_loop import BaselineLoop, LoopSettings
from spvt_rl.trainers.ppo_common import actor_critic_adam, loss_total, make_actor


@dataclass(frozen=True, kw_only=True)
class SACRCBFSettings(LoopSettings):
    """Hyperparameters (`conf/trainer/sac_rcbf.yaml` names their sources)."""

    TRAINER: ClassVar[str] = "SAC-RCBF"

    updates_per_batch: int
    batch_size: int
    buffer_size: int
    critic_warmup_batches: int
    tau: float
    alpha_init: float
    cbf_gamma: float
    cbf_lookahead_s: float
    cbf_margin: float
    distill_weight: float

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.updates_per_batch < 1 or self.batch_size < 1 or self.distill_weight < 0:
            raise ValueError(
                "trainer.updates_per_batch and batch_size must be >= 1, distill_weight >= 0"
            )


class CBFQValue(nn.Module):
    """Q(s, cbf(s, a)): the critic scores the action the safety layer lets through."""

    def __init__(self, q: nn.Module, cbf: PathFollowingCBF) -> None:
        super().__init__()
        self.q = q
        self.cbf = cbf

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.q(state, self.cbf(state, action))


class SACRCBFTrainer(BaselineLoop):
    """SAC + CBF layer from the anchor; `fit()` returns the trained controller (eval mode)."""

    CHECKPOINT_KIND = "sac-rcbf"
    CHECKPOINT_WHAT = "a SAC-RCBF checkpoint"
    SETTINGS = SACRCBFSettings
    LOOP_NAME = "SAC-RCBF batches"
    LOG_PREFIX = "sac_rcbf/"

    def build(self) -> None:
        """The networks, loss and optimiser (after `BaselineLoop.__init__`'s common part)."""
        s, task = self.settings, self.task
        self.cbf = PathFollowingCBF(
            task, gamma=s.cbf_gamma, lookahead_s=s.cbf_lookahead_s, margin=s.cbf_margin
        )
        spec = Bounded(-1.0, 1.0, shape=(task.action_dim,), dtype=torch.float32)
        self.actor = make_actor(
            self.controller, task.action_dim, init_scale=s.init_scale, action_spec=spec
        )
        q_net = MLP(
            in_features=task.state_dim + task.action_dim, out_features=1,
            num_cells=list(s.critic_hidden), activation_class=nn.ReLU,
        )  # fmt: skip
        qvalue = ValueOperator(
            CBFQValue(q_net, self.cbf), in_keys=["state", "action"],
            out_keys=["state_action_value"],
        )  # fmt: skip
        self.loss = SACLoss(
            self.actor, qvalue, num_qvalue_nets=2, alpha_init=s.alpha_init, action_spec=spec,
            loss_function="smooth_l1",
        )  # fmt: skip
        self.loss.make_value_estimator(gamma=s.gamma)
        self.loss.to(self.device)
        self.target_update = SoftUpdate(self.loss, tau=s.tau)
        self.optimizer = actor_critic_adam(self.loss, self.actor, actor_lr=s.actor_lr, lr=s.lr)
        self.policy = TensorDictSequential(
            self.actor,
            TensorDictModule(self.cbf, in_keys=["state", "action"], out_keys=["action"]),
        )
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(s.buffer_size), sampler=RandomSampler(),
            batch_size=s.batch_size, generator=self.rng,
        )  # fmt: skip

    # ---- bookkeeping -------------------------------------------------------------------------
    def describe(self) -> str:
        s = self.settings
        return (
            f"SAC-RCBF: {s.batches} batches x {s.frames_per_batch} steps, {s.updates_per_batch} "
            f"updates of {s.batch_size} per batch, lr {s.lr:g}, CBF gamma {s.cbf_gamma} "
            f"lookahead {s.cbf_lookahead_s} s margin {s.cbf_margin}, distill {s.distill_weight}"
        )

    def checkpointed(self) -> dict[str, Any]:
        return {"loss": self.loss, "optimizer": self.optimizer, "buffer": self.buffer}

    def rng_generators(self) -> tuple[torch.Generator, ...]:
        return (self.rng,)

    # ---- training ----------------------------------------------------------------------------
    def distill_term(self, batch) -> torch.Tensor:
        """Squared distance of the network's output to its CBF-corrected value."""
        out = self.controller(batch["image"])
        with torch.no_grad():
            safe = self.cbf(batch["state"], out)
        return self.settings.distill_weight * (out - safe).pow(2).sum(-1).mean()

    def update(self) -> dict[str, float]:
        """`updates_per_batch` SAC steps; in the first `critic_warmup_batches` batches the
        actor does not step (fresh critics would drag the anchor anywhere)."""
        s = self.settings
        train_actor = self.batches_done >= s.critic_warmup_batches
        sums: dict[str, float] = {}
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        for _ in range(s.updates_per_batch):
            mb = self.buffer.sample().to(self.device)
            losses = self.loss(mb)
            if not train_actor:
                losses = losses.exclude("loss_actor")
            total = loss_total(losses)
            terms = {k: float(v.detach()) for k, v in losses.items() if k.startswith("loss_")}
            if s.distill_weight > 0 and train_actor:
                distill = self.distill_term(mb)
                total = total + distill
                terms["loss_distill"] = float(distill.detach())
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            if s.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(params, s.max_grad_norm)
            self.optimizer.step()
            self.target_update.step()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
        return {k: v / s.updates_per_batch for k, v in sums.items()}

    def collector_policy(self) -> nn.Module:
        return self.policy  # the actor, then the CBF layer: the env executes safe actions

    def learn(self, batch) -> dict[str, float]:
        self.buffer.extend(batch.reshape(-1).cpu())
        return {
            "reward_per_step": float(batch["next", "reward"].mean()),
            "violations": float(batch["next", "terminated"].float().sum()),
            **self.update(),
            "alpha": float(self.loss.log_alpha.exp().detach()),
        }

    def postfix(self, record: dict[str, float]) -> dict[str, str]:
        return {"r": f"{record['reward_per_step']:.3f}", "alpha": f"{record['alpha']:.3f}"}
