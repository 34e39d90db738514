"""Closed-loop rollouts of deterministic controllers in the task's TorchRL env.

`rollout` (and `evaluate_controllers`, every controller from the same starts) serves
`python -m spvt_rl.evaluate` and the pipeline: it runs E episodes in parallel
from given (or sampled) initial states and records every state, so returns, violations and
trajectory plots all come from the same numbers. `closed_loop_rollout` is the anchor artifact's
summary (reward, length and safety per episode).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from spvt_rl.runtime import make_generator
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.env import make_task_env

OBS_MODES = ("camera", "generator")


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
    env = make_task_env(
        task, episodes, obs=obs, generator=generator, seed=seed, device=device, max_steps=steps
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


@torch.no_grad()
def closed_loop_rollout(
    task: Task,
    controller: nn.Module,
    *,
    episodes: int = 20,
    steps: int = 200,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> list[dict[str, float]]:
    """Run `episodes` true-camera episodes (in parallel) with the deterministic controller.

    Each episode counts until its first termination or `steps` steps. Per episode: reward sum,
    length, whether it stayed safe throughout, and the final safety score.
    """
    env = make_task_env(task, episodes, obs="camera", seed=seed, device=device, max_steps=steps)
    controller.eval()
    policy = TensorDictModule(controller, in_keys=["image"], out_keys=["action"])
    td = env.reset()
    alive = torch.ones(episodes, dtype=torch.bool)
    reward = torch.zeros(episodes, dtype=torch.float64)
    length = torch.zeros(episodes, dtype=torch.long)
    terminated_any = torch.zeros(episodes, dtype=torch.bool)
    for _ in range(steps):
        td = policy(td)
        td = env.step(td)
        nxt = td["next"]
        r = nxt["reward"].reshape(episodes).double().cpu()
        reward += torch.where(alive, r, torch.zeros_like(r))
        length += alive.long()
        term = nxt["terminated"].reshape(episodes).cpu()
        done = nxt["done"].reshape(episodes).cpu()
        terminated_any |= alive & term
        alive &= ~done
        if not alive.any():
            break
        td = step_mdp(td)
    env.close()
    return [
        {
            "episode": i,
            "reward": float(reward[i]),
            "length": int(length[i]),
            "stayed_safe": bool(not terminated_any[i]),
        }
        for i in range(episodes)
    ]


def has_camera(task: Task) -> bool:
    """Whether the task ships a true camera (carla_ref, for one, does not)."""
    return type(task).make_camera is not Task.make_camera


def evaluation_states(task: Task, episodes: int, seed: int) -> torch.Tensor:
    """The seeded initial states every controller starts from."""
    return task.sample_initial_states(episodes, make_generator(seed))


def evaluate_controllers(
    task: Task,
    controllers: Mapping[str, nn.Module],
    *,
    episodes: int = 100,
    steps: int = 200,
    seed: int = 0,
    obs: str = "camera",
    generator: nn.Module | None = None,
    device: str | torch.device = "cpu",
    progress: bool = True,
) -> dict[str, Rollouts]:
    """Roll out every controller from the same initial states with the same env seed."""
    if obs not in OBS_MODES:
        raise ValueError(f"evaluate.obs must be one of {OBS_MODES}, got {obs!r}")
    if obs == "camera" and not has_camera(task):
        raise ValueError(
            f"task {task.name!r} has no true camera to evaluate on; use evaluate.obs=generator "
            "(closed loop on the generator's images) or a task with a built-in camera"
        )
    if not controllers:
        raise ValueError("evaluate needs at least one controller")
    states = evaluation_states(task, episodes, seed)
    results: dict[str, Rollouts] = {}
    for name, controller in tqdm(controllers.items(), desc="evaluate", disable=not progress):
        results[name] = rollout(
            task,
            controller,
            episodes=episodes,
            steps=steps,
            initial_states=states,
            seed=seed,
            obs=obs,
            generator=generator,
            device=device,
        )
    return results
