"""The performance-preserving loss L_perf for supervised SPVT (path following).

MSE between the controller's output on a generated image g(z, condition(s)), z drawn fresh from
the latent box, and the target: the task's expert output for s (default) or the anchor
controller's output on the same image (`target="anchor"`). The generator is frozen.

When the input TensorDict carries an `image` for each state (e.g. true camera images of a
dataset, `loss.perf_images=dataset`), the loss uses those images instead of generating any: the
paper's "l2 loss between predictions and ground truth" on real data.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from spvt_rl.objectives.safety import check_eval_batchnorm, frozen_copy, read_states
from spvt_rl.tasks.base import Task

TARGETS = ("expert", "anchor")


class ImitationLoss(LossModule):
    """`loss_perf` = weight x MSE(controller(g(z, c(s))), target(s)); `perf_mse` unweighted.

    Args:
        generator: image generator (a frozen copy is kept).
        controller: the controller being trained.
        task: the task (condition, latent box, expert).
        target: "expert" (`task.expert_output`) or "anchor" (needs `anchor`).
        anchor: the anchor controller (a frozen copy is kept) for `target="anchor"`.
        weight: factor on `loss_perf` (lambda_1).
        generator_rng: torch.Generator for the latent draws (reproducible runs).
    """

    @dataclass
    class _AcceptedKeys:
        """`state` [B, state_dim] is read; a present `target` [B, action_dim] is used as is,
        and a present `image` [B, C, H, W] replaces the generated image."""

        state: NestedKey = "state"
        target: NestedKey = "target_output"
        image: NestedKey = "image"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        generator: nn.Module,
        controller: nn.Module,
        task: Task,
        *,
        target: str = "expert",
        anchor: nn.Module | None = None,
        weight: float = 1.0,
        generator_rng: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if target not in TARGETS:
            raise ValueError(f"imitation target must be one of {TARGETS}, got {target!r}")
        if target == "anchor" and anchor is None:
            raise ValueError("imitation target 'anchor' needs the anchor controller")
        self.generator = frozen_copy(generator)
        self.anchor = frozen_copy(anchor) if anchor is not None else None
        self.controller = controller
        self.task = task
        self.target = target
        self.weight = float(weight)
        self.generator_rng = generator_rng

    @property
    def functional(self) -> bool:
        return False

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.state]

    @property
    def out_keys(self) -> list[NestedKey]:
        return ["loss_perf", "perf_mse"]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: key changes need no forwarding."""

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        states = read_states(tensordict, self.tensor_keys.state, self.task, "ImitationLoss")
        check_eval_batchnorm(self.controller, "the controller")
        image = tensordict.get(self.tensor_keys.image, None)
        if image is None:
            z = self.task.sample_latent(
                states.shape[0], self.generator_rng, device=states.device, dtype=states.dtype
            )
            with torch.no_grad():
                image = self.generator(z, self.task.condition(states))
        elif image.shape[0] != states.shape[0] or not torch.isfinite(image).all():
            raise ValueError(
                f"{self.tensor_keys.image!r} must hold one finite image per state, got "
                f"{tuple(image.shape)} for {states.shape[0]} states"
            )
        output = self.controller(image)
        target = tensordict.get(self.tensor_keys.target, None)
        if target is None:
            with torch.no_grad():
                if self.target == "expert":
                    target = self.task.expert_output(states)
                else:
                    target = self.anchor(image)
        if target.shape != output.shape:
            raise ValueError(
                f"imitation target has shape {tuple(target.shape)}, the controller output "
                f"{tuple(output.shape)}"
            )
        mse = torch.mean((output - target.to(output.dtype)) ** 2)
        return TensorDict({"loss_perf": self.weight * mse, "perf_mse": mse.detach()}, batch_size=[])
