"""The dynamics-only reach: sound boxes when every step may take any action in the range.

What ANY controller gets from the task's interval dynamics (the controller-output range,
`task.output_range`, at every step; state splitting applies, with the same union of pieces as
`spvt_rl.verify.reach`). `spvt_rl.verify.vacuity` draws
the dynamics-only line from it, and `spvt_rl.verify.reach` stops bounding a state once the
dynamics alone keep its box safe to the horizon.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from spvt_rl.tasks.base import Task
from spvt_rl.verify import split


@dataclass
class DynamicsOnlyReach:
    """State boxes [K+1, B, state_dim] when every step may take any action in [-1, 1], and the
    verified-step count per sample [B] (same convention as `ReachResult`; unsafe boxes freeze)."""

    lower: Tensor
    upper: Tensor
    verified_steps: Tensor


def full_action_box(task: Task, n: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """The whole controller-output range (`task.output_range`, [-1, 1]) for n samples; `reach`
    refuses controllers whose output is not bounded to it, so this box holds every action."""
    low, high = task.output_range
    ones = like.new_ones(n, task.action_dim)
    return ones * float(low), ones * float(high)


def dynamics_only_step(task: Task, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Next state boxes [B, n] under any action in the full range."""
    return task.step_bounds(lo, hi, *full_action_box(task, lo.shape[0], lo))


def safe_rows(task: Task, lo: Tensor, hi: Tensor) -> Tensor:
    """Bool [B]: boxes [lo, hi] that are finite and inside the safe set (a NaN or infinite
    bound never counts as safe)."""
    finite = torch.isfinite(lo).all(dim=1) & torch.isfinite(hi).all(dim=1)
    return task.box_is_safe(lo, hi) & finite


def dynamics_only_reach(
    task: Task,
    s0_lo: Tensor,
    s0_hi: Tensor,
    K: int,
    *,
    split_widths: Sequence[float | None] | None = None,
    max_pieces: int = split.DEFAULT_MAX_PIECES,
) -> DynamicsOnlyReach:
    """K steps of sound boxes from [s0_lo, s0_hi] with the action box the full range; with
    `split_widths` each sample's set is a union of pieces as in `reach`."""
    widths = split.check_split(split_widths, task.state_dim, max_pieces)
    lo, hi = s0_lo, s0_hi
    batch = lo.shape[0]
    active = safe_rows(task, lo, hi)
    steps = torch.where(active, 0, -1).to(torch.long)
    los, his = [lo], [hi]
    rows = active.nonzero(as_tuple=True)[0]
    if widths is None:
        pieces = (lo[rows], hi[rows], rows)
    else:
        p_lo, p_hi, local = split.split_boxes(lo[rows], hi[rows], widths, max_pieces)
        pieces = (p_lo, p_hi, rows[local])
    with torch.no_grad():
        for k in range(int(K)):
            p_lo, p_hi, owner = pieces
            if owner.numel():
                n_lo, n_hi = dynamics_only_step(task, p_lo, p_hi)
                idx = torch.unique(owner)
                ok = split.all_pieces_safe(safe_rows(task, n_lo, n_hi), owner, batch)[idx]
                h_lo, h_hi = split.merge_pieces(n_lo, n_hi, owner, batch)
                lo, hi = lo.index_copy(0, idx, h_lo[idx]), hi.index_copy(0, idx, h_hi[idx])
                steps[idx[ok]] = k + 1
                active[idx[~ok]] = False
                keep = active[owner]
                pieces = (n_lo[keep], n_hi[keep], owner[keep])
                if widths is not None and k + 1 < int(K):
                    pieces = split.regrid(*pieces, widths, max_pieces)
            los.append(lo)
            his.append(hi)
    return DynamicsOnlyReach(torch.stack(los), torch.stack(his), steps)
