"""The generator observation mode as a TorchRL transform over the chain's generator module.

`GeneratorObservation(generator_module(g, task.condition), task)` reads each frame's "state"
and writes "image" = g(z, condition(state)) with a fresh z ~ U(latent box) per env and frame,
clamped to the image range [-1, 1]. Appended to an `SPVTEnv(obs="state")` it makes the env whose
observations come from g instead of the true camera (`make_task_env(obs="generator")`), with the
same module that the safety loss and the bound modules read, so a user who swaps the generator
swaps it everywhere at once.

The transform keeps the last image of every env: a partial reset (`"_reset"` mask) draws new
images only for the envs it restarts, like the camera mode. Latents come from the `rng` it is
given (`make_task_env` passes the env's own seeded generator, so one seed fixes states and
latents alike).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from spvt_rl.tasks.base import Task


class GeneratorObservation(Transform):
    """Env transform: "image" from a `("state", "latent") -> "image"` generator module."""

    def __init__(
        self,
        generator: TensorDictModule,
        task: Task,
        *,
        rng: torch.Generator | None = None,
    ) -> None:
        if not isinstance(generator, TensorDictModule) or len(generator.in_keys) != 2:
            raise TypeError(
                "GeneratorObservation needs the chain's generator module, "
                "spvt_rl.models.chain.generator_module(g, task.condition): "
                f"a TensorDictModule (state, latent) -> image, got {type(generator).__name__}"
            )
        state_key, latent_key = generator.in_keys
        image_key = generator.out_keys[0]
        super().__init__(in_keys=[state_key], out_keys=[image_key])
        self.generator = generator.eval()
        self.task = task
        self.latent_key = latent_key
        self.rng = rng if rng is not None else torch.Generator().manual_seed(0)
        self._image: Tensor | None = None
        self._check_generator()

    def _check_generator(self) -> None:
        """Fail at construction, naming the shapes the task expects, on a generator that does
        not fit."""
        task = self.task
        probe = TensorDict(
            {
                self.in_keys[0]: task.sample_initial_states(1, torch.Generator().manual_seed(0)),
                self.latent_key: torch.zeros(1, task.latent_dim),
            },
            batch_size=[1],
        )
        device = next(self.generator.parameters(), torch.empty(0)).device
        try:
            with torch.no_grad():
                out = self.generator(probe.to(device)).get(self.out_keys[0])
        except Exception as err:  # any failure: re-raised with the expected shapes
            raise ValueError(
                f"generator does not accept z [1, {task.latent_dim}] and condition "
                f"[1, {task.condition_dim}] of task {task.name!r}: {err}"
            ) from err
        if tuple(out.shape[1:]) != tuple(task.image_shape):
            raise ValueError(
                f"generator makes images {tuple(out.shape[1:])}, task {task.name!r} needs "
                f"{tuple(task.image_shape)}"
            )

    # ---- images ------------------------------------------------------------------------------
    @torch.no_grad()
    def images(self, states: Tensor) -> Tensor:
        """g(z, condition(s)) for states [B, state_dim], one fresh latent per row."""
        z = self.task.sample_latent(len(states), generator=self.rng, device=states.device)
        td = TensorDict({self.in_keys[0]: states, self.latent_key: z}, batch_size=[len(states)])
        image = self.generator(td).get(self.out_keys[0])
        return image.clamp(-1.0, 1.0).to(torch.float32)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        image = self.images(next_tensordict.get(self.in_keys[0]))
        return next_tensordict.set(self.out_keys[0], image)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict = self._call(next_tensordict)
        self._image = next_tensordict.get(self.out_keys[0]).clone()
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        states = tensordict_reset.get(self.in_keys[0])
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if self._image is None or mask is None or self._image.shape[0] != states.shape[0]:
            self._image = self.images(states)
        else:
            rows = mask.reshape(states.shape[0]).to(torch.bool).nonzero().flatten()
            if len(rows) > 0:
                self._image[rows] = self.images(states[rows])
        return tensordict_reset.set(self.out_keys[0], self._image.clone())

    # ---- specs -------------------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, *self.task.image_shape)
        observation_spec[self.out_keys[0]] = Bounded(
            -1.0, 1.0, shape=shape, dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec
