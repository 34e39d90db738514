"""State-box splitting: the reachable set as a union of small boxes, carried across steps.

CROWN's relaxation of generator + controller loosens quickly with the width of the state box
(on the authors' CARLA models an action bound over a heading box 0.5 degrees wide is about five
times the one over a point). The state is low-dimensional, so a sample's reachable set is kept
as a set of pieces: each piece is stepped on its own (narrow action bounds), and the next set
is the union of the pieces' next boxes. Taking their hull instead would forget how the state
variables move together (on the bicycle tasks a larger heading drifts the cross-track error
further), which is most of the width after ten steps.

So that the count stays bounded, the pieces are put back on a grid before each step
(`regrid`): a grid over the hull of a sample's pieces, each cell shrunk to the hull of its
intersections with the pieces, empty cells dropped. Sound: every point of a piece lies in the
cell that holds it, inside that cell's intersection with the piece.

`split_widths[j]` is the widest cell wanted along state variable j (None: never cut j); a
sample's hull gets ceil(width_j / split_widths[j]) cells along j, at most `max_pieces` in all
(the counts shrink evenly when the grid would be larger).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import Tensor

DEFAULT_MAX_PIECES = 32


def check_split(split_widths: Sequence[float | None] | None, state_dim: int, max_pieces: int):
    """Validate a split spec; returns a [state_dim] tensor of widths (inf: no cut) or None."""
    if split_widths is None:
        return None
    widths = list(split_widths)
    if len(widths) != state_dim:
        raise ValueError(
            f"split_widths needs one entry per state variable ({state_dim}), got {len(widths)}"
        )
    values = [math.inf if w is None else float(w) for w in widths]
    if any(not (v > 0) for v in values):
        raise ValueError(f"split_widths must be positive (or null for no cut), got {widths}")
    if int(max_pieces) < 1:
        raise ValueError(f"max_pieces must be >= 1, got {max_pieces}")
    if all(math.isinf(v) for v in values):
        return None
    return torch.tensor(values, dtype=torch.float64)


def piece_counts(lo: Tensor, hi: Tensor, widths: Tensor, max_pieces: int) -> Tensor:
    """Pieces per state variable for each box, [B, n] long, product <= max_pieces."""
    want = torch.ceil((hi - lo).double() / widths.to(lo.device)).clamp(min=1)
    want = torch.where(torch.isfinite(want), want, torch.ones_like(want))
    cut = (want > 1).sum(dim=1, keepdim=True).clamp(min=1)
    total = want.prod(dim=1, keepdim=True)
    # shrink every cut dimension by the same factor until the grid fits
    factor = torch.clamp(total / max_pieces, min=1.0) ** (1.0 / cut)
    counts = torch.floor(want / factor).clamp(min=1).long()
    while True:
        over = counts.prod(dim=1) > max_pieces
        if not bool(over.any()):
            return counts
        big = counts.argmax(dim=1)
        counts[over, big[over]] -= 1


def split_boxes(
    lo: Tensor, hi: Tensor, widths: Tensor, max_pieces: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Cover each box [lo, hi] ([B, n]) by a grid of pieces: (piece_lo, piece_hi, owner), the
    pieces [P, n] and the index [P] of the box each one belongs to (none for no boxes)."""
    if lo.shape[0] == 0:
        return lo, hi, torch.zeros(0, dtype=torch.long, device=lo.device)
    counts = piece_counts(lo, hi, widths, max_pieces)
    parts_lo, parts_hi, owners = [], [], []
    for combo in torch.unique(counts, dim=0):
        rows = (counts == combo).all(dim=1).nonzero(as_tuple=True)[0]
        box_lo, box_hi = lo.index_select(0, rows), hi.index_select(0, rows)
        cuts = [_cuts(box_lo[:, j], box_hi[:, j], int(c)) for j, c in enumerate(combo.tolist())]
        for cell in itertools.product(*(range(int(c)) for c in combo.tolist())):
            parts_lo.append(torch.stack([cuts[j][i] for j, i in enumerate(cell)], dim=1))
            parts_hi.append(torch.stack([cuts[j][i + 1] for j, i in enumerate(cell)], dim=1))
            owners.append(rows)
    return torch.cat(parts_lo), torch.cat(parts_hi), torch.cat(owners)


def _cuts(lo: Tensor, hi: Tensor, n: int) -> list[Tensor]:
    """n + 1 cut points from lo to hi; the ends are lo and hi exactly."""
    inner = [lo + (hi - lo) * (i / n) for i in range(1, n)]
    return [lo, *[torch.minimum(torch.maximum(c, lo), hi) for c in inner], hi]


def merge_pieces(lo: Tensor, hi: Tensor, owner: Tensor, n_boxes: int) -> tuple[Tensor, Tensor]:
    """The hull of the pieces' boxes per owner: [n_boxes, ...] lower and upper bounds."""
    shape = (n_boxes, *lo.shape[1:])
    index = owner.view(-1, *([1] * (lo.ndim - 1))).expand_as(lo)
    out_lo = lo.new_full(shape, math.inf).scatter_reduce(0, index, lo, "amin")
    out_hi = hi.new_full(shape, -math.inf).scatter_reduce(0, index, hi, "amax")
    return out_lo, out_hi


def all_pieces_safe(piece_ok: Tensor, owner: Tensor, n_boxes: int) -> Tensor:
    """Bool [n_boxes]: every piece of box i is safe (piece_ok [P], owner [P]); a box with no
    piece is True, the caller selects the boxes it stepped."""
    unsafe = torch.zeros(n_boxes, dtype=torch.long, device=owner.device)
    return unsafe.index_add(0, owner, (~piece_ok).long()) == 0


def regrid(
    lo: Tensor, hi: Tensor, owner: Tensor, widths: Tensor, max_pieces: int
) -> tuple[Tensor, Tensor, Tensor]:
    """A cover of each owner's union of pieces ([P, n] boxes, owner [P]) by at most
    `max_pieces` boxes: the grid of `split_boxes` over the owner's hull, each cell shrunk to the
    hull of its intersections with the owner's pieces; cells that meet no piece are dropped.
    Returns (cell_lo, cell_hi, cell_owner), owners in the same numbering as `owner`."""
    if owner.numel() == 0:
        return lo, hi, owner
    owners, local = torch.unique(owner, return_inverse=True)
    n_owners, dim = owners.numel(), lo.shape[1]
    h_lo, h_hi = merge_pieces(lo, hi, local, n_owners)
    c_lo, c_hi, c_local = split_boxes(h_lo, h_hi, widths, max_pieces)
    # the owner's pieces side by side, padded with empty boxes: [n_owners, most pieces, n]
    order = torch.argsort(local, stable=True)
    sorted_local = local[order]
    counts = torch.bincount(sorted_local, minlength=n_owners)
    slot = torch.arange(order.numel(), device=lo.device) - (counts.cumsum(0) - counts)[sorted_local]
    width = int(counts.max())
    pad_lo = lo.new_full((n_owners, width, dim), math.inf)
    pad_hi = hi.new_full((n_owners, width, dim), -math.inf)
    pad_lo = pad_lo.index_put((sorted_local, slot), lo[order])
    pad_hi = pad_hi.index_put((sorted_local, slot), hi[order])
    meet_lo = torch.maximum(c_lo[:, None], pad_lo[c_local])  # [cells, most pieces, n]
    meet_hi = torch.minimum(c_hi[:, None], pad_hi[c_local])
    meets = (meet_lo <= meet_hi).all(dim=2, keepdim=True)
    new_lo = torch.where(meets, meet_lo, math.inf).amin(dim=1)
    new_hi = torch.where(meets, meet_hi, -math.inf).amax(dim=1)
    keep = meets.any(dim=1).squeeze(1)
    return new_lo[keep], new_hi[keep], owners[c_local[keep]]
