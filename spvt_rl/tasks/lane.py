"""Lane task (CARLA towns 1-4 stand-in): a car keeping its lane in one of four towns.

State (d [m], psi [rad], town_1, ..., town_4): the town is a one-hot *context* that the
dynamics carry unchanged, so it is part of the generator condition (like the paper's (x, y, z)
map coordinates, which tell the generator where the car is) while every state box keeps it
exact (lo = hi), which keeps verification sound and simple. Where the car is along its road is
part of omega (with the weather), so it needs no dynamics and no bounds.

Initial states and data: d in [-0.8, 0.8] m, psi in [-0.15, 0.15] rad, a town drawn uniformly
from `towns`; safe while |d| < 1.0 m. Car: 5 m/s, wheelbase 2.5 m, dt 0.05 s, steering +-30 deg.
Expert: phi = -(0.3 d + 1.5 psi) [rad] (closed loop s^2 + 3 s + 3: natural frequency 1.7 rad/s,
damping 0.87), which keeps the car in its lane from the whole initial range (tested).
Camera: `scenes.towns`, 8x16 gray.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from spvt_rl.tasks.path_following import PathFollowingTask, PathParams
from spvt_rl.tasks.scenes.towns import TOWNS, TownScene

N_TOWNS = len(TOWNS)


class LaneTask(PathFollowingTask):
    name = "lane"
    context_names = tuple(f"town_{k + 1}" for k in range(N_TOWNS))

    # speed, wheelbase, dt, max_steer, d_range, psi_range, beta, expert_gains
    defaults = PathParams(
        5.0, 2.5, 0.05, math.radians(30.0), (-0.8, 0.8), (-0.15, 0.15), 1.0, (0.3, 1.5)
    )

    def __init__(self, towns: Sequence[int] = (1, 2, 3, 4), **kwargs: Any) -> None:
        towns = [int(t) for t in towns]
        if not towns or any(not 1 <= t <= N_TOWNS for t in towns) or len(set(towns)) != len(towns):
            raise ValueError(f"towns must be distinct numbers in 1..{N_TOWNS}, got {towns}")
        self.towns = tuple(towns)
        super().__init__(**kwargs)

    def sample_context(self, n: int, generator: torch.Generator) -> Tensor:
        pick = torch.randint(0, len(self.towns), (n,), generator=generator)
        index = torch.tensor([t - 1 for t in self.towns])[pick]
        return torch.nn.functional.one_hot(index, N_TOWNS).to(torch.float32)

    def town_index(self, states: Tensor) -> Tensor:
        """0-based town of each state [B] (the context must be one-hot)."""
        ctx = states[:, 2 : 2 + N_TOWNS]
        if ctx.shape[1] != N_TOWNS:
            raise ValueError(f"lane states need {2 + N_TOWNS} columns, got {states.shape[1]}")
        one_hot = ((ctx == 0) | (ctx == 1)).all(dim=1) & (ctx.sum(dim=1) == 1)
        if not bool(one_hot.all()):
            bad = int((~one_hot).nonzero()[0, 0])
            raise ValueError(f"lane state {bad} has no one-hot town context: {ctx[bad].tolist()}")
        return ctx.argmax(dim=1)

    def check_states(self, states: Tensor) -> None:
        """Raise a ValueError unless every state has a one-hot town context."""
        self.town_index(states)

    def build_scenes(self) -> list:
        return [TownScene(k) for k in range(N_TOWNS)]

    def scene_of(self, states: Tensor) -> Tensor:
        return self.town_index(states)
