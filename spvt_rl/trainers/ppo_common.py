"""Reusable PPO pieces on TorchRL: actor around a verified controller, critic, loss, GAE, collector.

The verified controller must be exactly the deployed policy. The actor therefore wraps the
controller network itself: `loc = controller(image)` in [-1, 1] is the deterministic action, and
exploration draws from a `TruncatedNormal(loc, scale)` on [-1, 1] with a learned,
state-independent scale. Its mode is `loc` (`ExplorationType.MODE`), so evaluating the actor in
mode, or calling the controller directly, gives the same action. The critic may read the
privileged state (`"state"`), which never reaches the controller.

The anchor PPO trainer (`trainers/ppo_anchor.py`) and the SPVT PPO + safety trainer both build
on `make_ppo_modules` and `ppo_update` (whose `extra_loss` hook adds e.g. a `SafetyLoss` term to
the same optimiser step).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    AddStateIndependentNormalScale,
    InteractionType,
    TensorDictModule,
    TensorDictSequential,
)
from torch import Tensor, nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor, TruncatedNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE


@dataclass
class PPOModules:
    """What a PPO loop needs: the actor (wrapping the controller), critic, loss and GAE."""

    controller: nn.Module
    actor: ProbabilisticActor
    critic: ValueOperator
    loss: ClipPPOLoss
    advantage: GAE


@dataclass
class PPOObjectiveSettings:
    """The PPO loss and optimiser settings the anchor's PPO and PPO + safety share (defaults:
    the paper's table); each trainer's settings class adds its own budget and extras."""

    lr: float = 3e-4
    minibatch_size: int = 128
    clip_epsilon: float = 0.2
    gae_lambda: float = 0.95
    gamma: float = 0.99
    entropy_coeff: float = 1e-3
    critic_coeff: float = 0.5
    max_grad_norm: float = 0.5
    critic_hidden: tuple[int, ...] = (256, 256)


def make_actor(
    controller: nn.Module,
    action_dim: int,
    *,
    image_key: str = "image",
    init_scale: float = 0.3,
    min_scale: float = 1e-3,
    action_spec=None,
) -> ProbabilisticActor:
    """Stochastic actor whose mode is `controller(image)` (a TruncatedNormal on [-1, 1])."""
    if init_scale <= 0:
        raise ValueError(f"init_scale must be positive, got {init_scale}")
    loc = TensorDictModule(controller, in_keys=[image_key], out_keys=["loc"])
    scale = TensorDictModule(
        AddStateIndependentNormalScale(
            int(action_dim),
            scale_mapping="exp",
            scale_lb=min_scale,
            init_value=math.log(init_scale),
        ),
        in_keys=["loc"],
        out_keys=["loc", "scale"],
    )
    return ProbabilisticActor(
        TensorDictSequential(loc, scale),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TruncatedNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0, "tanh_loc": False},
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


def make_critic(
    input_dim: int, hidden: Sequence[int] = (256, 256), *, state_key: str = "state"
) -> ValueOperator:
    """Value network V(state) on the privileged state (Tanh MLP)."""
    net = MLP(
        in_features=int(input_dim),
        out_features=1,
        num_cells=[int(h) for h in hidden],
        activation_class=nn.Tanh,
    )
    return ValueOperator(net, in_keys=[state_key])


def make_ppo_modules(
    controller: nn.Module,
    action_dim: int,
    state_dim: int,
    *,
    critic_hidden: Sequence[int] = (256, 256),
    gamma: float = 0.99,
    lmbda: float = 0.95,
    clip_epsilon: float = 0.2,
    entropy_coeff: float = 1e-3,
    critic_coeff: float = 0.5,
    init_scale: float = 0.3,
    normalize_advantage: bool = True,
    action_spec=None,
    image_key: str = "image",
    state_key: str = "state",
) -> PPOModules:
    """Actor, critic, `ClipPPOLoss` and `GAE` wired for spvt-rl's envs (keys image/state)."""
    actor = make_actor(
        controller, action_dim, image_key=image_key, init_scale=init_scale, action_spec=action_spec
    )
    critic = make_critic(state_dim, critic_hidden, state_key=state_key)
    loss = ClipPPOLoss(
        actor_network=actor,
        critic_network=critic,
        clip_epsilon=clip_epsilon,
        entropy_bonus=entropy_coeff > 0,
        entropy_coeff=entropy_coeff if entropy_coeff > 0 else None,
        critic_coeff=critic_coeff,
        loss_critic_type="smooth_l1",
        normalize_advantage=normalize_advantage,
    )
    advantage = GAE(gamma=gamma, lmbda=lmbda, value_network=critic, average_gae=False)
    return PPOModules(controller, actor, critic, loss, advantage)


def ppo_modules_for(
    controller: nn.Module, action_dim: int, state_dim: int, settings: Any
) -> PPOModules:
    """`make_ppo_modules` with a trainer's settings: any object with `PPOObjectiveSettings`'
    critic_hidden, gamma, gae_lambda, clip_epsilon, entropy_coeff and critic_coeff, plus
    init_scale (the anchor's PPO, PPO + safety and RESPO)."""
    s = settings
    return make_ppo_modules(
        controller, action_dim, state_dim, critic_hidden=s.critic_hidden, gamma=s.gamma,
        lmbda=s.gae_lambda, clip_epsilon=s.clip_epsilon, entropy_coeff=s.entropy_coeff,
        critic_coeff=s.critic_coeff, init_scale=s.init_scale,
    )  # fmt: skip


def make_collector(
    env: EnvBase,
    actor: nn.Module,
    frames_per_batch: int,
    total_frames: int,
    *,
    device: str | torch.device = "cpu",
) -> Collector:
    """A TorchRL `Collector` drawing stochastic actions from `actor` (exploration on)."""
    return Collector(
        env,
        actor,
        frames_per_batch=int(frames_per_batch),
        total_frames=int(total_frames),
        device=device,
        exploration_type=InteractionType.RANDOM,
        auto_register_policy_transforms=False,  # the actor is stateless (no InitTracker needed)
    )


def actor_critic_adam(
    loss: nn.Module, actor: nn.Module, *, actor_lr: float, lr: float
) -> torch.optim.Adam:
    """Adam over a loss module's parameters with the actor's at `actor_lr` and the rest (fresh
    critics, temperature, ...) at `lr`: an actor that starts from the anchor moves slower."""
    actor_ids = {id(p) for p in actor.parameters()}
    params = list(loss.parameters())
    return torch.optim.Adam(
        [
            {"params": [p for p in params if id(p) in actor_ids], "lr": float(actor_lr)},
            {"params": [p for p in params if id(p) not in actor_ids]},
        ],
        lr=float(lr),
    )


def loss_total(losses: TensorDictBase) -> Tensor:
    """Sum of every `loss_*` entry of a loss module's output (the TorchRL convention)."""
    return sum(v for k, v in losses.items() if isinstance(k, str) and k.startswith("loss_"))


def ppo_update(
    batch: TensorDictBase,
    modules: PPOModules,
    optimizer: torch.optim.Optimizer,
    *,
    epochs: int,
    minibatch_size: int,
    max_grad_norm: float = 0.5,
    generator: torch.Generator | None = None,
    extra_loss: Callable[[TensorDictBase], TensorDictBase | Tensor] | None = None,
) -> dict[str, float]:
    """GAE on a collected batch, then `epochs` passes of minibatch PPO steps.

    `extra_loss(minibatch)` (optional) returns a tensor or a TensorDict of `loss_*` entries that
    is added to the PPO loss before the single backward/optimiser step (e.g. a SafetyLoss).
    Returns the mean of each loss term over all minibatch steps.
    """
    with torch.no_grad():
        modules.advantage(batch)
    flat = batch.reshape(-1)
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(flat.numel()),
        sampler=SamplerWithoutReplacement(drop_last=False),
        batch_size=int(minibatch_size),
        generator=generator,
    )
    buffer.extend(flat)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    sums: dict[str, float] = {}
    steps = 0
    n_minibatches = math.ceil(flat.numel() / minibatch_size)
    for _ in range(int(epochs)):
        for _ in range(n_minibatches):
            mb = buffer.sample()
            losses = modules.loss(mb)
            total = loss_total(losses)
            terms = {k: float(v.detach()) for k, v in losses.items() if k.startswith("loss_")}
            if extra_loss is not None:
                extra = extra_loss(mb)
                if isinstance(extra, TensorDictBase):
                    total = total + loss_total(extra)
                    terms.update(
                        {k: float(v.detach()) for k, v in extra.items() if k.startswith("loss_")}
                    )
                else:
                    total = total + extra
                    terms["loss_extra"] = float(extra.detach())
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            if max_grad_norm and max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            optimizer.step()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            steps += 1
    return {k: v / max(1, steps) for k, v in sums.items()}
