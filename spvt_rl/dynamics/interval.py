"""Sound, differentiable interval arithmetic on (lower, upper) tensor pairs.

An `Interval(lo, hi)` stands for every real x with lo <= x <= hi, elementwise over tensors of
any (broadcastable) shape. Each function returns an interval that contains f(x) for EVERY x in
its argument, including non-monotone maps (sin, cos: their extrema inside the box are found from
the period; tan: a box that reaches an asymptote gets infinite bounds). Nothing here evaluates
corners and takes the hull: that is unsound for non-monotone maps (sin over [0, pi]).

Floating point. Results are rounded *outward* so that the box also holds the exact real value:
  * +, -, * and / are correctly rounded (error <= 1/2 ulp); their results move outward by
    `ARITH_ULPS * eps * |x|` (at least one ulp);
  * torch's sin, cos, tan, exp, atan and sqrt are not correctly rounded (SLEEF/glibc on CPU: about
    1 ulp; CUDA: up to 2-4 ulps), so their results move outward by `TRANSCENDENTAL_ULPS * eps * |x|`;
  * every widened bound also moves by the smallest normal number (for results near 0).
Infinite bounds stay infinite. The decisions "does the box hold an extremum / an asymptote"
use a small tolerance that can only answer *yes* too often (that widens, never narrows).

Gradients flow through every bound (min/max pick one branch; constant branches such as the
+-1 of sin have zero gradient), so losses built on these boxes train the networks upstream.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

ARITH_ULPS = 2.0
TRANSCENDENTAL_ULPS = 8.0
_CRITICAL_TOL_ULPS = 16.0

Number = float | int | Tensor


def _finfo(x: Tensor) -> torch.finfo:
    return torch.finfo(x.dtype if x.is_floating_point() else torch.get_default_dtype())


def round_down(x: Tensor, ulps: float = ARITH_ULPS) -> Tensor:
    """x moved towards -inf by at least `ulps`/2 ulps (finite values only)."""
    fi = _finfo(x)
    moved = x - x.abs() * (ulps * fi.eps) - fi.tiny
    return torch.where(torch.isfinite(x), moved, x)


def round_up(x: Tensor, ulps: float = ARITH_ULPS) -> Tensor:
    """x moved towards +inf by at least `ulps`/2 ulps (finite values only)."""
    fi = _finfo(x)
    moved = x + x.abs() * (ulps * fi.eps) + fi.tiny
    return torch.where(torch.isfinite(x), moved, x)


@dataclass(frozen=True)
class Interval:
    """Elementwise box [lo, hi]; unpacks as `lo, hi = interval`; supports + - * / with
    intervals and constants. Use `.at(index)` to index both bounds."""

    lo: Tensor
    hi: Tensor

    def __iter__(self):
        yield self.lo
        yield self.hi

    @staticmethod
    def point(x: Tensor) -> Interval:
        """The degenerate interval [x, x]."""
        return Interval(x, x)

    @property
    def shape(self) -> torch.Size:
        return torch.broadcast_shapes(self.lo.shape, self.hi.shape)

    @property
    def width(self) -> Tensor:
        return self.hi - self.lo

    @property
    def mid(self) -> Tensor:
        return 0.5 * (self.lo + self.hi)

    def at(self, index) -> Interval:
        """Both bounds indexed by `index` (e.g. `box.at((slice(None), 2))` for column 2)."""
        return Interval(self.lo[index], self.hi[index])

    def contains(self, x: Tensor) -> Tensor:
        """Bool tensor: lo <= x <= hi elementwise."""
        return (self.lo <= x) & (x <= self.hi)

    def __add__(self, other: Interval | Number) -> Interval:
        return add(self, other)

    __radd__ = __add__

    def __sub__(self, other: Interval | Number) -> Interval:
        return sub(self, other)

    def __rsub__(self, other: Number) -> Interval:
        return sub(_as_interval(other, self.lo), self)

    def __neg__(self) -> Interval:
        return neg(self)

    def __mul__(self, other: Interval | Number) -> Interval:
        return mul(self, other)

    __rmul__ = __mul__

    def __truediv__(self, other: Interval | Number) -> Interval:
        return div(self, other)

    def __rtruediv__(self, other: Number) -> Interval:
        return div(_as_interval(other, self.lo), self)


def _as_interval(x: Interval | Number, like: Tensor) -> Interval:
    if isinstance(x, Interval):
        return x
    t = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    return Interval(t, t)


def _is_constant(x: Interval | Number) -> bool:
    return not isinstance(x, Interval)


def _hull(*values: Tensor) -> tuple[Tensor, Tensor]:
    lo, hi = values[0], values[0]
    for v in values[1:]:
        lo, hi = torch.minimum(lo, v), torch.maximum(hi, v)
    return lo, hi


def _widened(lo: Tensor, hi: Tensor, ulps: float) -> Interval:
    return Interval(round_down(lo, ulps), round_up(hi, ulps))


# ---- arithmetic -------------------------------------------------------------------------------
def add(a: Interval | Number, b: Interval | Number) -> Interval:
    """[a.lo + b.lo, a.hi + b.hi]."""
    like = a.lo if isinstance(a, Interval) else b.lo  # type: ignore[union-attr]
    a, b = _as_interval(a, like), _as_interval(b, like)
    return _widened(a.lo + b.lo, a.hi + b.hi, ARITH_ULPS)


def neg(a: Interval) -> Interval:
    """[-hi, -lo] (exact)."""
    return Interval(-a.hi, -a.lo)


def sub(a: Interval | Number, b: Interval | Number) -> Interval:
    """[a.lo - b.hi, a.hi - b.lo]."""
    like = a.lo if isinstance(a, Interval) else b.lo  # type: ignore[union-attr]
    a, b = _as_interval(a, like), _as_interval(b, like)
    return _widened(a.lo - b.hi, a.hi - b.lo, ARITH_ULPS)


def scale(a: Interval, c: Number) -> Interval:
    """c * a for a constant c (scalar or tensor broadcastable to a)."""
    c = torch.as_tensor(c, dtype=a.lo.dtype, device=a.lo.device)
    p, q = a.lo * c, a.hi * c
    return _widened(torch.minimum(p, q), torch.maximum(p, q), ARITH_ULPS)


def _times(x: Tensor, y: Tensor) -> Tensor:
    """x * y with 0 * inf = 0 (the interval convention: {0} times anything is {0})."""
    p = x * y
    zero_inf = ((x == 0) & torch.isinf(y)) | ((y == 0) & torch.isinf(x))
    return torch.where(zero_inf, torch.zeros_like(p), p)


def mul(a: Interval | Number, b: Interval | Number) -> Interval:
    """Product: the hull of all four endpoint products (sound for any signs)."""
    if _is_constant(b):
        return scale(a, b)  # type: ignore[arg-type]
    if _is_constant(a):
        return scale(b, a)  # type: ignore[arg-type]
    lo, hi = _hull(_times(a.lo, b.lo), _times(a.lo, b.hi), _times(a.hi, b.lo), _times(a.hi, b.hi))
    return _widened(lo, hi, ARITH_ULPS)


def square(a: Interval) -> Interval:
    """x**2: [0, max(lo^2, hi^2)] when 0 is inside (tighter than a * a)."""
    l2, h2 = a.lo * a.lo, a.hi * a.hi
    straddles = (a.lo < 0) & (a.hi > 0)
    lo = torch.where(straddles, torch.zeros_like(l2), torch.minimum(l2, h2))
    hi = torch.maximum(l2, h2)
    out = _widened(lo, hi, ARITH_ULPS)
    return Interval(torch.clamp(out.lo, min=0.0), out.hi)


def reciprocal(a: Interval) -> Interval:
    """1/x. When 0 lies in the box the bound on that side is infinite:
    [0, h] -> [1/h, inf], [l, 0] -> [-inf, 1/l], l < 0 < h -> [-inf, inf]."""
    has_lower = (a.hi < 0) | ((a.lo >= 0) & (a.hi > 0))
    has_upper = (a.lo > 0) | ((a.hi <= 0) & (a.lo < 0))
    one = torch.ones_like(a.lo)
    inv_hi = 1.0 / torch.where(has_lower, a.hi, one)  # safe denominators keep gradients finite
    inv_lo = 1.0 / torch.where(has_upper, a.lo, one)
    lo = torch.where(has_lower, round_down(inv_hi), torch.full_like(inv_hi, -math.inf))
    hi = torch.where(has_upper, round_up(inv_lo), torch.full_like(inv_lo, math.inf))
    return Interval(lo, hi)


def div(a: Interval | Number, b: Interval | Number) -> Interval:
    """a / b (infinite bounds when 0 is in b)."""
    if _is_constant(b):
        c = torch.as_tensor(b, dtype=a.lo.dtype, device=a.lo.device)  # type: ignore[union-attr]
        if bool((c == 0).any()):
            raise ZeroDivisionError("interval division by a constant 0")
        p, q = a.lo / c, a.hi / c  # type: ignore[union-attr]
        return _widened(torch.minimum(p, q), torch.maximum(p, q), ARITH_ULPS)
    like = b.lo  # type: ignore[union-attr]
    return mul(_as_interval(a, like), reciprocal(b))  # type: ignore[arg-type]


def abs(a: Interval) -> Interval:
    """|x| (exact)."""
    la, ha = a.lo.abs(), a.hi.abs()
    straddles = (a.lo < 0) & (a.hi > 0)
    lo = torch.where(straddles, torch.zeros_like(la), torch.minimum(la, ha))
    return Interval(lo, torch.maximum(la, ha))


def clamp(a: Interval, min: Number | None = None, max: Number | None = None) -> Interval:
    """clamp(x, min, max) (monotone, exact)."""
    return Interval(torch.clamp(a.lo, min=min, max=max), torch.clamp(a.hi, min=min, max=max))


def minimum(a: Interval, b: Interval) -> Interval:
    """Elementwise min of two intervals (monotone in both, exact)."""
    return Interval(torch.minimum(a.lo, b.lo), torch.minimum(a.hi, b.hi))


def maximum(a: Interval, b: Interval) -> Interval:
    """Elementwise max of two intervals (monotone in both, exact)."""
    return Interval(torch.maximum(a.lo, b.lo), torch.maximum(a.hi, b.hi))


# ---- monotone transcendental maps --------------------------------------------------------------
def _monotone(a: Interval, fn) -> Interval:
    return _widened(fn(a.lo), fn(a.hi), TRANSCENDENTAL_ULPS)


def exp(a: Interval) -> Interval:
    """e^x (increasing)."""
    out = _monotone(a, torch.exp)
    return Interval(torch.clamp(out.lo, min=0.0), out.hi)


def atan(a: Interval) -> Interval:
    """arctan x (increasing), clipped to [-pi/2, pi/2] widened."""
    return _monotone(a, torch.atan)


def sqrt(a: Interval) -> Interval:
    """sqrt x (increasing); a box reaching below 0 is an error (sqrt is undefined there)."""
    if bool((a.lo < 0).any()):
        raise ValueError("interval sqrt of a box that reaches below 0")
    out = _monotone(a, torch.sqrt)
    return Interval(torch.clamp(out.lo, min=0.0), out.hi)


# ---- periodic maps ------------------------------------------------------------------------------
def _holds_point_of(a: Interval, offset: float, period: float) -> Tensor:
    """Bool: the box holds some offset + k * period (k integer). Errs towards True."""
    fi = _finfo(a.lo)
    tol = _CRITICAL_TOL_ULPS * fi.eps * (a.lo.abs() + a.hi.abs() + math.fabs(offset) + period)
    lo, hi = a.lo.detach(), a.hi.detach()
    tol = tol.detach()
    k = torch.ceil((lo - tol - offset) / period)
    point = offset + k * period
    unbounded = torch.isinf(lo) | torch.isinf(hi)
    return (point <= hi + tol) | unbounded


def _bounded_periodic(a: Interval, fn, max_at: float, min_at: float) -> Interval:
    """Bound a 2pi-periodic map with range [-1, 1], maxima at max_at + 2k pi, minima at
    min_at + 2k pi and monotone in between."""
    two_pi = 2.0 * math.pi
    f_lo, f_hi = fn(a.lo), fn(a.hi)
    out = _widened(torch.minimum(f_lo, f_hi), torch.maximum(f_lo, f_hi), TRANSCENDENTAL_ULPS)
    has_max = _holds_point_of(a, max_at, two_pi)
    has_min = _holds_point_of(a, min_at, two_pi)
    one = torch.ones_like(out.hi)
    hi = torch.where(has_max, one, torch.clamp(out.hi, max=1.0))
    lo = torch.where(has_min, -one, torch.clamp(out.lo, min=-1.0))
    # NaN inputs stay NaN rather than becoming [-1, 1].
    nan = torch.isnan(a.lo) | torch.isnan(a.hi)
    lo = torch.where(nan, torch.full_like(lo, math.nan), lo)
    hi = torch.where(nan, torch.full_like(hi, math.nan), hi)
    return Interval(lo, hi)


def sin(a: Interval) -> Interval:
    """sin x: maxima at pi/2 + 2k pi, minima at -pi/2 + 2k pi; a box of width >= 2 pi -> [-1, 1]."""
    return _bounded_periodic(a, torch.sin, 0.5 * math.pi, -0.5 * math.pi)


def cos(a: Interval) -> Interval:
    """cos x: maxima at 2k pi, minima at pi + 2k pi."""
    return _bounded_periodic(a, torch.cos, 0.0, math.pi)


def tan(a: Interval) -> Interval:
    """tan x: increasing on each branch (-pi/2, pi/2) + k pi; a box that reaches an asymptote
    pi/2 + k pi (or is wider than pi) gets [-inf, inf]."""
    crosses = _holds_point_of(a, 0.5 * math.pi, math.pi)
    safe_lo = torch.where(crosses, torch.zeros_like(a.lo), a.lo)
    safe_hi = torch.where(crosses, torch.zeros_like(a.hi), a.hi)
    out = _widened(torch.tan(safe_lo), torch.tan(safe_hi), TRANSCENDENTAL_ULPS)
    lo = torch.where(crosses, torch.full_like(out.lo, -math.inf), out.lo)
    hi = torch.where(crosses, torch.full_like(out.hi, math.inf), out.hi)
    nan = torch.isnan(a.lo) | torch.isnan(a.hi)
    lo = torch.where(nan, torch.full_like(lo, math.nan), lo)
    hi = torch.where(nan, torch.full_like(hi, math.nan), hi)
    return Interval(lo, hi)


def sec(a: Interval) -> Interval:
    """1 / cos x (infinite bounds when the box reaches a zero of cos)."""
    return reciprocal(cos(a))


# ---- assembling boxes --------------------------------------------------------------------------
def stack(intervals: Sequence[Interval], dim: int = -1) -> Interval:
    """Stack the bounds of several intervals along a new dimension."""
    return Interval(
        torch.stack([i.lo for i in intervals], dim=dim),
        torch.stack([i.hi for i in intervals], dim=dim),
    )


def columns(lo: Tensor, hi: Tensor) -> list[Interval]:
    """Split a box [B, n] into its n column intervals, each [B]."""
    return [Interval(lo[:, j], hi[:, j]) for j in range(lo.shape[1])]


def check_box(lo: Tensor, hi: Tensor, width: int, name: str) -> None:
    """Raise a ValueError unless (lo, hi) is a box [B, width] with lo <= hi and no NaN."""
    if lo.shape != hi.shape:
        raise ValueError(f"{name}: lower {tuple(lo.shape)} and upper {tuple(hi.shape)} differ")
    if lo.ndim != 2 or lo.shape[1] != width:
        raise ValueError(f"{name}: expected a box [B, {width}], got {tuple(lo.shape)}")
    if bool(torch.isnan(lo).any() | torch.isnan(hi).any()):
        raise ValueError(f"{name}: box contains NaN")
    if bool((lo > hi).any()):
        raise ValueError(f"{name}: lower bound above upper bound")
