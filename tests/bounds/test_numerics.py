"""Floating point in the bounds: each bound must hold for the real-number network.

References are exact: mpmath at 60 digits on the float weights and inputs taken as exact
reals (ReLU/affine nets are rational, tanh/sigmoid are evaluated at 60 digits, far below the
budgets). Soundness assertions compare exactly (`lb <= y <= ub` on mpmath numbers), with no
tolerance. Regression tests for issue 13 items 1, 2 and 4.
"""

from __future__ import annotations

import itertools

import mpmath
import pytest
import torch
from torch import nn

from spvt_rl.bounds import UnsupportedOperationError, compute_bounds

mpmath.mp.dps = 60
MPF = mpmath.mpf
S_SHAPED = ("crown", "crown-ibp", "alpha-crown")
ALL = ("ibp", "crown", "crown-ibp", "alpha-crown")


# --- exact evaluation ------------------------------------------------------------------------
def _act(m: nn.Module, v: list) -> list:
    if isinstance(m, nn.ReLU):
        return [x if x > 0 else MPF(0) for x in v]
    if isinstance(m, nn.LeakyReLU):
        s = MPF(m.negative_slope)
        return [x if x > 0 else s * x for x in v]
    if isinstance(m, nn.Tanh):
        return [mpmath.tanh(x) for x in v]
    if isinstance(m, nn.Sigmoid):
        return [1 / (1 + mpmath.exp(-x)) for x in v]
    raise TypeError(type(m))


def exact_sequential(net: nn.Sequential, x: list) -> list:
    """The real-number forward of a Sequential of Linear / BatchNorm1d / activations."""
    v = [MPF(float(t)) for t in x]
    for m in net:
        if isinstance(m, nn.Linear):
            W = m.weight.detach().double().tolist()
            b = m.bias.detach().double().tolist() if m.bias is not None else [0.0] * len(W)
            v = [sum(MPF(w) * a for w, a in zip(row, v)) + MPF(bb) for row, bb in zip(W, b)]
        elif isinstance(m, nn.BatchNorm1d):
            mean, var = m.running_mean.double().tolist(), m.running_var.double().tolist()
            w, b = m.weight.detach().double().tolist(), m.bias.detach().double().tolist()
            v = [
                (a - MPF(mu)) / mpmath.sqrt(MPF(s2) + MPF(m.eps)) * MPF(ww) + MPF(bb)
                for a, mu, s2, ww, bb in zip(v, mean, var, w, b)
            ]
        else:
            v = _act(m, v)
    return v


def assert_real_contains(lb, ub, ys: list, where: str = "") -> None:
    """lb <= y <= ub exactly, y exact (mpmath), lb/ub floats."""
    for j, y in enumerate(ys):
        lo, hi = MPF(float(lb[j])), MPF(float(ub[j]))
        assert lo <= y <= hi, f"{where} output {j}: {float(y)!r} not in [{lb[j]!r}, {ub[j]!r}]"


def points(lo: torch.Tensor, hi: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """The box's corners (up to 64) and n uniform samples, [k, d] float64 inside the box."""
    d = lo.numel()
    corners = list(itertools.islice(itertools.product((0, 1), repeat=d), 64))
    c = torch.tensor(corners, dtype=torch.float64)
    pts = lo + c * (hi - lo)
    u = torch.rand(n, d, generator=gen, dtype=torch.float64)
    pts = torch.cat([pts, lo + u * (hi - lo)])
    return torch.minimum(torch.maximum(pts, lo), hi)


def check_net(net, lo, hi, methods, gen, n=16, **options) -> None:
    """Bounds of `net` on the box [lo, hi] ([1, d]) contain the exact outputs at its points."""
    pts = points(lo[0], hi[0], n, gen)
    ys = [exact_sequential(net, p.tolist()) for p in pts]
    for method in methods:
        lb, ub = compute_bounds(net, lo, hi, method, **options)
        for y in ys:
            assert_real_contains(lb[0].tolist(), ub[0].tolist(), y, f"{method} {options}")


# --- item 1: tanh / sigmoid on narrow boxes ---------------------------------------------------
def _scaled(act: nn.Module, weight: float) -> nn.Sequential:
    out = nn.Linear(1, 1)
    with torch.no_grad():
        out.weight.fill_(weight)
        out.bias.zero_()
    return nn.Sequential(act, out).double()


@pytest.mark.parametrize("method", S_SHAPED)
@pytest.mark.parametrize("intersect", [True, False])
@pytest.mark.parametrize(
    "box", [(-1e-3, -1e-3 + 5e-9), (-2e-9, 2e-9), (0.3, 0.3 + 1e-12), (-4.0, -4.0), (2.0, 2.0)]
)
def test_narrow_tanh_box_holds_the_true_range(method, intersect, box):
    net = _scaled(nn.Tanh(), 1e6)
    lo = torch.tensor([[box[0]]], dtype=torch.float64)
    hi = torch.tensor([[box[1]]], dtype=torch.float64)
    lb, ub = compute_bounds(net, lo, hi, method, intersect=intersect)
    y_lo, y_hi = (1e6 * mpmath.tanh(MPF(v)) for v in box)
    assert MPF(float(lb)) <= y_lo and y_hi <= MPF(float(ub))
    # still tight: about the true width, not the constant interval's
    assert float(ub - lb) <= float(y_hi - y_lo) + 1e-6


def test_narrow_tanh_issue_numbers():
    """The audit's numbers: true max -999.99467 on the first box, range +-0.002 on the second."""
    net = _scaled(nn.Tanh(), 1e6)

    def box(a: float, b: float) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.tensor([[a]], dtype=torch.float64), torch.tensor([[b]], dtype=torch.float64)

    for method in S_SHAPED:
        _, ub = compute_bounds(net, *box(-1e-3, -1e-3 + 5e-9), method, intersect=False)
        assert float(ub) >= -999.99467
        lb, ub = compute_bounds(net, *box(-2e-9, 2e-9), method, intersect=False)
        assert float(lb) <= -0.002 + 1e-9 and float(ub) >= 0.002 - 1e-9


@pytest.mark.parametrize("act", [nn.Tanh, nn.Sigmoid])
@pytest.mark.parametrize("width", [0.0, 1e-15, 1e-11, 3e-9, 1e-7, 9e-7, 2e-6, 1e-3])
def test_narrow_boxes_random_nets_real_containment(act, width):
    gen = torch.Generator().manual_seed(int(width * 1e15) % 1000 + 7)
    net = nn.Sequential(nn.Linear(3, 6), act(), nn.Linear(6, 5), act(), nn.Linear(5, 2)).double()
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64) * 300)
    centre = torch.randn(1, 3, generator=gen, dtype=torch.float64) * 1e-3
    lo, hi = centre - width / 2, centre + width / 2
    for fast in (True, False):
        check_net(net, lo, hi, ALL, gen, fast_path=fast)
    check_net(net, lo, hi, ("crown",), gen, intersect=False, intersect_intermediate=True)


# --- item 2: literals in the bound dtype ------------------------------------------------------
class Literal(nn.Module):
    def forward(self, x):
        return (x * 0.7 - 0.1) / 3.3 + 1e-3


class LiteralTanh(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(1, 1)

    def forward(self, x):
        return torch.tanh(self.fc(x / 255 * 0.9))


class Rsub(nn.Module):
    def forward(self, x):
        return 0.3 - (1.7 - x) / 7.1 * 1.1


@pytest.mark.parametrize("method", ALL)
def test_float_literals_are_traced_in_float64(method):
    x = MPF(0.123456789)
    lo = hi = torch.tensor([[0.123456789]], dtype=torch.float64)
    lb, ub = compute_bounds(Literal(), lo, hi, method)
    y = (x * MPF(0.7) - MPF(0.1)) / MPF(3.3) + MPF(1e-3)
    assert_real_contains(lb[0].tolist(), ub[0].tolist(), [y])
    assert float(ub - lb) < 1e-15
    lb, ub = compute_bounds(Rsub(), lo, hi, method)
    y = MPF(0.3) - (MPF(1.7) - x) / MPF(7.1) * MPF(1.1)
    assert_real_contains(lb[0].tolist(), ub[0].tolist(), [y])


@pytest.mark.parametrize("method", ALL)
def test_literals_before_tanh_on_a_tiny_box(method):
    net = LiteralTanh().double()
    with torch.no_grad():
        net.fc.weight.fill_(2000.0)
        net.fc.bias.fill_(-1058.8)  # pre-activation near 0, where tanh is steepest
    lo = torch.tensor([[150.0]], dtype=torch.float64)
    hi = lo + 1e-7
    lb, ub = compute_bounds(net, lo, hi, method)
    w, b = MPF(2000.0), MPF(-1058.8)
    ys = [mpmath.tanh(w * (MPF(float(v)) / 255 * MPF(0.9)) + b) for v in (lo, hi)]
    assert MPF(float(lb)) <= ys[0] and ys[1] <= MPF(float(ub))
    assert float(ub - lb) < 2 * float(ys[1] - ys[0]) + 1e-12


# --- item 4: rounding budget ------------------------------------------------------------------
@pytest.mark.parametrize("fast_path", [True, False])
@pytest.mark.parametrize("strategy", ["variables", "layers"])
def test_point_boxes_near_1e4_hold_for_the_real_network(fast_path, strategy):
    """Zero-width boxes: every bound is a rounded computation of one value, so without a
    budget about half of them fall on the wrong side of the exact result."""
    gen = torch.Generator().manual_seed(11)
    for trial in range(6):
        net = nn.Sequential(
            nn.Linear(4, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(), nn.Linear(16, 3)
        ).double()
        with torch.no_grad():
            for p in net.parameters():
                p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64))
        x = 1e4 + torch.randn(1, 4, generator=gen, dtype=torch.float64)
        width = 0.0 if trial % 2 == 0 else 1e-9
        check_net(net, x, x + width, ALL, gen, n=4, fast_path=fast_path, chain_strategy=strategy)
        check_net(net, x, x + width, ("crown",), gen, n=4, row_precision="float32")


@pytest.mark.parametrize("act", [nn.ReLU, nn.Tanh, nn.Sigmoid, lambda: nn.LeakyReLU(0.1)])
def test_random_nets_with_batchnorm_real_containment(act):
    gen = torch.Generator().manual_seed(5)
    for _ in range(3):
        net = nn.Sequential(
            nn.Linear(3, 8), nn.BatchNorm1d(8), act(), nn.Linear(8, 8), act(), nn.Linear(8, 2)
        )
        with torch.no_grad():
            for p in net.parameters():
                p.copy_(torch.randn(p.shape, generator=gen) * 2)
            net[1].running_mean.copy_(torch.randn(8, generator=gen))
            net[1].running_var.copy_(torch.rand(8, generator=gen) + 0.1)
        net = net.eval().double()
        x = torch.randn(1, 3, generator=gen, dtype=torch.float64) * 10
        for width in (0.0, 1e-12, 0.1):
            check_net(net, x, x + width, ALL, gen, n=8)


@pytest.mark.parametrize("act", [nn.ReLU, nn.Tanh])
def test_float32_bounds_hold_for_the_real_network(act):
    """verify.dtype=float32: the same budget with float32's unit roundoff (the audit saw
    violations of 1.8e-7 without it)."""
    gen = torch.Generator().manual_seed(2)
    for trial in range(8):
        net = nn.Sequential(nn.Linear(5, 24), act(), nn.Linear(24, 24), act(), nn.Linear(24, 4))
        with torch.no_grad():
            for p in net.parameters():
                p.copy_(torch.randn(p.shape, generator=gen))
        x = (torch.randn(1, 5, generator=gen) * 30).float()
        width = 0.0 if trial % 2 == 0 else 1e-5
        pts = points(x[0].double(), (x + width)[0].double(), 8, gen)
        pts = pts.float().double()  # float32 inputs inside the float32 box
        ys = [exact_sequential(net, p.tolist()) for p in pts]
        for method in ALL:
            for fast in (True, False):
                lb, ub = compute_bounds(net, x, x + width, method, fast_path=fast)
                assert lb.dtype == torch.float32
                for y in ys:
                    assert_real_contains(lb[0].tolist(), ub[0].tolist(), y, method)


def test_a_module_more_precise_than_the_boxes_is_refused():
    net = nn.Sequential(nn.Linear(2, 2)).double()
    lo = torch.zeros(1, 2)
    with pytest.raises(UnsupportedOperationError, match="round its weights"):
        compute_bounds(net, lo, lo + 1, "crown")


@pytest.mark.parametrize("method", ALL)
def test_conv_transpose_with_output_padding_past_the_stride(method):
    """output_padding >= stride (allowed with a larger dilation) used to crash the backward
    step (found by tools/fuzz_soundness.py). The reference is a float64 forward, so the
    check allows 1e-12 for its own rounding."""
    gen = torch.Generator().manual_seed(4)
    net = nn.Sequential(
        nn.ConvTranspose2d(2, 3, 3, stride=1, dilation=2, output_padding=1), nn.ReLU(),
        nn.Flatten(), nn.Linear(3 * 8 * 8, 4),
    ).double()  # fmt: skip
    x = torch.randn(1, 2, 3, 3, generator=gen, dtype=torch.float64)
    lo, hi = x - 0.1, x + 0.1
    lb, ub = compute_bounds(net, lo, hi, method)
    u = torch.rand(500, 2, 3, 3, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        y = net(lo + u * (hi - lo))
    assert bool((y >= lb - 1e-12).all() and (y <= ub + 1e-12).all())
