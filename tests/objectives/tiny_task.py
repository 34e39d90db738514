"""A small but real path-following task with tiny networks, for fast loss/trainer tests."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from spvt_rl.dynamics.bicycle import PathFollowingBicycle
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.tasks.base import Task


class TinyLaneTask(Task):
    """(d, psi) bicycle (fast: the controller matters within a few steps), 4x4 images, safe while |d| < 0.8 m; expert = a P-law."""

    name = "tiny_lane"
    state_names = ("d", "psi")
    condition_dim = 2
    image_shape = (1, 4, 4)
    action_dim = 1
    latent_dim = 3
    latent_bound = 1.0

    def __init__(self) -> None:
        self.dynamics = PathFollowingBicycle(speed=10.0, wheelbase=2.5, dt=0.1)
        self.safety_beta = torch.tensor([0.8])
        self.max_steer = math.radians(30.0)

    def sample_initial_states(self, n: int, generator: torch.Generator) -> Tensor:
        u = torch.rand(n, 2, generator=generator)
        return (2 * u - 1) * torch.tensor([0.6, 0.12])

    def condition(self, s: Tensor) -> Tensor:
        return s

    def condition_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return lo, hi

    def output_to_action(self, a: Tensor) -> Tensor:
        return a * self.max_steer

    def action_to_output(self, u: Tensor) -> Tensor:
        return torch.clamp(u / self.max_steer, -1, 1)

    def expert_output(self, s: Tensor) -> Tensor:
        phi = torch.clamp(-0.17 * s[:, :1] - 3.0 * s[:, 1:2], -self.max_steer, self.max_steer)
        return self.action_to_output(phi)

    def is_safe(self, s: Tensor) -> Tensor:
        return s[:, 0].abs() < 0.8

    def box_is_safe(self, lo: Tensor, hi: Tensor) -> Tensor:
        return (lo[:, 0] > -0.8) & (hi[:, 0] < 0.8)

    def safety_score(self, s: Tensor) -> Tensor:
        return s[:, :1]

    def safety_score_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return lo[:, :1], hi[:, :1]

    def reward(self, s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        return 1 - torch.clamp(s_next[:, 0].abs() / 0.8, max=1)


def tiny_models(seed: int = 0) -> tuple[MLPGenerator, MLPController]:
    """A random generator (depends on the state) and controller, both in eval mode."""
    torch.manual_seed(seed)
    gen = MLPGenerator(3, 2, (1, 4, 4), hidden=(16, 16), condition_scale=(2.0, 5.0))
    ctrl = MLPController((1, 4, 4), 1, hidden=(16, 8))
    return gen.eval(), ctrl.eval()
