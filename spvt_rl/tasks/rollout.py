"""Closed-loop rollouts of deterministic controllers in the task's TorchRL env.

One function serves the anchor summaries, `python -m spvt_rl.evaluate` and the pipeline: it
runs E episodes in parallel from given (or sampled) initial states and records every state, so
returns, violations and trajectory plots all come from the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.envs.utils import step_mdp

from spvt_rl.tasks.base import Task
from spvt_rl.tasks.env import SPVTEnv


@dataclass
class Rollouts:
    """E episodes of at most T steps.

    `states` [E, T+1, state_dim] (NaN once an episode has ended), `rewards` [E, T] (0 after the
    end), `alive` [E, T] (step t was taken), `violated` [E] (the episode ended by leaving the
    safe set rather than by truncation).
    """

    states: Tensor
    rewards: Tensor
    alive: Tensor
    violated: Tensor

    @property
    def returns(self) -> Tensor:
        """Undiscounted return per episode [E]."""
        return self.rewards.sum(dim=1)

    @property
    def lengths(self) -> Tensor:
        """Steps taken per episode [E]."""
        return self.alive.sum(dim=1)


@torch.no_grad()
def rollout(
    task: Task,
    controller: nn.Module,
    *,
    episodes: int,
    steps: int,
    initial_states: Tensor | None = None,
    seed: int = 0,
    obs: str = "camera",
    generator: nn.Module | None = None,
    device: str | torch.device = "cpu",
) -> Rollouts:
    """Run the deterministic `controller` for `episodes` parallel episodes of up to `steps`.

    With `initial_states` [episodes, state_dim] every controller can be compared from the same
    starts; the env's seed fixes the camera's omega draws, so two controllers evaluated with the
    same seed and states see the same environment variation at the start.
    """
    if initial_states is not None and tuple(initial_states.shape) != (episodes, task.state_dim):
        raise ValueError(
            f"initial_states must be [{episodes}, {task.state_dim}], got "
            f"{tuple(initial_states.shape)}"
        )
    env = SPVTEnv(
        task,
        obs=obs,
        generator=generator,
        batch_size=episodes,
        episode_length=steps,
        seed=seed,
        device=device,
    )
    was_training = controller.training
    controller.eval()
    policy = TensorDictModule(controller, in_keys=["image"], out_keys=["action"])
    try:
        if initial_states is None:
            td = env.reset()
        else:
            start = env.reset().set("state", initial_states.to(env.device, torch.float32))
            td = env.reset(start, set_state=True)
        states = torch.full((episodes, steps + 1, task.state_dim), float("nan"))
        rewards = torch.zeros(episodes, steps, dtype=torch.float64)
        alive_steps = torch.zeros(episodes, steps, dtype=torch.bool)
        violated = torch.zeros(episodes, dtype=torch.bool)
        alive = torch.ones(episodes, dtype=torch.bool)
        states[:, 0] = td["state"].cpu()
        for t in range(steps):
            td = env.step(policy(td))
            nxt = td["next"]
            alive_steps[:, t] = alive
            rewards[:, t] = torch.where(alive, nxt["reward"].reshape(-1).double().cpu(), 0.0)
            states[alive, t + 1] = nxt["state"].cpu()[alive]
            violated |= alive & nxt["terminated"].reshape(-1).cpu()
            alive &= ~nxt["done"].reshape(-1).cpu()
            if not alive.any():
                break
            td = step_mdp(td)
    finally:
        env.close()
        controller.train(was_training)
    return Rollouts(states, rewards, alive_steps, violated)
