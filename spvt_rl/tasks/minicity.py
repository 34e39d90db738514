"""Mini-city task (F1Tenth in a miniature city stand-in): a 1:10 car on a printed road mat.

State (d [m], psi [rad]) with the lane task's ranges (d in [-0.8, 0.8] m, psi in [-0.15, 0.15]
rad, safe while |d| < 1.0 m), so generators and anchors can be fine-tuned from the lane task as
in the paper. Those ranges are full-scale metres (the mat's lanes are 2.4 m wide), so the
vehicle is stated in the same units: geometric scaling keeps dt and the angles, and the 1:10
car (0.5 m/s, wheelbase 0.25 m) on a 1:10 mat moves like a 5 m/s car with a 2.5 m wheelbase on
this one. dt 0.05 s, steering +-0.4 rad (F1Tenth).
Expert: phi = -(0.8 d + 0.8 psi) [rad], clipped, which keeps the car in its lane from the whole
initial range (tested). Default data set: 400 images (the paper's hand-labelled set). Camera:
`scenes.minicity`, 8x16 gray.

`condition_pad` appends that many zero dims to the generator condition, e.g. 4 to match a lane
generator's (d, psi, town one-hot) input for fine-tuning.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from spvt_rl.tasks.path_following import PathFollowingTask, PathParams
from spvt_rl.tasks.scenes.minicity import MiniCityScene


class MiniCityTask(PathFollowingTask):
    name = "minicity"

    # speed, wheelbase, dt, max_steer, d_range, psi_range, beta, expert_gains
    defaults = PathParams(5.0, 2.5, 0.05, 0.4, (-0.8, 0.8), (-0.15, 0.15), 1.0, (0.8, 0.8))

    def __init__(self, condition_pad: int = 0, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if condition_pad < 0:
            raise ValueError(f"condition_pad must be >= 0, got {condition_pad}")
        self.condition_pad = int(condition_pad)
        self.condition_dim = self.state_dim + self.condition_pad

    def condition(self, s: Tensor) -> Tensor:
        if not self.condition_pad:
            return s
        return torch.cat([s, s.new_zeros(s.shape[0], self.condition_pad)], dim=1)

    def condition_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return self.condition(lo), self.condition(hi)

    def build_scenes(self) -> list:
        return [MiniCityScene()]
