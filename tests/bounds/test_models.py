"""The project's own models trace and are bounded soundly (small sizes)."""

from __future__ import annotations

import pytest
import torch

from spvt_rl.bounds import compute_bounds
from spvt_rl.models.closed_loop import PerceptionController
from spvt_rl.models.cnn_generator import CNNGenerator
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from tests.bounds.nets import assert_contains

D = torch.float64


def _eval_with_stats(module: torch.nn.Module, gen: torch.Generator) -> torch.nn.Module:
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.copy_(0.2 * torch.randn(m.num_features, generator=gen))
                m.running_var.copy_(0.5 + torch.rand(m.num_features, generator=gen))
    return module.double().eval()


def _boxes(batch, dz, ds, gen):
    z_lo = torch.full((batch, dz), -0.8, dtype=D)
    s = torch.randn(batch, ds, generator=gen, dtype=D)
    w = 0.05 * torch.rand(batch, ds, generator=gen, dtype=D)
    return [z_lo, s - w], [-z_lo, s + w]


@pytest.mark.parametrize("method", ["crown", "crown-ibp", "alpha-crown"])
def test_mlp_generator_and_controller_closed_loop(method):
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    g = MLPGenerator(4, 2, (1, 4, 4), hidden=(16, 16), condition_scale=(100.0, 57.3))
    c = MLPController((1, 4, 4), 1, hidden=(12, 8), batchnorm=True)
    pc = _eval_with_stats(PerceptionController(g, c), gen)
    lows, highs = _boxes(4, 4, 2, gen)
    lb, ub = compute_bounds(pc, tuple(lows), tuple(highs), method, alpha_iterations=5)
    assert lb.shape == (4, 1)
    assert bool((ub - lb <= 2.0 + 1e-12).all())  # tanh output clipped to [-1, 1]
    assert_contains(pc, lows, highs, lb, ub, n=1500, gen=gen)
    img_lo, img_hi = compute_bounds(g.double(), tuple(lows), tuple(highs), method)
    assert img_lo.shape == img_hi.shape == (4, 1, 4, 4)


@pytest.mark.parametrize("method", ["ibp", "crown", "crown-ibp"])
def test_cnn_generator_with_controller(method):
    gen = torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    g = CNNGenerator(3, 2, image_shape=(1, 8, 8), embed_dim=8, base_channels=2, n_res_blocks=1,
                     n_upsample=2)  # fmt: skip
    c = MLPController((1, 8, 8), 2, hidden=(10,))
    pc = _eval_with_stats(PerceptionController(g, c), gen)
    lows, highs = _boxes(2, 3, 2, gen)
    lb, ub = compute_bounds(pc, tuple(lows), tuple(highs), method)
    assert lb.shape == (2, 2)
    assert_contains(pc, lows, highs, lb, ub, n=800, gen=gen)
