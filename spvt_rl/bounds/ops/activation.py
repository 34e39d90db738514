"""Elementwise activations: IBP rule, CROWN linear relaxation and alpha-CROWN parameters.

The CROWN relaxations are the standard ones (as in auto_LiRPA, so results can be compared):

* ReLU / LeakyReLU(s), pre-activation bounds [l, u]. Stable neurons are exact (slope 1 or s).
  Unstable: upper bound is the chord through (l, f(l)) and (u, f(u)); lower bound passes
  through 0 with slope 1 when the chord slope exceeds 1/2 (i.e. u > -l), else slope s
  ("adaptive" lower slope). alpha-CROWN optimises the lower slope in [s, 1].
* Tanh / Sigmoid (S-shaped, inflection at 0, convex left of it, concave right of it):
  u <= 0: upper = chord, lower = tangent at the midpoint;
  l >= 0: lower = chord, upper = tangent at the midpoint;
  l < 0 < u: lower = chord if its slope is below f'(l), else the tangent at the point d_l <= 0
  whose tangent passes below (g, f(g)), g = u rounded up to the next multiple of 0.01
  (a precomputed table, as auto_LiRPA does); the upper bound is the mirror image.
  alpha-CROWN optimises the tangent points inside the ranges where the tangent stays sound.
  Narrow boxes (u - l <= `NARROW_WIDTH`, where a chord's slope is mostly rounding noise) use
  the tangent at the midpoint m on both sides with the Taylor remainder
  max|f''| (u - l)^2 / 8 as an explicit offset: nearly exact, and valid for any width.

Floating point (see `spvt_rl.bounds.rounding`): IBP images f(l), f(u) move outward by the
error bound of torch's tanh/sigmoid; every relaxation line of an unstable neuron moves outward
(its intercept) by a bound on the rounding of its slope, intercept and function values, so each
line is a bound of the real function for every real x in the box. Stable ReLU lines are exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from spvt_rl.bounds.ops.base import Interval, Op
from spvt_rl.bounds.rounding import TRANSCENDENTAL_ULPS, round_down, round_up, unit

_TABLE_STEP = 0.01
_TABLE_LIMIT = 500.0
#: Boxes at most this wide get the midpoint tangent with its Taylor remainder.
NARROW_WIDTH = 1e-6
#: Upper bounds on max |f''| over the reals: tanh 4 / (3 sqrt 3) = 0.76980, sigmoid
#: sqrt(3) / 18 = 0.096225.
_CURVATURE = {"tanh": 0.7699, "sigmoid": 0.09623}


@dataclass
class Relaxation:
    """y >= lw * x + lb and y <= uw * x + ub for x in the pre-activation box (None means 0)."""

    lw: Tensor
    lb: Tensor | None
    uw: Tensor
    ub: Tensor | None


@dataclass
class ActivationOp(Op):
    """A monotone elementwise nonlinearity."""

    #: Interval that contains every output (used to clip the final bounds).
    natural_range: tuple[float | None, float | None] = (None, None)
    #: Position of the batch dimension in this op's alpha-CROWN parameter tensor.
    alpha_batch_dim = 0

    def fn(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def ibp(self, bounds: Interval) -> Interval:
        lo, hi = bounds
        return self.fn(lo), self.fn(hi)

    def relax(self, lo: Tensor, hi: Tensor) -> Relaxation:
        raise NotImplementedError

    # --- alpha-CROWN -------------------------------------------------------------------------
    def alpha_init(self, lo: Tensor, hi: Tensor, rows: int) -> Tensor | None:
        """Initial optimisable parameters for `rows` rows (the CROWN choice), or None."""
        return None

    def alpha_project(self, lo: Tensor, hi: Tensor, alpha: Tensor) -> None:
        """Clamp `alpha` (in place) to the range where the relaxation stays sound."""

    def relax_alpha(self, lo: Tensor, hi: Tensor, alpha: Tensor) -> Relaxation:
        """Relaxation with per-row parameters: tensors broadcastable to [B, R, *shape]."""
        raise NotImplementedError


@dataclass
class ReLUOp(ActivationOp):
    """ReLU (negative_slope 0) or LeakyReLU with 0 <= negative_slope <= 1."""

    negative_slope: float = 0.0

    def fn(self, x: Tensor) -> Tensor:
        if self.negative_slope == 0.0:
            return torch.relu(x)
        return torch.nn.functional.leaky_relu(x, self.negative_slope)

    def ibp(self, bounds: Interval) -> Interval:
        lo, hi = bounds
        if self.negative_slope in (0.0, 1.0):
            return self.fn(lo), self.fn(hi)  # exact
        return round_down(self.fn(lo), 1.0), round_up(self.fn(hi), 1.0)

    def _upper(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        s = self.negative_slope
        lo_r = lo.clamp(max=0)
        # (the chord to a point right of u, when the box is within 1e-8 of 0, is still above
        # the convex function on [l, u]: sound, and it avoids a 0/0)
        hi_r = torch.maximum(hi.clamp(min=0), lo_r + 1e-8)
        uw = (hi_r - s * lo_r) / (hi_r - lo_r)
        ub = -lo_r * uw + s * lo_r
        # the rounding of uw and ub moves the line by at most a few u (|l| + |u|)
        fi = torch.finfo(lo.dtype)
        ub = ub + 8 * unit(lo.dtype) * (hi_r - lo_r) + fi.tiny
        return uw, ub

    def relax(self, lo: Tensor, hi: Tensor) -> Relaxation:
        s = self.negative_slope
        uw, ub = self._upper(lo, hi)
        one = torch.ones_like(uw)
        leak = torch.full_like(uw, s)
        lw = torch.where(uw > 0.5, one, leak)
        # stable neurons: exactly the identity (l >= 0) or the leak (u <= 0)
        active, dead = lo >= 0, hi <= 0
        lw = torch.where(active, one, torch.where(dead, leak, lw))
        uw = torch.where(active, one, torch.where(dead, leak, uw))
        ub = torch.where(active | dead, torch.zeros_like(ub), ub)
        return Relaxation(lw, None, uw, ub)

    def alpha_init(self, lo: Tensor, hi: Tensor, rows: int) -> Tensor:
        lw = self.relax(lo, hi).lw.detach()
        return lw.unsqueeze(1).expand(lw.shape[0], rows, *lw.shape[1:]).clone()

    def alpha_project(self, lo: Tensor, hi: Tensor, alpha: Tensor) -> None:
        alpha.data.clamp_(self.negative_slope, 1.0)

    def relax_alpha(self, lo: Tensor, hi: Tensor, alpha: Tensor) -> Relaxation:
        base = self.relax(lo, hi)
        unstable = ((lo < 0) & (hi > 0)).unsqueeze(1)
        lw = torch.where(unstable, alpha, base.lw.unsqueeze(1))
        return Relaxation(lw, None, base.uw.unsqueeze(1), base.ub.unsqueeze(1))


class _TangentTable:
    """Tangent points of an S-shaped function on the grid g_i = 0.01 i, solved on demand.

    lower[i] <= 0 is the largest point whose tangent lies below f at g_i (so that tangent is a
    lower bound of f on (-inf, g_i]); upper[i] >= 0 the smallest point whose tangent lies above
    f at -g_i. Solved by bisection in float64 (the tangent line at d, evaluated at g, is
    monotone in d) and cached, so each grid point is solved once per process.
    """

    size = int(_TABLE_LIMIT / _TABLE_STEP) + 5

    def __init__(self, name: str) -> None:
        self.f, self.df = _FUNCTIONS[name]
        self.values = {
            "lower": torch.full((self.size,), float("nan"), dtype=torch.float64),
            "upper": torch.full((self.size,), float("nan"), dtype=torch.float64),
        }

    def _solve(self, which: str, g: Tensor) -> Tensor:
        f, df = self.f, self.df
        if which == "lower":  # largest d <= 0 with tangent(d) <= f at g

            def ok(d: Tensor) -> Tensor:
                return df(d) * (g - d) + f(d) <= f(g)

            bad, good = torch.zeros_like(g), -torch.ones_like(g)
        else:  # smallest d >= 0 with tangent(d) >= f at -g

            def ok(d: Tensor) -> Tensor:
                return df(d) * (-g - d) + f(d) >= f(-g)

            bad, good = torch.zeros_like(g), torch.ones_like(g)
        while not bool(ok(good).all()):
            good = torch.where(ok(good), good, 2 * good)
        for _ in range(64):  # the bracket is at most a few units wide: float64 resolution
            mid = (bad + good) / 2
            fine = ok(mid)
            good, bad = torch.where(fine, mid, good), torch.where(fine, bad, mid)
        return good

    def lookup(self, which: str, index: Tensor) -> Tensor:
        """Tangent points for grid indices `index` (any shape/device), float64 on CPU first."""
        uniq, inverse = torch.unique(index, return_inverse=True)
        uniq_cpu = uniq.cpu()
        table = self.values[which]
        missing = uniq_cpu[torch.isnan(table[uniq_cpu])]
        if missing.numel():
            table[missing] = self._solve(which, _TABLE_STEP * missing.to(torch.float64))
        return table[uniq_cpu].to(index.device)[inverse]


_TABLES: dict[str, _TangentTable] = {}


def _lookup(name: str, which: str, bound: Tensor) -> tuple[Tensor, Tensor]:
    """Tangent point for the grid point just above `bound` (>= 0), and whether it is in range."""
    table = _TABLES.setdefault(name, _TangentTable(name))
    with torch.no_grad():
        index = (bound / _TABLE_STEP).to(torch.long).clamp(min=0) + 1
        in_range = index < table.size
        index = index.clamp(max=table.size - 1)
        exact = table.lookup(which, index)
        values = exact.to(bound.dtype)
        if bound.dtype != exact.dtype:  # round towards the valid side (left for the lower
            # tangent point, right for the upper one)
            toward = torch.full_like(values, -torch.inf if which == "lower" else torch.inf)
            off = values.double() > exact if which == "lower" else values.double() < exact
            values = torch.where(off, torch.nextafter(values, toward), values)
    return values, in_range


def _tanh(x: Tensor) -> Tensor:
    return torch.tanh(x)


def _dtanh(x: Tensor) -> Tensor:
    return 1 - torch.tanh(x).square()


def _dsigmoid(x: Tensor) -> Tensor:
    s = torch.sigmoid(x)
    return s * (1 - s)


_FUNCTIONS = {"tanh": (_tanh, _dtanh), "sigmoid": (torch.sigmoid, _dsigmoid)}


@dataclass
class SShapedOp(ActivationOp):
    """Tanh or Sigmoid: convex on (-inf, 0], concave on [0, inf), increasing."""

    name: str = "tanh"
    alpha_batch_dim = 1
    #: Use the midpoint tangent when it is a valid and smoother choice for l < 0 < u
    #: (auto_LiRPA's newest default, "smoothness enhancement"); off reproduces the
    #: relaxation of auto_LiRPA 0.3 / 2025 releases.
    smooth: bool = False

    def fn(self, x: Tensor) -> Tensor:
        return _FUNCTIONS[self.name][0](x)

    def dfn(self, x: Tensor) -> Tensor:
        return _FUNCTIONS[self.name][1](x)

    def ibp(self, bounds: Interval) -> Interval:
        lo, hi = bounds
        a, b = self.natural_range
        y_lo = round_down(self.fn(lo), TRANSCENDENTAL_ULPS).clamp(min=a)
        y_hi = round_up(self.fn(hi), TRANSCENDENTAL_ULPS).clamp(max=b)
        return y_lo, y_hi

    def _cases(self, lo: Tensor, hi: Tensor) -> dict[str, Tensor]:
        f, df = self.fn, self.dfn
        y_lo, y_hi = f(lo), f(hi)
        width = hi - lo
        # (narrow boxes, 0 width included, take the Taylor lines: any finite slope here)
        k = (y_hi - y_lo) / torch.where(width > 0, width, torch.ones_like(width))
        mid = (lo + hi) / 2
        neg, pos = hi <= 0, lo >= 0
        both = ~(neg | pos)
        d_l, ok_l = _lookup(self.name, "lower", hi)
        d_u, ok_u = _lookup(self.name, "upper", -lo)
        with torch.no_grad():
            chord_l = pos | (both & (k < df(lo)))
            chord_u = neg | (both & (k < df(hi)))
            mid_l = neg.clone()
            mid_u = pos.clone()
            if self.smooth:
                # only where the table holds the tangent point: beyond it, d_l / d_u are the
                # last table entry, which is no valid bound for the midpoint test
                mid_l |= both & ok_l & (d_l >= mid)
                mid_u |= both & ok_u & (d_u < mid)
                chord_l &= ~mid_l
                chord_u &= ~mid_u
            # Beyond the table (|bound| > 500) use the constant bounds f(l) <= y <= f(u).
            flat_l = both & ~chord_l & ~mid_l & ~ok_l
            flat_u = both & ~chord_u & ~mid_u & ~ok_u
            narrow = width <= NARROW_WIDTH
        return dict(
            y_lo=y_lo, y_hi=y_hi, k=k, mid=mid, d_l=d_l, d_u=d_u, both=both,
            chord_l=chord_l, chord_u=chord_u, mid_l=mid_l, mid_u=mid_u,
            flat_l=flat_l, flat_u=flat_u, narrow=narrow, width=width,
        )  # fmt: skip

    def _lines(
        self, c: dict[str, Tensor], lo: Tensor, hi: Tensor, t_l: Tensor, t_u: Tensor
    ) -> Relaxation:
        f, df = self.fn, self.dfn
        k, y_lo, y_hi, narrow = c["k"], c["y_lo"], c["y_hi"], c["narrow"]
        chord_b = y_lo - k * lo
        # narrow boxes: the midpoint tangent on both sides, offset by the Taylor remainder
        t_l = torch.where(narrow, c["mid"], t_l)
        t_u = torch.where(narrow, c["mid"], t_u)
        s_l, s_u = df(t_l), df(t_u)
        lw = torch.where(c["chord_l"] & ~narrow, k, s_l)
        lb = torch.where(c["chord_l"] & ~narrow, chord_b, f(t_l) - s_l * t_l)
        uw = torch.where(c["chord_u"] & ~narrow, k, s_u)
        ub = torch.where(c["chord_u"] & ~narrow, chord_b, f(t_u) - s_u * t_u)
        zero = torch.zeros((), dtype=lo.dtype, device=lo.device)
        flat_l, flat_u = c["flat_l"] & ~narrow, c["flat_u"] & ~narrow
        lw = torch.where(flat_l, zero, lw)
        lb = torch.where(flat_l, y_lo, lb)
        uw = torch.where(flat_u, zero, uw)
        ub = torch.where(flat_u, y_hi, ub)
        taylor = torch.where(narrow, _CURVATURE[self.name] / 8 * c["width"].square(), zero)
        # Rounding (u the unit roundoff): a stored line (w, b) meant as the tangent at t is
        # f(t) + f'(t) (x - t) up to |f~(t) - f(t)| <= 16u (|f| <= 1), |w - f'(t)| |x - t|
        # <= 34u |x - t| (tanh: 1 - tanh^2; sigmoid: s (1 - s)) and the intercept's rounding
        # u (1 + 2 |w t|); a chord (t = l) is the true chord up to 56u + 2u |k l| (its end
        # values, slope and intercept). |x - t| <= max(u - t, t - l) for x in the box.
        u = unit(lo.dtype)
        tiny = torch.finfo(lo.dtype).tiny

        def slack(w: Tensor, t: Tensor, chord: Tensor) -> Tensor:
            t = torch.where(chord, lo, t)
            dist = torch.maximum(hi - t, t - lo)
            return u * (64 + 34 * dist + 2 * w.abs() * (t.abs() + lo.abs())) + tiny

        eps_l = slack(lw, t_l, c["chord_l"] & ~narrow)
        eps_u = slack(uw, t_u, c["chord_u"] & ~narrow)
        return Relaxation(lw, lb - (taylor + eps_l), uw, ub + (taylor + eps_u))

    def relax(self, lo: Tensor, hi: Tensor) -> Relaxation:
        c = self._cases(lo, hi)
        t_l = torch.where(c["mid_l"], c["mid"], c["d_l"])
        t_u = torch.where(c["mid_u"], c["mid"], c["d_u"])
        return self._lines(c, lo, hi, t_l, t_u)

    # alpha: [2, B, R, *shape] = (tangent point of the lower line, of the upper line)
    def alpha_init(self, lo: Tensor, hi: Tensor, rows: int) -> Tensor:
        c = self._cases(lo, hi)
        t_l = torch.where(c["mid_l"], c["mid"], c["d_l"]).detach()
        t_u = torch.where(c["mid_u"], c["mid"], c["d_u"]).detach()
        t = torch.stack([t_l, t_u]).unsqueeze(2)
        return t.expand(2, t.shape[1], rows, *t.shape[3:]).clone()

    def _alpha_limits(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, ...]:
        with torch.no_grad():
            c = self._cases(lo, hi)
            both = c["both"]
            # lower tangent: anywhere in [l, u] when u <= 0 (convex); at or left of d_l when
            # l < 0 < u (valid against f(g) and convexity); upper tangent symmetric.
            l_min = torch.where(both, torch.minimum(lo, c["d_l"]), lo)
            l_max = torch.where(both, c["d_l"], hi)
            u_min = torch.where(both, c["d_u"], lo)
            u_max = torch.where(both, torch.maximum(hi, c["d_u"]), hi)
        return l_min, l_max, u_min, u_max

    def alpha_project(self, lo: Tensor, hi: Tensor, alpha: Tensor) -> None:
        l_min, l_max, u_min, u_max = (x.unsqueeze(1) for x in self._alpha_limits(lo, hi))
        alpha.data[0] = torch.maximum(torch.minimum(alpha.data[0], l_max), l_min)
        alpha.data[1] = torch.maximum(torch.minimum(alpha.data[1], u_max), u_min)

    def relax_alpha(self, lo: Tensor, hi: Tensor, alpha: Tensor) -> Relaxation:
        c = {k: v.unsqueeze(1) for k, v in self._cases(lo, hi).items()}
        return self._lines(c, lo.unsqueeze(1), hi.unsqueeze(1), alpha[0], alpha[1])


def tanh_op(inputs: tuple[int, ...], shape: tuple[int, ...], path: str) -> SShapedOp:
    return SShapedOp(inputs, shape, path, natural_range=(-1.0, 1.0), name="tanh")


def sigmoid_op(inputs: tuple[int, ...], shape: tuple[int, ...], path: str) -> SShapedOp:
    return SShapedOp(inputs, shape, path, natural_range=(0.0, 1.0), name="sigmoid")
