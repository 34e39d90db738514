"""Bounds are differentiable w.r.t. module parameters: autograd agrees with finite differences."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from spvt_rl.bounds import compute_bounds

D = torch.float64


def _tiny_net(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    net = nn.Sequential(
        nn.Linear(2, 4), nn.BatchNorm1d(4), nn.ReLU(), nn.Linear(4, 3), nn.Tanh(), nn.Linear(3, 2)
    ).double()  # fmt: skip
    with torch.no_grad():
        net[1].running_mean.uniform_(-0.2, 0.2)
        net[1].running_var.uniform_(0.5, 1.5)
    return net.eval()


@pytest.mark.parametrize("method", ["ibp", "crown", "crown-ibp"])
def test_width_gradient_matches_finite_differences(method):
    net = _tiny_net(1)
    lo = torch.tensor([[-0.6, 0.1], [0.2, -0.9]], dtype=D)
    hi = lo + torch.tensor([[0.9, 0.5], [0.4, 1.2]], dtype=D)

    def loss() -> torch.Tensor:
        lb, ub = compute_bounds(net, lo, hi, method)
        return (ub - lb).sum()

    params = [p for p in net.parameters()]
    grads = torch.autograd.grad(loss(), params)
    eps = 1e-6
    checked = 0
    for p, g in zip(params, grads):
        flat = p.data.view(-1)
        for k in range(0, flat.numel(), max(1, flat.numel() // 4)):
            old = float(flat[k])
            with torch.no_grad():
                flat[k] = old + eps
                up = float(loss())
                flat[k] = old - eps
                down = float(loss())
                flat[k] = old
            fd = (up - down) / (2 * eps)
            assert abs(fd - float(g.reshape(-1)[k])) <= 1e-5 * (1 + abs(fd)), (p.shape, k)
            checked += 1
    assert checked >= 10


def test_alpha_crown_gradient_reaches_parameters():
    net = _tiny_net(2)
    lo = torch.tensor([[-0.6, 0.1]], dtype=D)
    hi = lo + 0.8
    lb, ub = compute_bounds(net, lo, hi, "alpha-crown", alpha_iterations=5)
    (ub - lb).sum().backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads)


def test_alpha_crown_leaves_parameter_grads_alone():
    """The inner optimisation must not accumulate into .grad of the module."""
    net = _tiny_net(3)
    lo = torch.zeros(1, 2, dtype=D)
    compute_bounds(net, lo, lo + 1, "alpha-crown", alpha_iterations=3)
    assert all(p.grad is None for p in net.parameters())
