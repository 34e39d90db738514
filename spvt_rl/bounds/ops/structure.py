"""Ops that only move values around: reshape, concatenation, sums of inputs."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from spvt_rl.bounds.ops.base import AffineOp, Interval
from spvt_rl.bounds.rounding import gamma


@dataclass
class ReshapeOp(AffineOp):
    """Per-sample reshape (view/reshape/flatten/unsqueeze/squeeze keeping the batch first)."""

    in_shape: tuple[int, ...] = ()

    def forward(self, x: Tensor) -> Tensor:
        return x.reshape(x.shape[0], *self.shape)

    def ibp(self, bounds: Interval) -> Interval:
        lo, hi = bounds
        return lo.reshape(lo.shape[0], *self.shape), hi.reshape(hi.shape[0], *self.shape)

    def backward(self, A: Tensor) -> tuple[list[Tensor | None], Tensor | None]:
        return [A.reshape(*A.shape[:2], *self.in_shape)], None


@dataclass
class ConcatOp(AffineOp):
    """torch.cat along per-sample dimension `dim` (the batch dimension excluded)."""

    dim: int = 0
    sizes: tuple[int, ...] = ()

    def forward(self, *xs: Tensor) -> Tensor:
        return torch.cat(xs, dim=self.dim + 1)

    def ibp(self, *bounds: Interval) -> Interval:
        return (
            torch.cat([b[0] for b in bounds], dim=self.dim + 1),
            torch.cat([b[1] for b in bounds], dim=self.dim + 1),
        )

    def backward(self, A: Tensor) -> tuple[list[Tensor | None], Tensor | None]:
        return list(torch.split(A, list(self.sizes), dim=self.dim + 2)), None


@dataclass
class SumOp(AffineOp):
    """y = sum_i sign_i * x_i of same-shaped inputs (residual `+`, `-`)."""

    signs: tuple[float, ...] = ()

    def forward(self, *xs: Tensor) -> Tensor:
        return sum(s * x for s, x in zip(self.signs, xs))

    def ibp(self, *bounds: Interval) -> Interval:
        lo = hi = 0
        for s, (b_lo, b_hi) in zip(self.signs, bounds):
            if s >= 0:
                lo, hi = lo + s * b_lo, hi + s * b_hi
            else:
                lo, hi = lo + s * b_hi, hi + s * b_lo
        return lo, hi

    def backward(self, A: Tensor) -> tuple[list[Tensor | None], Tensor | None]:
        return [A if s == 1 else A * s for s in self.signs], None

    def budget(self, mags: list[Tensor]) -> Tensor:
        # signs are +-1 (exact); the sum of k terms rounds, in IBP and in the accumulation
        total = sum(abs(s) * m for s, m in zip(self.signs, mags))
        return gamma(2 * len(self.signs), total.dtype) * total
