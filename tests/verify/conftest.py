"""A small self-contained lane task with random networks, so verification tests need no files."""

from __future__ import annotations

import math

import pytest
import torch

from spvt_rl.dynamics.bicycle import PathFollowingBicycle
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.tasks.base import Task


class ToyLaneTask(Task):
    """(d, psi) lane keeping, |d| < beta, steering a * max_steer; the expert is a P-law."""

    name = "toy_lane"
    state_names = ("d", "psi")
    condition_dim = 2
    image_shape = (1, 4, 4)
    action_dim = 1
    latent_dim = 3
    latent_bound = 0.5

    def __init__(self, beta: float = 0.8, max_steer: float = math.radians(30)) -> None:
        self.dynamics = PathFollowingBicycle(speed=5.0, wheelbase=2.5, dt=0.05)
        self.beta = beta
        self.safety_beta = torch.tensor([beta])
        self.max_steer = max_steer

    def sample_initial_states(self, n, generator):
        u = torch.rand(n, 2, generator=generator) * 2 - 1
        return u * torch.tensor([0.6, math.radians(7)])

    def condition(self, s):
        return s

    def condition_bounds(self, lo, hi):
        return lo, hi

    def output_to_action(self, a):
        return a * self.max_steer

    def action_to_output(self, u):
        return (u / self.max_steer).clamp(-1, 1)

    def is_safe(self, s):
        return s[:, 0].abs() < self.beta

    def box_is_safe(self, lo, hi):
        return (lo[:, 0] > -self.beta) & (hi[:, 0] < self.beta)

    def safety_score(self, s):
        return s[:, :1]

    def safety_score_bounds(self, lo, hi):
        return lo[:, :1], hi[:, :1]

    def reward(self, s, a, s_next):
        return 1 - (s_next[:, 0].abs() / self.beta).clamp(max=1)


def make_toy_models(seed: int = 0, dtype: torch.dtype = torch.float64):
    """A random generator and a BatchNorm controller whose output leans on the state."""
    torch.manual_seed(seed)
    gen = MLPGenerator(3, 2, (1, 4, 4), hidden=(16, 16), condition_scale=(2.0, 5.0))
    ctrl = MLPController((1, 4, 4), 1, hidden=(8,), batchnorm=True)
    with torch.no_grad():
        bn = ctrl.network[1]
        bn.running_mean.uniform_(-0.2, 0.2)
        bn.running_var.uniform_(0.5, 1.5)
    return gen.to(dtype).eval(), ctrl.to(dtype).eval()


def latent_steered_models():
    """Networks whose steering is set by z alone: a = tanh(3 tanh(sum z)) (nearly +-1 at the
    box corners, ~0 for typical random z), so only a search finds the worst sequence."""
    gen = MLPGenerator(3, 2, (1, 4, 4), hidden=())
    ctrl = MLPController((1, 4, 4), 1, hidden=())
    with torch.no_grad():
        lin = gen.model[0]
        lin.weight.zero_()
        lin.weight[:, :3] = 1.0
        lin.bias.zero_()
        out = ctrl.network[0]
        out.weight.fill_(3.0 / 16)
        out.bias.zero_()
    return gen.to(torch.float64).eval(), ctrl.to(torch.float64).eval()


@pytest.fixture(autouse=True)
def _one_thread():
    """Small bound computations run faster (and far steadier on a shared CPU) on one thread."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture
def toy_task() -> ToyLaneTask:
    return ToyLaneTask()


@pytest.fixture
def toy_models():
    return make_toy_models()


@pytest.fixture
def steered_models():
    return latent_steered_models()
