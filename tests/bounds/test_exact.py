"""Exactness on tiny cases whose answer is known in closed form or by brute force."""

from __future__ import annotations

import itertools

import pytest
import torch
from torch import nn

from spvt_rl.bounds import compute_bounds

METHODS = ("ibp", "crown", "crown-ibp", "alpha-crown")
D = torch.float64


def box(lo, hi):
    return torch.tensor(lo, dtype=D), torch.tensor(hi, dtype=D)


@pytest.mark.parametrize("method", METHODS)
def test_single_relu_is_exact(method):
    lo, hi = box([[-1.0], [0.5], [-3.0], [-2.0]], [[2.0], [1.5], [-1.0], [1.0]])
    lb, ub = compute_bounds(nn.ReLU(), lo, hi, method)
    assert torch.equal(lb, lo.clamp(min=0))
    assert torch.equal(ub, hi.clamp(min=0))


def test_raw_crown_relaxation_of_one_unstable_relu():
    # f(x) = relu(x) - x / 2 on [-1, 3]: u > -l so the lower line is relu(x) >= x, giving
    # f >= x / 2 >= -1/2; the chord relu(x) <= 3 (x + 1) / 4 gives f <= x / 4 + 3/4 <= 3/2.
    class F(nn.Module):
        def forward(self, x):
            return torch.relu(x) - x / 2

    lo, hi = box([[-1.0]], [[3.0]])
    lb, ub = compute_bounds(F(), lo, hi, "crown", intersect=False)
    assert torch.allclose(lb, torch.tensor([[-0.5]], dtype=D), atol=1e-12)
    assert torch.allclose(ub, torch.tensor([[1.5]], dtype=D), atol=1e-12)
    # The true range is [0, 1.5]; alpha-CROWN can reach the exact lower bound (slope 1/2).
    lb_a, ub_a = compute_bounds(F(), lo, hi, "alpha-crown", intersect=False, alpha_iterations=60)
    assert float(lb_a) > -0.1 and float(lb_a) <= 1e-9
    assert torch.allclose(ub_a, ub, atol=1e-12)


@pytest.mark.parametrize("method", METHODS)
def test_linear_layer_matches_corner_enumeration(method):
    gen = torch.Generator().manual_seed(0)
    layer = nn.Linear(4, 3).double()
    c = torch.randn(2, 4, generator=gen, dtype=D)
    r = torch.rand(2, 4, generator=gen, dtype=D)
    lb, ub = compute_bounds(layer, c - r, c + r, method)
    corners = torch.tensor(list(itertools.product([-1.0, 1.0], repeat=4)), dtype=D)
    with torch.no_grad():
        y = layer(c[:, None] + corners[None] * r[:, None])  # [2, 16, 3]
    assert torch.allclose(lb, y.amin(1), atol=1e-12)
    assert torch.allclose(ub, y.amax(1), atol=1e-12)


@pytest.mark.parametrize("act", [nn.Tanh(), nn.Sigmoid()])
@pytest.mark.parametrize("method", METHODS)
def test_s_shaped_on_an_interval_is_exact(act, method):
    lo, hi = box([[-2.0], [0.3], [-0.4], [-5.0]], [[-0.5], [2.0], [0.9], [5.0]])
    lb, ub = compute_bounds(act, lo, hi, method)
    assert torch.allclose(lb, act(lo), atol=1e-12)
    assert torch.allclose(ub, act(hi), atol=1e-12)


def test_raw_tanh_relaxation_is_a_valid_enclosure():
    """Raw CROWN of tanh alone: a linear enclosure, so never tighter than the true range."""
    lo, hi = box([[-2.0], [0.3], [-0.4]], [[-0.5], [2.0], [0.9]])
    lb, ub = compute_bounds(nn.Tanh(), lo, hi, "crown", intersect=False)
    assert bool((lb <= torch.tanh(lo) + 1e-12).all())
    assert bool((ub >= torch.tanh(hi) - 1e-12).all())
    # l >= 0: the upper line is the midpoint tangent, maximal at u.
    m = torch.tensor(1.15, dtype=D)
    tangent_at_u = torch.tanh(m) + (1 - torch.tanh(m) ** 2) * (2.0 - m)
    assert torch.allclose(ub[1, 0], tangent_at_u, atol=1e-12)


def _net_221(w1, b1, w2, b2):
    net = nn.Sequential(nn.Linear(2, 2), nn.ReLU(), nn.Linear(2, 1)).double()
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor(w1, dtype=D))
        net[0].bias.copy_(torch.tensor(b1, dtype=D))
        net[2].weight.copy_(torch.tensor(w2, dtype=D))
        net[2].bias.copy_(torch.tensor(b2, dtype=D))
    return net


def _grid_range(net, lo, hi, n=401):
    t = torch.linspace(0, 1, n, dtype=D)
    g = torch.stack(torch.meshgrid(t, t, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        y = net(lo + g * (hi - lo))
    return y.min(), y.max()


@pytest.mark.parametrize("method", ["crown", "crown-ibp", "alpha-crown"])
def test_221_net_with_stable_neurons_is_exact(method):
    # On [0.5, 1]^2 both hidden neurons are active: the net is affine there.
    net = _net_221([[1.0, 2.0], [-1.0, 3.0]], [0.1, 0.2], [[1.5, -2.0]], [0.3])
    lo, hi = box([[0.5, 0.5]], [[1.0, 1.0]])
    lb, ub = compute_bounds(net, lo, hi, method)
    y_min, y_max = _grid_range(net, lo, hi)
    assert torch.allclose(lb[0, 0], y_min, atol=1e-12)
    assert torch.allclose(ub[0, 0], y_max, atol=1e-12)


@pytest.mark.parametrize("method", METHODS)
def test_221_net_with_unstable_neurons_against_dense_grid(method):
    net = _net_221([[1.0, -1.0], [0.5, 1.0]], [0.0, -0.25], [[1.0, -1.0]], [0.0])
    lo, hi = box([[-1.0, -1.0]], [[1.0, 1.0]])
    lb, ub = compute_bounds(net, lo, hi, method)
    y_min, y_max = _grid_range(net, lo, hi)
    assert float(lb.detach()) <= float(y_min) + 1e-12
    assert float(ub.detach()) >= float(y_max) - 1e-12
    # Hand-derived CROWN bounds. Pre-activations: h1 = x1 - x2 in [-2, 2], h2 = x1/2 + x2 - 1/4
    # in [-1.75, 1.25]. Lower bound of relu(h1) - relu(h2): relu(h1) >= 0 (u = -l picks slope
    # 0), relu(h2) <= 1.25 (h2 + 1.75) / 3, min over the box = -1.25. Upper bound: relu(h1) <=
    # (h1 + 2) / 2, relu(h2) >= 0, max = 2. IBP gives [-1.25, 2] here as well.
    if method != "ibp":
        assert torch.allclose(lb, torch.tensor([[-1.25]], dtype=D), atol=1e-12)
        assert torch.allclose(ub, torch.tensor([[2.0]], dtype=D), atol=1e-12)


def test_input_used_twice_is_not_treated_as_independent():
    """cat([x, x]) -> Linear: IBP would add |W1| r + |W2| r; CROWN must see one x."""

    class Twice(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(2, 1).double()
            with torch.no_grad():
                self.lin.weight.copy_(torch.tensor([[1.0, -1.0]], dtype=D))
                self.lin.bias.zero_()

        def forward(self, x):
            return torch.relu(self.lin(torch.cat([x, x], 1)))

    lo, hi = box([[-1.0]], [[1.0]])
    lb, ub = compute_bounds(Twice(), lo, hi, "crown", intersect=False)
    assert torch.allclose(lb, torch.zeros_like(lb)) and torch.allclose(ub, torch.zeros_like(ub))
