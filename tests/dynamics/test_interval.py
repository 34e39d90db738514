"""Interval arithmetic: sampled containment over boxes of many widths, tightness, rounding."""

from __future__ import annotations

import math

import pytest
import torch

from spvt_rl.dynamics import interval as iv
from spvt_rl.dynamics.interval import Interval

PI = math.pi
GEN_SEED = 1234


def _boxes(critical: list[float], n_random: int = 400, spread: float = 12.0) -> Interval:
    """Random boxes (log-uniform widths 1e-9 .. 30, centres in +-spread) plus boxes that hug,
    straddle or just miss each critical point (extrema, asymptotes, zeros)."""
    g = torch.Generator().manual_seed(GEN_SEED)
    centre = (torch.rand(n_random, generator=g, dtype=torch.float64) * 2 - 1) * spread
    width = 10 ** (torch.rand(n_random, generator=g, dtype=torch.float64) * 10.5 - 9)
    los, his = [centre - width / 2], [centre + width / 2]
    for c in critical:
        for w in (1e-9, 1e-4, 0.05, 0.7, 2.0, 3.5, 6.5):
            for frac in (0.0, 0.3, 0.5, 0.9, 1.0):  # critical point at this fraction of the box
                los.append(torch.tensor([c - frac * w], dtype=torch.float64))
                his.append(torch.tensor([c + (1 - frac) * w], dtype=torch.float64))
            for gap in (1e-9, 1e-3):  # boxes that end just before / start just after
                los += [torch.tensor([c - w - gap], dtype=torch.float64)]
                his += [torch.tensor([c - gap], dtype=torch.float64)]
                los += [torch.tensor([c + gap], dtype=torch.float64)]
                his += [torch.tensor([c + gap + w], dtype=torch.float64)]
    return Interval(torch.cat(los), torch.cat(his))


def _points(box: Interval, m: int = 1001, seed: int = 7) -> torch.Tensor:
    """[B, m] points in each box: both endpoints, a regular grid and random points."""
    g = torch.Generator().manual_seed(seed)
    grid = torch.linspace(0, 1, m // 2, dtype=box.lo.dtype)
    rnd = torch.rand(m - m // 2, generator=g, dtype=box.lo.dtype)
    t = torch.cat([grid, rnd])[None, :]
    x = box.lo[:, None] + t * (box.hi - box.lo)[:, None]
    return torch.minimum(torch.maximum(x, box.lo[:, None]), box.hi[:, None])  # inside the box


def _assert_contains(out: Interval, values: torch.Tensor, what: str) -> None:
    finite = torch.isfinite(values)
    ok = (out.lo[:, None] <= values) & (values <= out.hi[:, None])
    bad = finite & ~ok
    assert not bad.any(), f"{what}: {int(bad.sum())} sampled values outside their bounds"


def _assert_tight(out: Interval, values: torch.Tensor, slack: float, what: str) -> None:
    """The bound is not vacuous: within `slack` of the sampled range (where it is finite)."""
    vmin, vmax = values.min(dim=1).values, values.max(dim=1).values
    finite = torch.isfinite(out.lo) & torch.isfinite(out.hi)
    gap = torch.maximum(vmin - out.lo, out.hi - vmax)[finite]
    assert gap.max() <= slack, f"{what}: bound looser than sampled range by {gap.max():.3g}"


UNARY = {
    # name: (interval fn, torch fn, critical points, tightness slack or None)
    "sin": (iv.sin, torch.sin, [k * PI / 2 for k in range(-7, 8)], 2e-5),
    "cos": (iv.cos, torch.cos, [k * PI / 2 for k in range(-7, 8)], 2e-5),
    "tan": (iv.tan, torch.tan, [PI / 2 + k * PI for k in range(-4, 4)] + [0.0], None),
    "sec": (iv.sec, lambda x: 1 / torch.cos(x), [PI / 2 + k * PI for k in range(-4, 4)], None),
    "exp": (iv.exp, torch.exp, [0.0], 1e-6),
    "atan": (iv.atan, torch.atan, [0.0], 1e-6),
    "square": (iv.square, torch.square, [0.0, 1.0, -1.0], 1e-4),
    "abs": (iv.abs, torch.abs, [0.0], 2e-2),
    "neg": (iv.neg, torch.neg, [0.0], 1e-12),
    "reciprocal": (iv.reciprocal, torch.reciprocal, [0.0], None),
    "clamp": (lambda b: iv.clamp(b, -0.5, 2.0), lambda x: x.clamp(-0.5, 2.0), [-0.5, 2.0], 1e-12),
    "scale": (lambda b: iv.scale(b, -2.5), lambda x: -2.5 * x, [0.0], 1e-9),
}


@pytest.mark.parametrize("name", sorted(UNARY))
def test_unary_contains_every_sampled_value(name):
    fn, ref, critical, slack = UNARY[name]
    box = _boxes(critical)
    out = fn(box)
    values = ref(_points(box))
    _assert_contains(out, values, name)
    if slack is not None:
        spread = (box.hi - box.lo) < 8  # the sampled grid is fine enough on these
        sub = Interval(out.lo[spread], out.hi[spread])
        _assert_tight(sub, values[spread], slack * (1 + values[spread].abs().amax()), name)


def test_sqrt_contains_and_rejects_negative_boxes():
    box = _boxes([0.0, 1.0], spread=5.0)
    box = Interval(box.lo.abs(), box.lo.abs() + (box.hi - box.lo))
    _assert_contains(iv.sqrt(box), torch.sqrt(_points(box)), "sqrt")
    with pytest.raises(ValueError, match="below 0"):
        iv.sqrt(Interval(torch.tensor([-1.0]), torch.tensor([1.0])))


def test_periodic_extrema_are_found():
    two_pi = 2 * PI
    # A box holding a maximum of sin reaches 1; one holding a minimum reaches -1.
    out = iv.sin(
        Interval(torch.tensor([PI / 2 - 1e-3, 4 * two_pi]), torch.tensor([2.0, 5 * two_pi]))
    )
    assert out.hi[0] == 1.0 and out.lo[1] == -1.0 and out.hi[1] == 1.0
    # [0.1, 1.0] is monotone: no extremum, so the bound is the endpoint hull.
    out = iv.cos(Interval(torch.tensor([0.1]), torch.tensor([1.0])))
    assert out.hi < 1.0 and out.lo > 0.5
    # A box wider than 2 pi anywhere is [-1, 1].
    out = iv.cos(Interval(torch.tensor([100.3]), torch.tensor([100.3 + two_pi + 1e-6])))
    assert out.lo == -1.0 and out.hi == 1.0


def test_tan_across_asymptote_is_unbounded_and_within_branch_is_finite():
    out = iv.tan(Interval(torch.tensor([1.5, 1.0, -1.0]), torch.tensor([1.6, 1.5, 1.0])))
    assert torch.isinf(out.lo[0]) and torch.isinf(out.hi[0])
    assert torch.isfinite(out.lo[1:]).all() and torch.isfinite(out.hi[1:]).all()


def test_reciprocal_zero_endpoints():
    out = iv.reciprocal(Interval(torch.tensor([0.0, -2.0, -1.0]), torch.tensor([2.0, 0.0, 1.0])))
    assert out.lo[0] == pytest.approx(0.5, rel=1e-6) and out.hi[0] == math.inf
    assert out.lo[1] == -math.inf and out.hi[1] == pytest.approx(-0.5, rel=1e-6)
    assert out.lo[2] == -math.inf and out.hi[2] == math.inf


BINARY = {
    "add": (lambda a, b: a + b, lambda x, y: x + y),
    "sub": (lambda a, b: a - b, lambda x, y: x - y),
    "mul": (lambda a, b: a * b, lambda x, y: x * y),
    "div": (lambda a, b: a / b, lambda x, y: x / y),
    "minimum": (iv.minimum, torch.minimum),
    "maximum": (iv.maximum, torch.maximum),
}


@pytest.mark.parametrize("name", sorted(BINARY))
def test_binary_contains_every_sampled_pair(name):
    fn, ref = BINARY[name]
    a = _boxes([0.0, 1.0], spread=4.0)
    g = torch.Generator().manual_seed(99)
    b = Interval(a.lo[torch.randperm(a.lo.numel(), generator=g)], a.hi)
    b = Interval(torch.minimum(b.lo, b.hi), torch.maximum(b.lo, b.hi))
    out = fn(a, b)
    xa, xb = _points(a, 401, seed=1), _points(b, 401, seed=2)
    _assert_contains(out, ref(xa, xb), name)
    if name in ("mul", "add", "sub"):  # also against every combination of the endpoints
        for x in (a.lo, a.hi):
            for y in (b.lo, b.hi):
                _assert_contains(out, ref(x, y)[:, None], name + " (corners)")


def test_constants_mix_with_intervals():
    box = Interval(torch.tensor([-1.0, 2.0]), torch.tensor([3.0, 4.0]))
    for out, ref in (
        (2.0 * box, [-2.0, 4.0, 6.0, 8.0]),
        (box * -1.0, [-3.0, -4.0, 1.0, -2.0]),
        (1.0 - box, [-2.0, -3.0, 2.0, -1.0]),
        (box + 0.5, [-0.5, 2.5, 3.5, 4.5]),
        (box / 2.0, [-0.5, 1.0, 1.5, 2.0]),
    ):
        lo_ref = torch.tensor(ref[:2]).minimum(torch.tensor(ref[2:]))
        hi_ref = torch.tensor(ref[:2]).maximum(torch.tensor(ref[2:]))
        assert torch.allclose(out.lo, lo_ref) and torch.allclose(out.hi, hi_ref)
        assert (out.lo <= lo_ref).all() and (out.hi >= hi_ref).all()  # outward rounding


def _corner_bounds(fn, box: Interval) -> Interval:
    """What corner evaluation would give: the hull of f at the endpoints (UNSOUND)."""
    a, b = fn(box.lo), fn(box.hi)
    return Interval(torch.minimum(a, b), torch.maximum(a, b))


@pytest.mark.parametrize(
    ("fn", "ref", "lo", "hi"),
    [
        (iv.sin, torch.sin, 0.0, PI),  # corners: [0, 1e-16], but sin(pi/2) = 1
        (iv.cos, torch.cos, -1.0, 1.0),  # corners: cos(1) both ends, but cos(0) = 1
        (iv.square, torch.square, -1.0, 1.0),  # corners: [1, 1], but 0**2 = 0
        (iv.tan, torch.tan, 1.0, 2.0),  # corners: [tan 2, tan 1] < 0 < ..., misses the pole
    ],
)
def test_corner_evaluation_would_be_unsound(fn, ref, lo, hi):
    """The containment check catches an unsound bound; the real implementation passes it."""
    box = Interval(torch.tensor([lo], dtype=torch.float64), torch.tensor([hi], dtype=torch.float64))
    values = ref(_points(box))
    with pytest.raises(AssertionError, match="outside"):
        _assert_contains(_corner_bounds(ref, box), values, "corners")
    _assert_contains(fn(box), values, "interval")


def test_float32_bounds_hold_the_exact_real_value():
    """Bounds computed in float32 contain the float64 value at the same float32 inputs: the
    outward rounding is what makes this hold (without it, round-to-nearest breaks it)."""
    box64 = _boxes([PI / 2, 0.0], n_random=2000)
    box32 = Interval(box64.lo.float(), torch.maximum(box64.hi.float(), box64.lo.float()))
    x = _points(box32, 201).double().clamp(box32.lo.double()[:, None], box32.hi.double()[:, None])
    for name, fn, ref in (
        ("sin", iv.sin, torch.sin),
        ("tan", iv.tan, torch.tan),
        ("exp", iv.exp, torch.exp),
        ("square", iv.square, torch.square),
    ):
        out = fn(box32)
        _assert_contains(Interval(out.lo.double(), out.hi.double()), ref(x), name + " float32")
    # Without widening the same check fails: plain float32 rounding of x + y.
    a = torch.rand(5000, generator=torch.Generator().manual_seed(0)) * 3
    b = torch.rand(5000, generator=torch.Generator().manual_seed(1)) * 3
    naive = a + b
    assert (naive.double() != a.double() + b.double()).any()
    out = iv.add(Interval.point(a), Interval.point(b))
    exact = (a.double() + b.double())[:, None]
    _assert_contains(Interval(out.lo.double(), out.hi.double()), exact, "add float32")


def test_bounds_are_differentiable_with_finite_gradients():
    lo = torch.tensor([-0.3, 1.0, -2.0, 0.0, 1.4], dtype=torch.float64, requires_grad=True)
    hi = torch.tensor([0.4, 2.0, 2.0, 1.0, 1.7], dtype=torch.float64, requires_grad=True)
    box = Interval(lo, hi)
    total = 0.0
    for out in (iv.sin(box), iv.cos(box), iv.tan(box), iv.reciprocal(box), box * box):
        w = out.hi - out.lo
        total = total + torch.where(torch.isfinite(w), w, torch.zeros_like(w)).sum()
    total.backward()
    assert torch.isfinite(lo.grad).all() and torch.isfinite(hi.grad).all()
    assert lo.grad.abs().sum() > 0 and hi.grad.abs().sum() > 0


def test_nan_propagates_and_check_box_rejects_bad_boxes():
    out = iv.sin(Interval(torch.tensor([math.nan]), torch.tensor([1.0])))
    assert torch.isnan(out.lo).all()
    with pytest.raises(ValueError, match="NaN"):
        iv.check_box(torch.tensor([[math.nan, 0.0]]), torch.zeros(1, 2), 2, "s")
    with pytest.raises(ValueError, match="above"):
        iv.check_box(torch.ones(1, 2), torch.zeros(1, 2), 2, "s")
    with pytest.raises(ValueError, match=r"\[B, 3\]"):
        iv.check_box(torch.zeros(1, 2), torch.zeros(1, 2), 3, "s")
