"""Bounding the perception-control composition, through the fused dense chain where it is exact.

`spvt_rl.models.closed_loop.FusedPerceptionController` equals controller(generator(z, c)) only
on boxes where its ReLU preconditions hold (z >= -C, every pixel p_i >= -C_i). For every batch
this module takes a cheap IBP pass on the generator (a sound lower bound on its image), fits
the pixel offsets C_i to it, checks the preconditions per box, and bounds the boxes that pass
on the fused module (fast dense-chain pass) and the others on the plain `PerceptionController`:
a fused bound is never used where it could describe another function.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from spvt_rl.bounds import InputRows, compute_bounds
from spvt_rl.models.closed_loop import FusedPerceptionController

#: methods bounded through the fused chain: those with CROWN intermediate bounds, where the
#: dense-chain pass is 3-4x faster; with IBP intermediates (ibp, crown-ibp) the generic pass
#: is as fast already (about 1 ms per state on the lane-sized pair) and the plain one is used
FUSED_METHODS = ("crown", "alpha-crown")


def fusion_holds(
    module: FusedPerceptionController, lower: Sequence[Tensor], upper: Sequence[Tensor]
) -> Tensor:
    """Bool [B]: the fused module equals the plain composition on box b (z, condition)."""
    return module.holds(lower[0], _image_lower(module, lower, upper))


def _image_lower(module: FusedPerceptionController, lower, upper) -> Tensor:
    """A sound lower bound on the generator's image over the boxes (IBP, cheap)."""
    with torch.no_grad():
        image_lo, _ = compute_bounds(module.generator, tuple(lower), tuple(upper), method="ibp")
    return image_lo


def _bound(
    module: nn.Module,
    lower: tuple[Tensor, ...],
    upper: tuple[Tensor, ...],
    method: str,
    rows: InputRows | None,
    options: dict[str, Any],
    *,
    in_float64: bool = False,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """(lb, ub, row_lb, row_ub) from one `compute_bounds` pass. `in_float64` (the fused pass):
    float32 boxes are bounded in float64 and rounded outward back. In float32 the fused chain's
    larger terms (the offsets C and C_i times the weights) would widen the rounding budgets
    (~0.03 on a lane-sized pair); in float64 it is the generic float32 bound or tighter, and
    still 1.5x faster."""
    dtype = lower[0].dtype
    if in_float64 and dtype == torch.float32:
        wide = torch.float64
        lo64 = tuple(t.to(wide) for t in lower)
        hi64 = tuple(t.to(wide) for t in upper)
        if rows is not None:
            weights = tuple(None if w is None else w.to(wide) for w in rows.weights)
            rows = InputRows(rows.index, weights)
        res = _bound(module, lo64, hi64, method, rows, options)
        return tuple(  # type: ignore[return-value]
            None if r is None else _outward(r, dtype, down=k % 2 == 0) for k, r in enumerate(res)
        )
    if rows is None:
        lo, hi = compute_bounds(module, lower, upper, method=method, **options)
        return lo, hi, None, None
    return compute_bounds(module, lower, upper, method=method, input_rows=rows, **options)


def _outward(x: Tensor, dtype: torch.dtype, down: bool) -> Tensor:
    """x (float64) in `dtype`, rounded outward (down for a lower bound, up for an upper one):
    the nearest value, moved one ulp where it lies on the wrong side (the move is an exact
    float addition of that ulp, so gradients pass unchanged)."""
    y = x.to(dtype)
    with torch.no_grad():
        wrong = y.to(x.dtype) > x if down else y.to(x.dtype) < x
        target = torch.full_like(y, float("-inf") if down else float("inf"))
        step = torch.where(wrong, torch.nextafter(y, target) - y, torch.zeros_like(y))
    return y + step


def bound_composition(
    module: nn.Module,
    lower: Sequence[Tensor],
    upper: Sequence[Tensor],
    method: str,
    rows: InputRows | None = None,
    **options: Any,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """(lb, ub, row_lb, row_ub) of `module` over the boxes (row bounds None without `rows`).

    A `FusedPerceptionController` (with a method in FUSED_METHODS) first fits its pixel
    offsets to the batch's IBP image bound, then bounds the boxes where its precondition
    holds and hands the others (non-finite or huge image bounds, or a latent box beyond
    [-C, C]) to its plain composition (float32 boxes: the fused pass runs in float64, see
    `_bound`); any other module is bounded as it is."""
    lower, upper = tuple(lower), tuple(upper)
    if not isinstance(module, FusedPerceptionController):
        return _bound(module, lower, upper, method, rows, options)
    if method not in FUSED_METHODS:
        return _bound(module.plain, lower, upper, method, rows, options)
    image_lo = _image_lower(module, lower, upper)
    module.fit_pixel_offsets(image_lo)
    ok = module.holds(lower[0], image_lo)
    if bool(ok.all()):
        return _bound(module, lower, upper, method, rows, options, in_float64=True)
    if not bool(ok.any()):
        return _bound(module.plain, lower, upper, method, rows, options)
    parts = []
    for fused, idx in ((True, ok.nonzero()[:, 0]), (False, (~ok).nonzero()[:, 0])):
        lo = tuple(t.index_select(0, idx) for t in lower)
        hi = tuple(t.index_select(0, idx) for t in upper)
        part = module if fused else module.plain
        parts.append((idx, _bound(part, lo, hi, method, rows, options, in_float64=fused)))
    batch = lower[0].shape[0]
    merged: list[Tensor | None] = []
    for k in range(4):
        first = parts[0][1][k]
        if first is None:
            merged.append(None)
            continue
        out = first.new_zeros(batch, *first.shape[1:])
        for idx, res in parts:
            out = out.index_copy(0, idx, res[k])
        merged.append(out)
    return merged[0], merged[1], merged[2], merged[3]
