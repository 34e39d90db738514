"""The VSRL baseline (Wu, Huang, Vorobeychik 2024, "Verified safe reinforcement learning for
neural network dynamic models"): training with incremental, differentiable K-step verification
of the controller over its *complete input region*.

VSRL's controllers read the state, so its verifier bounds them over a state region. An image
controller's input region, without a model of the camera, is every image: the box
[-1, 1]^(C H W). This trainer is SPVT's supervised loop (L_perf, adaptive states, the horizon
curriculum as the incremental schedule) with the safety loss bounding the controller over that
box at every step (`spvt_rl.models.whole_input.WholeInputImage` in place of the generator), so
its reach sets depend on the state only through the dynamics. Where the input has more than
`trainer.max_input_dim` dimensions (the drone's 64 x 64 images) the bound is not computable in
reasonable time and memory, and the trainer stops with `TrainingInfeasible`, as the paper
reports for the drone. Differences from the original: the performance term is SPVT's L_perf
(imitation of the anchor) instead of an RL return, and the verifier is our CROWN.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

from spvt_rl.models.whole_input import WholeInputImage
from spvt_rl.objectives import SafetyLoss
from spvt_rl.tasks.base import Task
from spvt_rl.trainers.checks import TrainingInfeasible
from spvt_rl.trainers.supervised import SupervisedSPVT


def whole_input_task(task: Task) -> Task:
    """A copy of `task` whose latent box is [-1, 1]^(C H W) (the controller's whole input)."""
    out = copy.copy(task)
    out.latent_dim = math.prod(task.image_shape)
    out.latent_bound = 1.0
    return out


def check_whole_input(task: Task, max_input_dim: int) -> None:
    """Raise `TrainingInfeasible` when the controller's input has more than `max_input_dim`
    dimensions (see the module docstring)."""
    input_dim = math.prod(task.image_shape)
    if input_dim > int(max_input_dim):
        raise TrainingInfeasible(
            f"VSRL verifies the controller over its complete input space, here "
            f"[-1, 1]^{input_dim} (images {tuple(task.image_shape)}), more than "
            f"trainer.max_input_dim = {max_input_dim} dimensions: the bound through the "
            "controller is not computable at this size (the paper reports VSRL failing on "
            "the drone for the same reason)"
        )


class VSRLTrainer(SupervisedSPVT):
    """SPVT's loop with the safety loss over the controller's complete input region."""

    CHECKPOINT_KIND = "vsrl"
    CHECKPOINT_WHAT = "a VSRL checkpoint"

    def __init__(self, task: Task, *args: Any, max_input_dim: int, **kwargs: Any) -> None:
        """`SupervisedSPVT`'s arguments, plus the largest image size (pixels) that VSRL may
        verify as one whole input box (`check_whole_input`)."""
        check_whole_input(task, max_input_dim)
        super().__init__(task, *args, **kwargs)
        s = self.settings
        self.whole_task = whole_input_task(task)
        # over the whole input the box starts saturated: its gradient is the signal
        self.safety = SafetyLoss.from_settings(
            WholeInputImage(task.image_shape), self.controller, self.whole_task,
            dataclasses.replace(s, image_eps=0.0, skip_saturated=False),
            horizon=self.curriculum.k_at(0), bound_options=kwargs.get("bound_options"),
        )  # fmt: skip

    def describe(self) -> str:
        return f"VSRL (whole input region [-1, 1]^{self.whole_task.latent_dim}): " + (
            super().describe()
        )
