"""Node types of the bound graph and the conventions every op follows.

Shapes: a node's `shape` is its per-sample shape (no batch dimension). Interval bounds are
tensors `[B, *shape]`. A linear-bound coefficient tensor `A` has shape `[Bx, R, *shape]`, where
`R` counts the linear functions ("rows") being bounded and `Bx` is `B`, or 1 while `A` is still
the same for every sample (then it broadcasts and the work is shared across the batch).

Backward (CROWN) propagation always computes *lower* bounds of the rows: an upper bound of
`c . y` is minus the lower bound of `-c . y`. So a relaxation needs only one rule: positive
coefficients take the lower linear bound of an activation, negative ones its upper bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

Interval = tuple[Tensor, Tensor]


@dataclass
class Op:
    """One node of the bound graph: its input node indices and per-sample output shape."""

    inputs: tuple[int, ...]
    shape: tuple[int, ...]
    path: str  # where it comes from in the traced module, for error messages

    def ibp(self, *bounds: Interval) -> Interval:
        raise NotImplementedError


@dataclass
class InputOp(Op):
    """The `index`-th positional input of the module (a box per sample)."""

    index: int = 0


@dataclass
class ConstantOp(Op):
    """A value that does not depend on the inputs (per-sample shape, shared by the batch)."""

    value: Tensor | None = None

    def ibp(self) -> Interval:  # pragma: no cover - constants are seeded, never propagated
        raise RuntimeError("constants are not propagated")


class AffineOp(Op):
    """An op that is affine in its inputs: exact IBP rule and exact backward rule."""

    def backward(self, A: Tensor) -> tuple[list[Tensor | None], Tensor | None]:
        """Coefficients on each input for the rows `A . y`, plus the constant term `[Bx, R]`."""
        raise NotImplementedError

    def budget(self, mags: list[Tensor]) -> Tensor | None:
        """Rounding budget [B, *shape] per unit |coefficient| of this op's output, given
        bounds `mags` on the magnitudes of its inputs (see `spvt_rl.bounds.rounding`): its
        IBP image and each backward step through it err by at most this (times |A|).
        None: the op is exact (it only moves values)."""
        return None


def flat_sum(x: Tensor, start: int = 2) -> Tensor:
    """Sum over all dimensions from `start` on (the per-sample feature dimensions of `A`)."""
    return x.flatten(start).sum(-1) if x.dim() > start else x


def row_dot(A: Tensor, M: Tensor) -> Tensor:
    """A . M per sample and row, as one product: rows A [Bx, R, *shape] and one vector per
    sample M [Bm, *shape] (Bx and Bm each 1 or B) -> [max(Bx, Bm), R]."""
    A2 = A.flatten(2)
    M2 = M.flatten(1)
    if A2.shape[0] == 1:
        return M2 @ A2[0].T
    if M2.shape[0] == 1:
        return A2 @ M2[0]
    return torch.bmm(A2, M2.unsqueeze(-1)).squeeze(-1)


def abs_dot(A: Tensor, M: Tensor) -> Tensor:
    """|A| . M per sample and row (the rounding budgets' products); see `row_dot`."""
    return row_dot(A.abs(), M)


def concretize(A: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """min over the box [lo, hi] of the rows A . x, per sample: A . c - |A| . r -> [B, R].

    `A` is [Bx, R, *shape] (Bx = 1: the same rows for every sample), `lo`/`hi` [B, *shape].
    """
    c = ((lo + hi) / 2).flatten(1)
    rad = ((hi - lo) / 2).flatten(1)
    A2 = A.flatten(2)
    if A2.shape[0] == 1:
        return (c @ A2[0].T) - (rad @ A2[0].abs().T)
    return torch.bmm(A2, c.unsqueeze(-1)).squeeze(-1) - torch.bmm(
        A2.abs(), rad.unsqueeze(-1)
    ).squeeze(-1)
