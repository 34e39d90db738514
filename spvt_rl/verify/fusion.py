"""Bounding the perception-control composition, through the fused dense chain where it is exact.

`spvt_rl.models.closed_loop.FusedPerceptionController` equals controller(generator(z, c)) only
on boxes where its ReLU preconditions hold (z >= -C, every pixel >= -C_p). This module checks
them on every box with a cheap IBP pass on the generator (a sound lower bound on its image)
and bounds the rows that pass on the fused module (fast dense-chain pass) and the others on the
plain `PerceptionController`: a fused bound is never used where it could describe another
function.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from spvt_rl.bounds import InputRows, compute_bounds
from spvt_rl.models.closed_loop import FusedPerceptionController


def fusion_holds(
    module: FusedPerceptionController, lower: Sequence[Tensor], upper: Sequence[Tensor]
) -> Tensor:
    """Bool [B]: the fused module equals the plain composition on box b (z, condition)."""
    with torch.no_grad():
        image_lo, _ = compute_bounds(module.generator, tuple(lower), tuple(upper), method="ibp")
    return module.holds(lower[0], image_lo)


def _bound(
    module: nn.Module,
    lower: tuple[Tensor, ...],
    upper: tuple[Tensor, ...],
    method: str,
    rows: InputRows | None,
    options: dict[str, Any],
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    if rows is None:
        lo, hi = compute_bounds(module, lower, upper, method=method, **options)
        return lo, hi, None, None
    return compute_bounds(module, lower, upper, method=method, input_rows=rows, **options)


def bound_composition(
    module: nn.Module,
    lower: Sequence[Tensor],
    upper: Sequence[Tensor],
    method: str,
    rows: InputRows | None = None,
    **options: Any,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """(lb, ub, row_lb, row_ub) of `module` over the boxes (row bounds None without `rows`).

    A `FusedPerceptionController` bounds the boxes where `fusion_holds` and hands the others
    to its plain composition; any other module is bounded as it is."""
    lower, upper = tuple(lower), tuple(upper)
    if not isinstance(module, FusedPerceptionController):
        return _bound(module, lower, upper, method, rows, options)
    ok = fusion_holds(module, lower, upper)
    if bool(ok.all()):
        return _bound(module, lower, upper, method, rows, options)
    if not bool(ok.any()):
        return _bound(module.plain, lower, upper, method, rows, options)
    parts = []
    for mod, idx in ((module, ok.nonzero()[:, 0]), (module.plain, (~ok).nonzero()[:, 0])):
        lo = tuple(t.index_select(0, idx) for t in lower)
        hi = tuple(t.index_select(0, idx) for t in upper)
        parts.append((idx, _bound(mod, lo, hi, method, rows, options)))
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
