"""Quick checks of a controller on generator images: imitation error and the closed loop
under g, reported beside the SPV figures of a training run; and the error a trainer raises when
it cannot train on a task at all."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from spvt_rl.runtime import make_generator
from spvt_rl.tasks.base import Task


class TrainingInfeasible(RuntimeError):
    """A trainer that cannot run on this task (e.g. VSRL on inputs it cannot verify); the
    comparison records the reason instead of a result."""


def imitation_error(
    task: Task, generator: nn.Module, controller: nn.Module, states: Tensor, seed: int
) -> float | None:
    """MSE of controller(g(z, s)) against the expert output (None: the task has no expert)."""
    try:
        target = task.expert_output(states)
    except NotImplementedError:
        return None
    z = task.sample_latent(states.shape[0], make_generator(seed), dtype=states.dtype)
    with torch.no_grad():
        out = controller.eval()(generator.eval()(z, task.condition(states)))
    return float(torch.mean((out - target) ** 2))


def generator_reward(
    task: Task, generator: nn.Module, controller: nn.Module, states: Tensor, steps: int, seed: int
) -> dict[str, float]:
    """Closed loop under g (fresh z each step): mean episode reward and share kept safe."""
    g = make_generator(seed)
    s = states
    total = torch.zeros(states.shape[0], dtype=states.dtype)
    safe = task.is_safe(s)
    with torch.no_grad():
        for _ in range(int(steps)):
            z = task.sample_latent(s.shape[0], g, dtype=s.dtype)
            a = controller(generator(z, task.condition(s)))
            nxt = task.step(s, a)
            total += task.reward(s, a, nxt).to(total.dtype) * safe
            safe = safe & task.is_safe(nxt)
            s = nxt
    return {"mean_episode_reward": float(total.mean()), "safe_episodes": float(safe.float().mean())}
