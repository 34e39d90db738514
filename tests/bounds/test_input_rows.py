"""`input_rows`: bounds on f(x)[j] + W x, relational in x (sampled containment, tightness)."""

from __future__ import annotations

import pytest
import torch

from spvt_rl.bounds import BoundsError, InputRows, compute_bounds
from tests.bounds.nets import build, random_boxes, sample_box

METHODS = ("ibp", "crown-ibp", "crown", "alpha-crown")


def _rows(shapes, n_out, gen):
    index = torch.tensor([0, n_out - 1, 0])
    weights = tuple(torch.randn(3, *shape, generator=gen, dtype=torch.float64) for shape in shapes)
    return InputRows(index, weights)


@pytest.mark.parametrize("family", ["relu_mlp", "two_input", "tanh_mlp", "residual"])
@pytest.mark.parametrize("method", METHODS)
def test_sampled_rows_lie_inside_their_bounds(family, method):
    gen = torch.Generator().manual_seed(7)
    net, shapes = build(family, gen)
    lows, highs = random_boxes(shapes, 6, gen, max_radius=0.6)
    with torch.no_grad():
        n_out = net(*[lo for lo in lows]).shape[1]
    rows = _rows(shapes, n_out, gen)
    lb, ub, r_lb, r_ub = compute_bounds(net, lows, highs, method=method, input_rows=rows)
    plain_lb, plain_ub = compute_bounds(net, lows, highs, method=method)
    assert torch.equal(lb, plain_lb) and torch.equal(ub, plain_ub)  # the outputs are unchanged
    points = sample_box(lows, highs, 300, gen)
    with torch.no_grad():
        out = net(*points)
    y = out[:, rows.index]
    for W, x in zip(rows.weights, points):
        y = y + x.flatten(1) @ W.flatten(1).T
    y = y.reshape(6, 300, -1)
    assert (y >= r_lb[:, None] - 1e-9).all() and (y <= r_ub[:, None] + 1e-9).all()
    # never looser than adding the two boxes
    box_lb = plain_lb[:, rows.index]
    box_ub = plain_ub[:, rows.index]
    for W, lo, hi in zip(rows.weights, lows, highs):
        c, r = (lo + hi).flatten(1) / 2, (hi - lo).flatten(1) / 2
        box_lb = box_lb + c @ W.flatten(1).T - r @ W.flatten(1).abs().T
        box_ub = box_ub + c @ W.flatten(1).T + r @ W.flatten(1).abs().T
    assert (r_lb >= box_lb - 1e-9).all() and (r_ub <= box_ub + 1e-9).all()


def test_rows_cancel_a_linear_dependence_exactly():
    """f(x) = 2 x0 - x1 (a linear net): the row f(x) - 2 x0 + x1 is the constant 0, which
    CROWN finds exactly while adding boxes cannot."""
    net = torch.nn.Linear(2, 1).double()
    with torch.no_grad():
        net.weight.copy_(torch.tensor([[2.0, -1.0]]))
        net.bias.zero_()
    lo = torch.tensor([[-1.0, -2.0]], dtype=torch.float64)
    hi = torch.tensor([[1.0, 3.0]], dtype=torch.float64)
    rows = InputRows(torch.tensor([0]), (torch.tensor([[-2.0, 1.0]], dtype=torch.float64),))
    *_, r_lb, r_ub = compute_bounds(net, lo, hi, method="crown", input_rows=rows)
    assert torch.allclose(r_lb, torch.zeros(1, 1, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(r_ub, torch.zeros(1, 1, dtype=torch.float64), atol=1e-12)
    *_, i_lb, i_ub = compute_bounds(net, lo, hi, method="ibp", input_rows=rows)
    assert float(i_ub - i_lb) > 10


def test_rows_are_differentiable():
    gen = torch.Generator().manual_seed(3)
    net, shapes = build("two_input", gen)
    lows, highs = random_boxes(shapes, 4, gen, max_radius=0.3)
    rows = _rows(shapes, 3, gen)
    *_, r_lb, r_ub = compute_bounds(net, lows, highs, method="crown", input_rows=rows)
    (r_ub - r_lb).sum().backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads)


def test_bad_input_rows_are_clear_errors():
    gen = torch.Generator().manual_seed(1)
    net, shapes = build("two_input", gen)
    lows, highs = random_boxes(shapes, 2, gen)
    good = _rows(shapes, 3, gen)
    with pytest.raises(BoundsError, match="index must lie in"):
        compute_bounds(net, lows, highs, input_rows=InputRows(torch.tensor([3]), good.weights))
    with pytest.raises(BoundsError, match="weight entries for 2 inputs"):
        compute_bounds(net, lows, highs, input_rows=InputRows(good.index, good.weights[:1]))
    bad = (good.weights[0], torch.zeros(3, 5, dtype=torch.float64))
    with pytest.raises(BoundsError, match=r"weights\[1\] must have shape \(3, 2\)"):
        compute_bounds(net, lows, highs, input_rows=InputRows(good.index, bad))
    nan = (good.weights[0], torch.full((3, 2), float("nan"), dtype=torch.float64))
    with pytest.raises(BoundsError, match="NaN"):
        compute_bounds(net, lows, highs, input_rows=InputRows(good.index, nan))
