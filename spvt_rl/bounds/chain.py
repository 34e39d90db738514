"""Exact fast path of backward CROWN for dense chains (MLPs, such as generator + controller).

For a graph of the form  affine prefix on the inputs -> Dense -> act -> Dense -> act ... ,
CROWN's backward pass multiplies the coefficients by a diagonal relaxation at every
activation. For a *stable* neuron (ReLU with l >= 0 or u <= 0) that diagonal entry is the same
whatever the sign of the coefficient (slope 1, or the leak, or 0), so it can be applied once per
sample instead of once per bounded row. This path keeps, per sample, every pre-activation as an
affine function

    h_k = P_k v_k + q_k,   v_k = [x, a_U(0), ..., a_U(k-1)]

of the inputs x and of the outputs a_U(l) of the *unstable* neurons of earlier layers (tanh and
sigmoid neurons count as unstable: their relaxation always depends on the sign). Bounding a row
c . h_k then relaxes only the unstable columns, layer by layer from the top, exactly as CROWN
does, and concretises over the input box at the end. The arithmetic is the same as the generic
pass up to rounding, but the per-row work shrinks from the full layer widths to the unstable
counts, and the relaxation only touches those columns.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from spvt_rl.bounds.graph import BoundGraph
from spvt_rl.bounds.ops.activation import ActivationOp, ReLUOp
from spvt_rl.bounds.ops.base import AffineOp, ConstantOp, InputOp, Op, flat_sum
from spvt_rl.bounds.ops.linear import DenseOp, ScaleOp
from spvt_rl.bounds.ops.structure import ConcatOp, ReshapeOp


@dataclass
class Chain:
    """Dense nodes d_0..d_{n-1} with the activation after each (None after the last one when
    the output is a dense layer). `output` is the graph output (an activation or d_{n-1})."""

    dense: list[int]
    acts: list[int | None]
    output: int


def find_chain(graph: BoundGraph) -> Chain | None:
    """The dense-chain structure of `graph`, or None when it has another shape."""
    ops, consumers = graph.ops, graph.consumers
    node = graph.output
    dense: list[int] = []
    acts: list[int | None] = []
    act: int | None = None
    if isinstance(ops[node], ActivationOp):
        act, node = node, ops[node].inputs[0]
    while True:
        op = ops[node]
        if not isinstance(op, DenseOp) or len(op.shape) != 1 or op.weight.dim() != 2:
            return None
        if act is not None and len(consumers[node]) != 1:
            return None
        dense.append(node)
        acts.append(act)
        x = op.inputs[0]
        if len(ops[x].shape) != 1:
            return None
        while isinstance(ops[x], ReshapeOp) and len(consumers[x]) == 1:
            x = ops[x].inputs[0]
        if isinstance(ops[x], ActivationOp):
            if len(consumers[x]) != 1 or not isinstance(ops[ops[x].inputs[0]], DenseOp):
                return None
            act, node = x, ops[x].inputs[0]
            continue
        # affine prefix: nothing nonlinear may feed the first dense layer
        if any(isinstance(ops[j], ActivationOp) for j in graph.ancestors(node)):
            return None
        break
    return Chain(dense[::-1], acts[::-1], graph.output)


def box_exact(graph: BoundGraph, node: int) -> bool:
    """True when IBP of `node` is exact: one affine op applied to inputs through ops that map
    boxes to boxes exactly (elementwise scale/shift, reshape, concatenation), each value used
    once (a value used twice would be treated by IBP as two independent copies)."""
    op = graph.ops[node]
    if not isinstance(op, AffineOp):
        return False
    for j in graph.ancestors(node):
        if j == node:
            continue
        if not isinstance(graph.ops[j], (InputOp, ConstantOp, ScaleOp, ReshapeOp, ConcatOp)):
            return False
        if not isinstance(graph.ops[j], ConstantOp) and len(graph.consumers[j]) != 1:
            return False
    return True


def affine_coefficients(ops: list[Op], graph: BoundGraph, start: int) -> tuple[Tensor, Tensor]:
    """P [N, n_in] and q [N] with node `start` = P x + q, x the flattened concatenated inputs.

    Only valid when no activation lies between the inputs and `start`.
    """
    op = ops[start]
    n = op.shape[0]
    w = op.weight
    acc: dict[int, Tensor] = {op.inputs[0]: w.unsqueeze(0)}
    bias: Tensor = torch.zeros(1, n, dtype=w.dtype, device=w.device)
    if op.bias is not None:
        bias = bias + op.bias
    per_input: dict[int, Tensor] = {}
    for node in graph.ancestors(start)[::-1]:
        if node == start or node not in acc:
            continue
        A = acc.pop(node)
        cur = ops[node]
        if isinstance(cur, InputOp):
            per_input[cur.index] = A.flatten(2)
        elif isinstance(cur, ConstantOp):
            bias = bias + flat_sum(A * cur.value)
        else:
            A_ins, b = cur.backward(A)
            for j, A_j in zip(cur.inputs, A_ins):
                acc[j] = A_j if j not in acc else acc[j] + A_j
            if b is not None:
                bias = bias + b
    blocks = []
    for k in range(graph.num_inputs):
        size = _numel(next(o.shape for o in ops if isinstance(o, InputOp) and o.index == k))
        blocks.append(per_input.get(k, torch.zeros(1, n, size, dtype=w.dtype, device=w.device)))
    return torch.cat(blocks, -1), bias


@dataclass
class _Unstable:
    """Layer data kept for the backward substitution of its unstable neurons."""

    start: int  # row of these variables in the coefficient layout [1 + x + earlier vars]
    count: int
    PT: Tensor  # [Bx, start, m]: their h = P v + q as columns (row 0 = q)
    rel: Tensor  # [Bx, 4, m] relaxation at the unstable neurons (0 on padding slots): upper
    # slope, lower minus upper slope, upper intercept, lower minus upper intercept


class ChainPath:
    """Per-batch state of the fast path; layers are built lazily as bounds become final.

    Layout: coefficient tensors are [B, 1 + W, R] with one column per bounded row; row 0 holds
    the constant term, rows 1..n_in the inputs, then the unstable variables layer by layer.
    Relaxing the top layer's variables keeps a contiguous prefix of rows, updated in place.
    """

    def __init__(self, prop, chain: Chain, group_size: int | None = None) -> None:
        self.prop = prop
        self.chain = chain
        self.ops = prop.ops
        self.layer_of = {d: k for k, d in enumerate(chain.dense)}
        lo = [b[0].flatten(1) for b in prop.boxes]
        hi = [b[1].flatten(1) for b in prop.boxes]
        self.x_lo, self.x_hi = torch.cat(lo, 1), torch.cat(hi, 1)
        self.batch = self.x_lo.shape[0]
        self.PT: dict[int, Tensor] = {}  # k -> [Bx, 1 + W_k, N_k]: h_k = P_k v + q_k
        self.unstable: dict[int, _Unstable] = {}
        self.sigma: dict[int, Tensor] = {}  # stable slope per neuron (0 for unstable)
        self.index: dict[int, tuple[Tensor, Tensor]] = {}  # unstable neuron ids, valid mask
        self.counts: dict[int, Tensor] = {}  # unstable neurons per sample
        self.groups: list[Tensor] | None = None  # sample groups of the substitution
        self.group_depth = 0  # number of layers whose counts ordered the groups
        # small groups trim padding best; on a GPU, fewer and larger kernels are faster
        on_gpu = self.x_lo.device.type != "cpu"
        self.group_size = group_size or (256 if on_gpu else 16)

    # --- building ----------------------------------------------------------------------------
    def layer(self, k: int) -> Tensor:
        """[Bx, 1 + W_k, N_k] coefficients of dense layer k's outputs (builds earlier layers)."""
        if k not in self.PT:
            if k == 0:
                P, q = affine_coefficients(self.ops, self.prop.graph, self.chain.dense[0])
                self.PT[0] = torch.cat([q.unsqueeze(1), P.transpose(1, 2)], 1)
            else:
                self.finalize(k - 1)
                self.PT[k] = self._next(k)
        return self.PT[k]

    def finalize(self, k: int) -> None:
        """Split layer k's neurons into stable (exact slope) and unstable (new variables)."""
        if k in self.unstable:
            return
        PT = self.layer(k)
        act = self.ops[self.chain.acts[k]]
        lo, hi = self.prop.known[self.chain.dense[k]]
        rel = self.prop.relaxation(self.chain.acts[k])
        lw, uw = rel.lw[:, 0], rel.uw[:, 0]
        lb = torch.zeros_like(lw) if rel.lb is None else rel.lb[:, 0]
        ub = torch.zeros_like(uw) if rel.ub is None else rel.ub[:, 0]
        n = lo.shape[1]
        if isinstance(act, ReLUOp):
            with torch.no_grad():
                unstable = (lo < 0) & (hi > 0)
                counts = unstable.sum(1)
                m = int(counts.max())
                idx = torch.argsort((~unstable).to(torch.int8), dim=1, stable=True)[:, :m]
                valid = torch.arange(m, device=lo.device)[None, :] < counts[:, None]
            s = act.negative_slope
            sigma = torch.where(hi <= 0, torch.full_like(lo, s), torch.zeros_like(lo))
            sigma = torch.where(lo >= 0, torch.ones_like(lo), sigma)
            vmask = valid.to(lo.dtype)

            def g(t: Tensor) -> Tensor:
                return torch.gather(t, 1, idx) * vmask

            PT_u = _gather_cols(PT, idx)
            lw, lb, uw, ub = g(lw), g(lb), g(uw), g(ub)
        else:  # S-shaped: every neuron is a variable, in the same order for all samples
            m = n
            idx = torch.arange(n, device=lo.device)[None, :]
            vmask = torch.ones(1, n, dtype=lo.dtype, device=lo.device)
            sigma = torch.zeros_like(lo)
            PT_u = PT
        self.sigma[k] = sigma
        self.index[k] = (idx, vmask)
        self.counts[k] = (
            counts if isinstance(act, ReLUOp) else torch.full_like(lo[:, 0], n, dtype=torch.long)
        )
        rel = torch.stack([uw, lw - uw, ub, lb - ub], 1)
        self.unstable[k] = _Unstable(PT.shape[1], m, PT_u, rel)
        if self.groups is not None:
            self._group_blocks(k)

    def _next(self, k: int) -> Tensor:
        """Layer k from layer k-1: stable neurons substituted, unstable ones as variables."""
        dense = self.ops[self.chain.dense[k]]
        W, b = dense.weight, dense.bias
        PT_prev = self.PT[k - 1]
        sigma = self.sigma[k - 1]
        idx, vmask = self.index[k - 1]
        # stable part: P_prev[S]^T diag(sigma_S) W[:, S]^T, S = neurons with sigma != 0
        with torch.no_grad():
            keep = sigma != 0
            counts = keep.sum(1)
            s = int(counts.max())
            s_idx = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :s]
        WT = W.T  # [N_{k-1}, N_k]
        if s > 0:
            sig_s = torch.gather(sigma, 1, s_idx)  # 0 on padding slots
            if PT_prev.shape[0] == 1:  # shared previous layer: scale W instead of gathering
                # one 2-D GEMM (a broadcast batched matmul would copy W per sample)
                rows_prev = PT_prev.shape[1]
                scaled = (PT_prev * sigma[:, None, :]).reshape(-1, PT_prev.shape[2])
                stable = torch.mm(scaled, WT).reshape(-1, rows_prev, W.shape[0])
            else:
                W_s = WT[s_idx] * sig_s[:, :, None]  # [B, s, N_k]
                stable = torch.bmm(_gather_cols(PT_prev, s_idx), W_s)
        else:
            stable = W.new_zeros(1, PT_prev.shape[1], W.shape[0])
        if b is not None:
            stable[:, 0, :] += b
        # padding slots read an appended zero row (no mask multiply)
        WT_pad = torch.cat([WT, WT.new_zeros(1, WT.shape[1])])
        W_u = WT_pad[torch.where(vmask > 0, idx, WT.shape[0])]  # [Bx, m, N_k]
        if stable.shape[0] != W_u.shape[0]:
            bx = max(stable.shape[0], W_u.shape[0])
            stable, W_u = stable.expand(bx, -1, -1), W_u.expand(bx, -1, -1)
        return torch.cat([stable, W_u], 1)

    # --- bounding ----------------------------------------------------------------------------
    def rows(
        self, node: int, idx: Tensor, valid: Tensor | None = None, sides: str = "both"
    ) -> Tensor:
        """Lower bounds [B, 2R] of rows (+e_idx, -e_idx) of dense node `node` ([B, R] of the
        +e rows for sides="lower", of the -e rows for sides="upper").

        idx [Bx, R] are neuron indices; `valid` [B, R] (optional) marks the rows that matter
        (valid rows first), so each group can stop at its own longest row list.
        """
        k = self.layer_of[node]
        PT = self.layer(k)
        for j in range(k):
            self.finalize(j)
        batch, r = self.batch, idx.shape[1]
        blocks = 2 if sides == "both" else 1
        n_rows = valid.sum(1) if valid is not None else torch.full((batch,), r, device=idx.device)
        out = torch.zeros(batch, blocks * r, dtype=PT.dtype, device=PT.device)
        for gi, G in enumerate(self.group_list(k - 1, blocks * r)):
            rg = int(n_rows[G].max())
            if rg == 0:
                continue
            cols = idx[G, :rg] if idx.shape[0] > 1 else idx[:, :rg]
            keep = self.keep[gi][k]
            block = PT[0][keep].unsqueeze(0) if PT.shape[0] == 1 else PT[G[:, None], keep]
            C = _gather_cols(block, torch.cat([cols] * blocks, 1))
            C = C.expand(G.numel(), -1, -1).contiguous() if C.shape[0] == 1 else C
            if sides == "both":
                C[..., rg:].neg_()
            elif sides == "upper":
                C.neg_()
            val = self._substitute(C, k - 1, gi)
            span = torch.arange(rg, device=G.device)
            out[G[:, None], torch.cat([span, r + span]) if blocks == 2 else span] = val
        return out

    def output_rows(self) -> Tensor:
        """Lower bounds [B, 2N] of (+e, -e) rows of the graph output."""
        if self.chain.acts[-1] is None:
            node = self.chain.dense[-1]
            n = self.ops[node].shape[0]
            return self.rows(node, torch.arange(n, device=self.x_lo.device)[None, :])
        k = len(self.chain.dense) - 1
        for j in range(k + 1):
            self.finalize(j)
        PT = self.layer(k)
        sigma = self.sigma[k]
        batch, n = sigma.shape
        out = torch.zeros(batch, 2 * n, dtype=PT.dtype, device=PT.device)
        idx, vmask = self.index[k]
        for gi, G in enumerate(self.group_list(k, 2 * n)):
            # a_k = sigma * h_k for stable neurons and its own variable for unstable ones
            P_g = _take(PT, G).index_select(1, self.keep[gi][k]) * sigma[G][:, None, :]
            g, w, mk = G.numel(), P_g.shape[1], self.m[gi][k]
            E = torch.zeros(g, w + mk, 2 * n, dtype=PT.dtype, device=PT.device)
            E[:, :w, :n] = P_g
            onehot = torch.zeros(g, mk, n + 1, dtype=PT.dtype, device=PT.device)
            target = torch.where(_take(vmask, G)[:, :mk] > 0, _take(idx, G)[:, :mk], n)
            onehot.scatter_(2, target.expand(g, -1).unsqueeze(-1), 1.0)
            E[:, w:, :n] = onehot[..., :n]
            E[..., n:] = -E[..., :n]
            out[G] = self._substitute(E, k, gi)
        return out

    def group_list(self, top: int, rows: int) -> list[Tensor]:
        """Sample groups for a substitution down from layer `top`: samples sorted by their
        number of unstable neurons in layers 0..top, so each group trims the padding of every
        layer to its own largest count. Regrouped when the layers seen have doubled and there
        are enough rows (`rows` per sample) to repay copying the trimmed blocks."""
        depth = top + 1
        if self.groups is None or (depth >= 2 * self.group_depth and rows >= 16):
            self.group_depth = max(depth, 1)
            key = sum(self.counts[j] for j in range(depth)) if depth > 0 else None
            if key is None:
                order = torch.arange(self.batch, device=self.x_lo.device)
            else:
                order = torch.argsort(key, stable=True)
            self.groups = list(order.split(self.group_size))
            n_in = self.x_lo.shape[1]
            base = torch.arange(1 + n_in, device=self.x_lo.device)
            self.keep = [{0: base} for _ in self.groups]
            self.m = [{} for _ in self.groups]
            self.blocks = [{} for _ in self.groups]
            self.centre_radius = [
                (
                    ((self.x_lo[G] + self.x_hi[G]) / 2).unsqueeze(1),
                    ((self.x_hi[G] - self.x_lo[G]) / 2).unsqueeze(1),
                )
                for G in self.groups
            ]
            for j in sorted(self.unstable):
                self._group_blocks(j)
        return self.groups

    def _group_blocks(self, k: int) -> None:
        """Per group: layer k's unstable data trimmed to the group's counts."""
        u = self.unstable[k]
        for gi, G in enumerate(self.groups):
            mk = int(self.counts[k][G].max())
            keep = self.keep[gi][k]
            self.m[gi][k] = mk
            self.keep[gi][k + 1] = torch.cat(
                [keep, torch.arange(u.start, u.start + mk, device=keep.device)]
            )
            rel = _take(u.rel, G)[..., :mk]  # [g, 4, m]: one gather for the four vectors
            self.blocks[gi][k] = (
                _take_block(u.PT, G, keep, mk),
                rel[:, 0].unsqueeze(-1),  # uw [g, m, 1]
                rel[:, 1].unsqueeze(-1),  # dw
                rel[:, 2:3],  # ub [g, 1, m]
                rel[:, 3:4],  # db
            )

    def _substitute(self, C: Tensor, top: int, gi: int) -> Tensor:
        """Relax the unstable variables of layers top..0 into the inputs, then concretise.

        A coefficient c on a variable a with lw h + lb <= a <= uw h + ub becomes
        c uw + relu(c) (lw - uw) on h, and adds c ub + relu(c) (lb - ub) to the constant.
        Works on sample group gi, with every layer's variables trimmed to the group.
        """
        for k in range(top, -1, -1):
            PT_u, uw, dw, ub, db = self.blocks[gi][k]
            start, mk = self.keep[gi][k].numel(), self.m[gi][k]
            coef = C[:, start : start + mk]
            rc = coef.clamp(min=0)
            new = coef * uw
            new.addcmul_(rc, dw)
            icpt = torch.bmm(_batched(ub, coef), coef) + torch.bmm(_batched(db, rc), rc)
            # out of place: one batched GEMM into a fresh contiguous tensor (in-place
            # baddbmm_ on the strided prefix falls back to a slow per-sample loop)
            C = torch.baddbmm(C[:, :start], _batched(PT_u, new), new)
            C[:, :1] += icpt
        c, rad = self.centre_radius[gi]
        X = C[:, 1:]
        if X.shape[0] == 1:
            val = c @ X[0] - rad @ X[0].abs()
        else:
            val = torch.bmm(c, X) - torch.bmm(rad, X.abs())
        return C[:, 0] + val[:, 0]


def _take_block(t: Tensor, G: Tensor, rows: Tensor, cols: int) -> Tensor:
    """t[G][:, rows, :cols] as a contiguous tensor ([1, ...] shared tensors stay shared)."""
    t = t[..., :cols]
    if t.shape[0] > 1:  # one copy of exactly the block (not the group's full rows first)
        return t[G[:, None], rows]
    return t.index_select(1, rows)


def _take(t: Tensor, G: Tensor) -> Tensor:
    """Rows G of a per-sample tensor; shared [1, ...] tensors are returned as they are."""
    return t if t.shape[0] == 1 else t[G]


def _batched(t: Tensor, like: Tensor) -> Tensor:
    """Expand a shared [1, ...] operand to the batch of `like` for bmm."""
    return t.expand(like.shape[0], -1, -1) if t.shape[0] != like.shape[0] else t


def _gather_cols(PT: Tensor, idx: Tensor) -> Tensor:
    """PT [Bx, W, N] columns at idx [B or 1, R] -> [B, W, R] (or [1, W, R] when both shared)."""
    if idx.shape[0] == 1:
        return PT[:, :, idx[0]]
    PT = PT.expand(idx.shape[0], -1, -1)
    return torch.gather(PT, 2, idx[:, None, :].expand(-1, PT.shape[1], -1))


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n
