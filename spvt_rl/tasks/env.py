"""One TorchRL environment for every task: `make_task_env(task, n, obs="camera" | "generator")`.

`SPVTEnv` is batched (`batch_size=[N]`): N vehicles step together. Each step applies `Task.step`
to the controller output ("action" in [-1, 1]^action_dim, clipped to that box like an actuator),
computes `Task.reward`, terminates an env whose next state is unsafe (`Task.is_safe`) and
truncates it after `episode_length` steps. Observations:

* "image" [N, 1, H, W] in [-1, 1]: from the task's true camera h(s, omega) (`obs="camera"`; one
  omega per episode, advanced along the trajectory, fresh sensor noise every frame). With
  `obs="state"` the env has no image; `make_task_env(obs="generator")` appends the
  `GeneratorObservation` transform, which writes g(z, condition(s)) with a fresh z ~ U(latent
  box) every frame through the chain's `spvt_rl.models.chain.generator_module`;
* "state" [N, state_dim]: the true state (SI units) for logging and for the safety loss; a
  controller must not read it. It is also the env's state spec: `reset(td, set_state=True)`
  starts from the states in td["state"] (through a `TransformedEnv` too).

Resets are per env (`"_reset"` masks), the initial states come from `Task.sample_initial_states`
unless set_state passes them in. The env is stateful (it keeps the states, omegas and step
counts); every random draw comes from its seeded `torch.Generator` (`env.rng`, reseeded in place
by `set_seed`, so the generator transform that shares it follows).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from spvt_rl.models.chain import generator_module
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.generator_obs import GeneratorObservation

OBS_MODES = ("camera", "state")  # the env's own; make_task_env adds "generator"


class SPVTEnv(EnvBase):
    """Batched closed loop of a task's dynamics, observing the true camera or the state only."""

    batch_locked = True
    _supports_set_state = True

    def __init__(
        self,
        task: Task,
        obs: str = "camera",
        batch_size: Sequence[int] | int = (1,),
        episode_length: int | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
        camera_options: dict | None = None,
    ) -> None:
        if obs not in OBS_MODES:
            hint = (
                " (generator images: make_task_env(obs='generator'))" if obs == "generator" else ""
            )
            raise ValueError(f"obs must be one of {OBS_MODES}, got {obs!r}{hint}")
        size = torch.Size([batch_size] if isinstance(batch_size, int) else batch_size)
        if len(size) != 1 or size[0] < 1:
            raise ValueError(f"SPVTEnv needs a batch size [N] with N >= 1, got {list(size)}")
        super().__init__(device=device, batch_size=size)
        self.task = task
        self.obs_mode = obs
        self.episode_length = int(episode_length or task.episode_length)
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        self.num_envs = int(size[0])
        self.camera = task.make_camera(**(camera_options or {})) if obs == "camera" else None
        self._make_specs()
        self._state = torch.zeros(self.num_envs, task.state_dim, device=self.device)
        self._steps = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        # the camera's last frames (the state-only env has none)
        self._image = (
            torch.zeros(self.num_envs, *task.image_shape, device=self.device)
            if self.camera is not None
            else None
        )
        self._omega = None
        self.rng = torch.Generator()
        self.set_seed(seed)

    # ---- specs ---------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        n, task = self.num_envs, self.task
        state = Unbounded(shape=(n, task.state_dim), dtype=torch.float32)
        observations = {"state": state}
        if self.camera is not None:
            observations["image"] = Bounded(
                -1.0, 1.0, shape=(n, *task.image_shape), dtype=torch.float32
            )
        self.observation_spec = Composite(observations, shape=(n,))
        self.state_spec = Composite(state=state.clone(), shape=(n,))  # set_state's input
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, task.action_dim), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(n, 1), dtype=torch.bool),
            shape=(n,),
        )

    # ---- seeding ---------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        # in place, so a transform that shares the stream follows
        self.rng.manual_seed(int(seed if seed is not None else 0))

    # ---- observations ------------------------------------------------------------------------------
    def _observe(self, states: torch.Tensor, rows: torch.Tensor) -> None:
        """Render the true camera's images for the envs `rows` (long indices) at states."""
        if self.camera is None:
            return
        omega = self._omega[rows.cpu()].clone()
        omega["noise_seed"] = torch.randint(0, 2**62, (len(rows),), generator=self.rng)
        self._image[rows] = self.camera.render(states, omega=omega).to(self.device)

    def _output(self, done: torch.Tensor, terminated: torch.Tensor, truncated: torch.Tensor):
        out = {
            "state": self._state.clone().to(torch.float32),
            "done": done,
            "terminated": terminated,
            "truncated": truncated,
        }
        if self.camera is not None:
            out["image"] = self._image.clone()
        return out

    # ---- reset and step -------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        mask = None
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(n).to(torch.bool)
        rows = torch.arange(n, device=self.device) if mask is None else mask.nonzero().flatten()
        if len(rows) > 0:
            if kwargs.get("set_state") and tensordict is not None and "state" in tensordict:
                given = tensordict.get("state").to(self.device, torch.float32)
                if given.shape != (n, self.task.state_dim) or bool(given.isnan().any()):
                    raise ValueError(
                        f"set_state needs finite states [{n}, {self.task.state_dim}], got "
                        f"{tuple(given.shape)}"
                    )
                states = given[rows]
            else:
                states = self.task.sample_initial_states(len(rows), self.rng).to(self.device)
            self._state[rows] = states.to(self._state.dtype)
            self._steps[rows] = 0
            if self.camera is not None:
                omega = self.camera.sample_omega(len(rows), self.rng)
                if self._omega is None:
                    self._omega = omega[torch.zeros(n, dtype=torch.long)].clone()
                self._omega[rows.cpu()] = omega
            self._observe(self._state[rows], rows)
        false = torch.zeros(n, 1, dtype=torch.bool, device=self.device)
        return TensorDict(self._output(false, false.clone(), false.clone()), batch_size=[n])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").to(self.device, torch.float32)
        if action.shape != (self.num_envs, self.task.action_dim):
            raise ValueError(
                f"action must be [{self.num_envs}, {self.task.action_dim}], got "
                f"{tuple(action.shape)}"
            )
        if bool(action.isnan().any()):
            raise ValueError("action contains NaN")
        action = action.clamp(-1.0, 1.0)
        s = self._state
        s_next = self.task.step(s, action)
        reward = self.task.reward(s, action, s_next).to(torch.float32).reshape(-1, 1)
        terminated = (~self.task.is_safe(s_next)).reshape(-1, 1)
        self._steps += 1
        truncated = (self._steps >= self.episode_length).reshape(-1, 1) & ~terminated
        if self.camera is not None:
            self._omega = self.camera.advance_omega(self._omega, s, s_next)
        self._state = s_next.detach()
        rows = torch.arange(self.num_envs, device=self.device)
        self._observe(self._state, rows)
        out = self._output(terminated | truncated, terminated, truncated)
        out["reward"] = reward
        return TensorDict(out, batch_size=[self.num_envs])

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self.camera is not None:
            self.camera.close()
        super().close(raise_if_closed=raise_if_closed)


def make_task_env(
    task: Task,
    num_envs: int,
    *,
    obs: str = "camera",
    generator: nn.Module | None = None,
    seed: int = 0,
    device: str | torch.device = "cpu",
    max_steps: int | None = None,
) -> EnvBase:
    """The task's batched TorchRL env: `num_envs` copies observing `obs`.

    "camera": the true camera h(s, omega); "state": the state only; "generator": images from the
    generator g(z, condition(s)), a `TransformedEnv` whose `GeneratorObservation` draws its
    latents from the env's own seeded stream.
    """
    if obs == "generator" and generator is None:
        raise ValueError('obs="generator" needs a generator module g(z, condition)')
    if obs != "generator" and generator is not None:
        raise ValueError(f'a generator is only used with obs="generator", got obs={obs!r}')
    env = SPVTEnv(
        task,
        obs="state" if obs == "generator" else obs,
        batch_size=int(num_envs),
        episode_length=max_steps,
        seed=int(seed),
        device=device,
    )
    if obs != "generator":
        return env
    module = generator_module(generator.to(env.device), task.condition)
    return TransformedEnv(env, GeneratorObservation(module, task, rng=env.rng))
