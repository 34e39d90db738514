"""Floating point in the soundness argument: rounding budgets and outward rounding.

A bound the engine returns must hold for the *real-number* network (the module's weights and
literals as exact real numbers), not only for the network as torch evaluates it. Every
concretised bound therefore carries a rigorous budget for the rounding of the arithmetic that
produced it, in the bound dtype's unit roundoff u = eps / 2 (float64: 2^-53, float32: 2^-24).

The facts used (standard error analysis, round-to-nearest, no fused shortcuts assumed):
  * one +, -, * or / errs by at most u |result|;
  * a dot product / matmul / convolution of length n, in any summation order, errs by at most
    gamma_n sum_i |a_i| |b_i|, gamma_n = n u / (1 - n u);
  * torch's tanh / sigmoid / exp are within a few ulps (SLEEF/glibc on a CPU, CUDA's libdevice)
    of the real function: they move outward by `TRANSCENDENTAL_ULPS` (as in the interval
    dynamics);
  * products that underflow err by at most 2^-1075 each in absolute terms: every bound also
    moves by the smallest normal number, far more than all of them together.

So with m = max(|lo|, |hi|) the magnitude of an op's input box, an affine op y = W x + b errs,
in its IBP image and in every backward (CROWN) step through it, by at most
gamma_n (|W| m + |b|) per unit of |coefficient|: the op's *budget vector* (`AffineOp.budget`).
A backward pass adds |A| . budget at every step (A the coefficients it multiplies), the
concretisation over the input box adds gamma_n |A| . m, and the result moves outward by the
total; IBP images move outward by the budget vector itself. Constants that are not exactly
representable as they are used (the reciprocal of a divisor, an eval BatchNorm's folded scale)
carry their own error bound into the same vector. `gamma` keeps 8 spare operations and 1 %
slack, so the handful of additions around each product and the rounding of the budget
arithmetic itself are covered too.

The products must be IEEE products in the bound dtype: on a GPU, float32 bounds need TF32
off (`torch.backends.cuda.matmul.allow_tf32` and `torch.backends.cudnn.allow_tf32`), or the
float32 budget does not hold; float64 is unaffected. Constant subexpressions that do not
depend on the inputs are evaluated once by the probe forward in the module's dtype (as the
module itself computes them); literals and buffers used directly are exact.
"""

from __future__ import annotations

import torch
from torch import Tensor

from spvt_rl.dynamics.interval import TRANSCENDENTAL_ULPS, round_down, round_up

__all__ = [
    "TRANSCENDENTAL_ULPS",
    "gamma",
    "magnitude",
    "round_down",
    "round_up",
    "unit",
    "widen",
]


def unit(dtype: torch.dtype) -> float:
    """Unit roundoff u = eps / 2 of a floating dtype."""
    return torch.finfo(dtype).eps / 2


def gamma(n: int, dtype: torch.dtype) -> float:
    """An upper bound on gamma_n = n u / (1 - n u), with 8 spare operations and 1 % slack."""
    nu = (int(n) + 8) * unit(dtype)
    if nu >= 0.5:
        raise ValueError(f"a sum of {n} terms is too long for a rounding budget in {dtype}")
    return 1.01 * nu / (1 - nu)


def magnitude(lo: Tensor, hi: Tensor) -> Tensor:
    """max(|lo|, |hi|): a bound on |x| for x in the box."""
    return torch.maximum(lo.abs(), hi.abs())


def widen(lo: Tensor, hi: Tensor, budget: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """[lo - budget, hi + budget] rounded outward (the subtraction itself rounds)."""
    if budget is not None:
        lo, hi = lo - budget, hi + budget
    return round_down(lo, 1.0), round_up(hi, 1.0)
