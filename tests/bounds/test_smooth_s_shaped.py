"""`smooth_s_shaped=True`: the tanh/sigmoid relaxation of auto_LiRPA's newest release (the
midpoint tangent where it is valid for l < 0 < u). A bound-producing path of its own, so it gets
its own containment tests: the lines enclose the function, and whole networks' bounds contain
sampled outputs (and, for the real-number network, the exact ones on narrow boxes)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from spvt_rl.bounds import compute_bounds
from spvt_rl.bounds.ops.activation import SShapedOp
from tests.bounds.test_numerics import check_net

D = torch.float64
FUNCTIONS = {"tanh": torch.tanh, "sigmoid": torch.sigmoid}


def _op(name: str, smooth: bool) -> SShapedOp:
    natural = (-1.0, 1.0) if name == "tanh" else (0.0, 1.0)
    return SShapedOp((0,), (1,), "x", natural_range=natural, name=name, smooth=smooth)


def _intervals(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intervals across the cases (all negative, all positive, mostly l < 0 < u; wide and narrow)."""
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(n, 1, generator=gen, dtype=D) * 3
    b = a + torch.rand(n, 1, generator=gen, dtype=D) * torch.tensor(8.0, dtype=D) ** torch.rand(
        n, 1, generator=gen, dtype=D
    )
    straddle = torch.rand(n, 1, generator=gen, dtype=D) < 0.6
    lo = torch.where(straddle, -(b - a) * torch.rand(n, 1, generator=gen, dtype=D), a)
    hi = torch.where(straddle, lo + (b - a), b)
    return lo, hi


@pytest.mark.parametrize("name", ["tanh", "sigmoid"])
def test_smooth_lines_enclose_the_function(name):
    lo, hi = _intervals(400, seed=3)
    rel = _op(name, smooth=True).relax(lo, hi)
    t = torch.linspace(0, 1, 2001, dtype=D)[None, :]
    x = lo + (hi - lo) * t  # [n, 2001]
    y = FUNCTIONS[name](x)
    lower = rel.lw * x + rel.lb
    upper = rel.uw * x + rel.ub
    assert bool((lower <= y).all()), float((lower - y).max())
    assert bool((upper >= y).all()), float((y - upper).max())


@pytest.mark.parametrize("smooth", [True, False])
@pytest.mark.parametrize("name", ["tanh", "sigmoid"])
def test_lines_enclose_the_function_beyond_the_tangent_table(name, smooth):
    """Straddling intervals with an end beyond the tangent-point table (|bound| > 500), where the
    table's last point is no valid tangent: the midpoint tangent must not be taken there (the
    soundness fuzzer found tanh on [-4101, 4093] with a lower line above the function)."""
    gen = torch.Generator().manual_seed(5)
    lo = -torch.rand(2000, 1, generator=gen, dtype=D) * 8000
    hi = torch.rand(2000, 1, generator=gen, dtype=D) * 8000
    rel = _op(name, smooth).relax(lo, hi)
    x = lo + (hi - lo) * torch.linspace(0, 1, 4001, dtype=D)[None, :]
    y = FUNCTIONS[name](x)
    assert bool((rel.lw * x + rel.lb <= y).all()), float((rel.lw * x + rel.lb - y).max())
    assert bool((rel.uw * x + rel.ub >= y).all()), float((y - rel.uw * x - rel.ub).max())


@pytest.mark.parametrize("name", ["tanh", "sigmoid"])
def test_smooth_relaxation_differs_from_the_classic_one_where_it_applies(name):
    """The option does something: on straddling intervals some lines are the midpoint tangent
    instead of the classic choice (so the tests above exercise the new lines)."""
    lo, hi = _intervals(400, seed=4)
    smooth, classic = _op(name, True).relax(lo, hi), _op(name, False).relax(lo, hi)
    changed = (smooth.lw != classic.lw) | (smooth.uw != classic.uw)
    assert bool(changed.any())
    straddles = (lo < 0) & (hi > 0)
    assert bool((changed <= straddles).all()), "only straddling intervals change"


@pytest.mark.parametrize("act", [nn.Tanh, nn.Sigmoid])
def test_smooth_networks_contain_sampled_outputs(act):
    """Monte-Carlo containment on boxes wide enough that many neurons straddle 0."""
    gen = torch.Generator().manual_seed(12)
    net = nn.Sequential(
        nn.Linear(4, 24), act(), nn.Linear(24, 24), act(), nn.Linear(24, 16), nn.ReLU(),
        nn.Linear(16, 3), act(),
    ).double()  # fmt: skip
    centre = torch.randn(8, 4, generator=gen, dtype=D)
    radius = torch.rand(8, 4, generator=gen, dtype=D) * 0.8
    lo, hi = centre - radius, centre + radius
    x = lo + (hi - lo) * torch.rand(4000, 8, 4, generator=gen, dtype=D)
    with torch.no_grad():
        y = net(x.reshape(-1, 4)).reshape(4000, 8, 3)
    differs = False
    for method in ("crown", "crown-ibp", "alpha-crown"):
        for fast in (True, False):
            opts = {"fast_path": fast, "alpha_iterations": 5}
            lb, ub = compute_bounds(net, lo, hi, method, smooth_s_shaped=True, **opts)
            assert bool((y >= lb).all() and (y <= ub).all()), (method, fast)
            c_lb, c_ub = compute_bounds(net, lo, hi, method, smooth_s_shaped=False, **opts)
            assert bool((y >= c_lb).all() and (y <= c_ub).all()), (method, fast, "classic")
            differs |= not (torch.equal(lb, c_lb) and torch.equal(ub, c_ub))
    assert differs, "the smooth relaxation never changed a bound on these boxes"


@pytest.mark.parametrize("act", [nn.Tanh, nn.Sigmoid])
@pytest.mark.parametrize("width", [0.0, 1e-11, 1e-7, 1e-3, 0.3])
def test_smooth_bounds_hold_for_the_real_network(act, width):
    """Against the exact (mpmath) outputs of the real-number network: the rounding slack of
    the midpoint tangent is part of the bound."""
    gen = torch.Generator().manual_seed(int(width * 1e12) % 997 + 5)
    net = nn.Sequential(nn.Linear(3, 6), act(), nn.Linear(6, 5), act(), nn.Linear(5, 2)).double()
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=D) * 3)
    centre = torch.randn(1, 3, generator=gen, dtype=D) * 0.1
    lo, hi = centre - width / 2, centre + width / 2
    for fast in (True, False):
        check_net(net, lo, hi, ("crown", "crown-ibp"), gen, smooth_s_shaped=True, fast_path=fast)
