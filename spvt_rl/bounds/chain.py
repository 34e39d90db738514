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

Floating point (see `spvt_rl.bounds.rounding`). Per layer and sample the path keeps
H_k = |P_k|^T V (the sum of |terms| of h_k in the variable form, V bounds on |v|: 1, |x|,
|a_U|) and delta_k >= |stored P_k v + q_k - real h_k| (the rounding of the products that built
P_k, and of the prefix ops and folded constants), both cheap vector recursions next to P_k. A
bounded row carries its rounding budget: layer-wise steps add what the generic backward pass
adds (|lam| . budget vectors on the node values); in the variable form the row also keeps S,
a bound on the sum of |terms| of the function it represents (it grows by |coef| . g_j at each
relaxed layer, g_j = max|slope| H_j + max|intercept|), and each GEMM of length n adds
gamma_n S, each relaxation its step budget and |coef| . max|slope| delta_j; the concretisation
adds gamma_n S, and the total is subtracted (rounded down) from the row's lower bound.
The float32 rows of `row_precision="float32"` keep their own budget (below): its 1 % slack
(the factors 1.01 on a budget of at least float32's u times the same sums) is far more than
the float64 errors of the stored P and of the final float64 concretisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from spvt_rl.bounds.graph import BoundGraph
from spvt_rl.bounds.ops.activation import ActivationOp, ReLUOp
from spvt_rl.bounds.ops.base import AffineOp, ConstantOp, InputOp, Op, abs_dot, flat_sum
from spvt_rl.bounds.ops.linear import DenseOp, ScaleOp
from spvt_rl.bounds.ops.structure import ConcatOp, ReshapeOp
from spvt_rl.bounds.rounding import gamma, magnitude, round_down, unit

STRATEGIES = ("auto", "variables", "layers")
U32 = 2.0**-24  # unit roundoff of float32


def _gamma(n: int) -> float:
    """An upper bound on gamma_n = n u / (1 - n u) for float32, with a few spare operations."""
    return (n + 4) * U32 * 1.01


#: relative cost of a layer-wise step (one GEMM with shared weights) per multiply-add,
#: against the per-sample batched products of the variable form
LAYERWISE_COST = 0.6

#: the stable part of a layer is one dense GEMM when at least 1/DENSE_STABLE_SHARE of the
#: previous layer's neurons are stable (measured: the dense product is ~9x faster per term)
DENSE_STABLE_SHARE = 4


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


def affine_coefficients(
    ops: list[Op], graph: BoundGraph, start: int, prop=None
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
    """P [N, n_in] and q [N] with node `start` = P x + q, x the flattened concatenated inputs.

    Only valid when no activation lies between the inputs and `start`. With `prop` (a
    Propagator) also returns delta [B, N], a bound on |P x + q - start(x)| over the box for
    the real-number ops (the rounding of the steps through the prefix ops, and the errors
    their constants carry).
    """
    op = ops[start]
    n = op.shape[0]
    w = op.weight
    acc: dict[int, Tensor] = {op.inputs[0]: w.unsqueeze(0)}
    bias: Tensor = torch.zeros(1, n, dtype=w.dtype, device=w.device)
    if op.bias is not None:
        bias = bias + op.bias
    per_input: dict[int, Tensor] = {}
    delta: Tensor | float = 0.0
    if prop is not None:
        with torch.no_grad():
            delta = _dense_error(op, prop)
    for node in graph.ancestors(start)[::-1]:
        if node == start or node not in acc:
            continue
        A = acc.pop(node)
        cur = ops[node]
        if isinstance(cur, InputOp):
            per_input[cur.index] = A.flatten(2)
        elif isinstance(cur, ConstantOp):
            bias = bias + flat_sum(A * cur.value)
            if prop is not None:
                with torch.no_grad():
                    g = gamma(_numel(cur.shape) + 2, A.dtype)
                    delta = delta + g * flat_sum(A.abs() * cur.value.abs())
        else:
            A_ins, b = cur.backward(A)
            if prop is not None:
                with torch.no_grad():
                    bud = prop.budget(node)
                    if bud is not None:
                        delta = delta + abs_dot(A, bud)
            for j, A_j in zip(cur.inputs, A_ins):
                if j in acc and prop is not None:
                    with torch.no_grad():
                        m = prop.magnitude(j)
                        e = abs_dot(acc[j], m) + abs_dot(A_j, m)
                        delta = delta + 1.01 * unit(A.dtype) * e
                acc[j] = A_j if j not in acc else acc[j] + A_j
            if b is not None:
                bias = bias + b
                if prop is not None:  # the additions into the bias
                    with torch.no_grad():
                        delta = delta + 2 * unit(A.dtype) * (bias.abs() + b.abs())
    blocks = []
    for k in range(graph.num_inputs):
        size = _numel(next(o.shape for o in ops if isinstance(o, InputOp) and o.index == k))
        blocks.append(per_input.get(k, torch.zeros(1, n, size, dtype=w.dtype, device=w.device)))
    if prop is None:
        return torch.cat(blocks, -1), bias
    if not isinstance(delta, Tensor):
        delta = torch.zeros(prop.batch, n, dtype=w.dtype, device=w.device)
    return torch.cat(blocks, -1), bias, delta.expand(prop.batch, n)


def _dense_error(op: DenseOp, prop) -> Tensor | float:
    """|real - stored| effect of a dense op's own constants (folded scales), [B, N] or 0."""
    e: Tensor | float = 0.0
    if op.weight_err is not None:
        e = prop.magnitude(op.inputs[0]) @ op.weight_err.T
    if op.bias_err is not None:
        e = e + op.bias_err
    return e


@dataclass
class _Unstable:
    """Layer data kept for the backward substitution of its unstable neurons."""

    start: int  # row of these variables in the coefficient layout [1 + x + earlier vars]
    count: int
    PT: Tensor | None  # [Bx, start, m]: their h = P v + q as columns (row 0 = q); built lazily
    rel: Tensor  # [Bx, 4, m] relaxation at the unstable neurons (0 on padding slots): upper
    # slope, lower minus upper slope, upper intercept, lower minus upper intercept


class ChainPath:
    """Per-batch state of the fast path; layers are built lazily as bounds become final.

    Layout: coefficient tensors are [B, 1 + W, R] with one column per bounded row; row 0 holds
    the constant term, rows 1..n_in the inputs, then the unstable variables layer by layer.
    Relaxing the top layer's variables keeps a contiguous prefix of rows, updated in place.
    """

    def __init__(
        self,
        prop,
        chain: Chain,
        group_size: int | None = None,
        strategy: str = "auto",
        row_precision: str = "same",
    ) -> None:
        if row_precision not in ("same", "float32"):
            raise ValueError(f"row_precision must be 'same' or 'float32', got {row_precision!r}")
        if strategy not in STRATEGIES:
            raise ValueError(f"chain strategy must be one of {STRATEGIES}, got {strategy!r}")
        self.strategy = strategy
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
        self.full_rel: dict[int, tuple[Tensor, Tensor, Tensor, Tensor]] = {}
        self.mterms: dict = {}  # magnitude_terms / relax_terms
        self.delta0: Tensor | None = None
        # float32 rows of a float64 pass: products in float32, minus their rounding budget
        self.low = row_precision == "float32" and self.x_lo.dtype == torch.float64
        self.cache32: dict[tuple, object] = {}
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
                P, q, delta = affine_coefficients(
                    self.ops, self.prop.graph, self.chain.dense[0], self.prop
                )
                self.PT[0] = torch.cat([q.unsqueeze(1), P.transpose(1, 2)], 1)
                self.delta0 = delta
            else:
                self.finalize(k - 1)
                self.PT[k] = self._next(k)
        return self.PT[k]

    def finalize(self, k: int) -> None:
        """Split layer k's neurons into stable (exact slope) and unstable (new variables)."""
        if k in self.unstable:
            return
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

            lw, lb, uw, ub = g(lw), g(lb), g(uw), g(ub)
        else:  # S-shaped: every neuron is a variable, in the same order for all samples
            m = n
            idx = torch.arange(n, device=lo.device)[None, :]
            vmask = torch.ones(1, n, dtype=lo.dtype, device=lo.device)
            sigma = torch.zeros_like(lo)
        self.sigma[k] = sigma
        self.index[k] = (idx, vmask)
        self.counts[k] = (
            counts if isinstance(act, ReLUOp) else torch.full_like(lo[:, 0], n, dtype=torch.long)
        )
        rel = torch.stack([uw, lw - uw, ub, lb - ub], 1)
        prev = self.unstable.get(k - 1)
        start = 1 + self.x_lo.shape[1] if k == 0 else prev.start + prev.count
        self.unstable[k] = _Unstable(start, m, None, rel)
        if self.groups is not None:
            self._group_blocks(k)

    def _unstable_PT(self, k: int) -> Tensor:
        """[Bx, start, m] columns of P_k at layer k's unstable neurons (built on first use: the
        layer-wise pass needs no P above its switch layer)."""
        u = self.unstable[k]
        if u.PT is None:
            PT = self.layer(k)
            relu = isinstance(self.ops[self.chain.acts[k]], ReLUOp)
            u.PT = _gather_cols(PT, self.index[k][0]) if relu else PT
        return u.PT

    def _next(self, k: int) -> Tensor:
        """Layer k from layer k-1: stable neurons substituted, unstable ones as variables."""
        dense = self.ops[self.chain.dense[k]]
        W, b = dense.weight, dense.bias
        PT_prev = self.layer(k - 1)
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
            if PT_prev.shape[0] == 1 or s * DENSE_STABLE_SHARE >= W.shape[1]:
                # one 2-D GEMM with the shared W over every column, the others scaled by 0: a
                # per-sample copy of W's stable rows and a batched product cost ~9x more
                # unless few neurons are stable (same N_{k-1}-term sums as the budget assumes)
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

    # --- rounding budget (float64 rows and the output) -----------------------------------
    def _var_magnitudes(self, k: int) -> Tensor:
        """[B, 1 + W_k]: bounds on |v| in layer k's variable layout (1 for the constant, the
        inputs, then each earlier layer's unstable activations; 0 on padding slots)."""
        key = ("V", k)
        if key not in self.mterms:
            with torch.no_grad():
                if k == 0:
                    ones = torch.ones_like(self.x_lo[:, :1])
                    V = torch.cat([ones, magnitude(self.x_lo, self.x_hi)], 1)
                else:
                    idx, vmask = self.index[k - 1]
                    a = self.prop.magnitude(self.chain.acts[k - 1])
                    a_u = torch.gather(a, 1, idx.expand(a.shape[0], -1)) * vmask
                    V = torch.cat([self._var_magnitudes(k - 1), a_u], 1)
            self.mterms[key] = V
        return self.mterms[key]

    def magnitude_terms(self, k: int) -> tuple[Tensor, Tensor]:
        """(H_k, delta_k), [B, N_k]: H_k = |P_k|^T V (the sum of |terms| of h_k in the variable
        form) and delta_k >= |stored P_k v + q_k - real h_k| over the box."""
        if k in self.mterms:
            return self.mterms[k]
        PT = self.layer(k)
        with torch.no_grad():
            dense = self.ops[self.chain.dense[k]]
            V = self._var_magnitudes(k)
            A = PT.abs()
            H = V @ A[0] if A.shape[0] == 1 else torch.bmm(V.unsqueeze(1), A)[:, 0]
            H = 1.01 * H  # (the rounding of this sum of non-negative terms)
            if k == 0:
                delta = self.delta0
            else:
                H_prev, d_prev = self.magnitude_terms(k - 1)
                sig = self.sigma[k - 1].abs()
                absW = dense.weight.abs()
                # the GEMM that built P_k's stable part (sigma's product, N_{k-1} terms), the
                # bias addition, the error P_{k-1} carried, and the dense op's own constants
                g_prev = gamma(absW.shape[1] + 2, H.dtype)
                delta = (sig * (d_prev + g_prev * H_prev)) @ absW.T + unit(H.dtype) * H
                delta = 1.01 * (delta + _dense_error(dense, self.prop))
        self.mterms[k] = (H, delta)
        return self.mterms[k]

    def relax_terms(self, k: int) -> tuple[Tensor, Tensor, Tensor]:
        """Per unit |coefficient| on layer k's activation, [B, N_k] each: its sum of |terms|
        in the variable form through the relaxation (max|slope| H + max|intercept|), the
        representation error max|slope| delta, and the budget of one relaxation step (the
        products, the stored differences lw - uw, lb - ub, the intercept sums)."""
        key = ("g", k)
        if key not in self.mterms:
            H, delta = self.magnitude_terms(k)
            act = self.chain.acts[k]
            rel = self.prop.relaxation(act)
            with torch.no_grad():
                w = torch.maximum(rel.lw.abs(), rel.uw.abs())[:, 0]
                g = w * H
                for t in (rel.lb, rel.ub):
                    if t is not None:
                        g = g + t.abs()[:, 0]
                step = 8 * self.prop.relaxation_budget(act)
                self.mterms[key] = (1.01 * g, w * delta, step)
        return self.mterms[key]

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
        for j in range(k):
            self.finalize(j)
        batch, r = self.batch, idx.shape[1]
        blocks = 2 if sides == "both" else 1
        n_rows = valid.sum(1) if valid is not None else torch.full((batch,), r, device=idx.device)
        out = self.x_lo.new_zeros(batch, blocks * r)
        for gi, G in enumerate(self.group_list(k - 1, blocks * r)):
            rg = int(n_rows[G].max())
            if rg == 0:
                continue
            cols = idx[G, :rg] if idx.shape[0] > 1 else idx[:, :rg]
            switch = self._switch_layer(gi, k)
            if switch is not None:
                val = self._layerwise(G, gi, k, cols, sides, switch)
                span = torch.arange(rg, device=G.device)
                out[G[:, None], torch.cat([span, r + span]) if blocks == 2 else span] = val
                continue
            keep = self.keep[gi][k]
            PT = self.layer(k)
            block = PT[0][keep].unsqueeze(0) if PT.shape[0] == 1 else PT[G[:, None], keep]
            C = _gather_cols(block, torch.cat([cols] * blocks, 1))
            C = C.expand(G.numel(), -1, -1).contiguous() if C.shape[0] == 1 else C
            if sides == "both":
                C[..., rg:].neg_()
            elif sides == "upper":
                C.neg_()
            if self.low:
                # cast error of the coefficients: u |C|^T V, and |C|^T V starts the budget
                S = torch.bmm(self._magnitudes(gi, k).unsqueeze(1), C.abs())[:, 0]
                val = self._substitute32(C.float(), k - 1, gi, (S * U32 * 1.01).float(), S.float())
            else:
                H_k, d_k = self.magnitude_terms(k)
                at = torch.cat([cols] * blocks, 1).expand(G.numel(), -1)
                S = torch.gather(H_k[G], 1, at)
                err = torch.gather(d_k[G], 1, at)
                val = self._substitute(C, k - 1, gi, S, err)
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
        sigma = self.sigma[k]
        batch, n = sigma.shape
        out = self.x_lo.new_zeros(batch, 2 * n)
        idx, vmask = self.index[k]
        for gi, G in enumerate(self.group_list(k, 2 * n)):
            if self.strategy != "variables":  # through the weights: no per-sample copies
                eye = torch.eye(n, dtype=out.dtype, device=out.device)
                lam = torch.cat([eye, -eye]).expand(G.numel(), -1, -1)
                const = lam.new_zeros(lam.shape[:2])
                out[G] = self._through_layers(G, gi, lam, const, k, 0, const.clone())
                continue
            # a_k = sigma * h_k for stable neurons and its own variable for unstable ones
            PT = self.layer(k)
            P_g = _take(PT, G).index_select(1, self.keep[gi][k]) * sigma[G][:, None, :]
            g, w, mk = G.numel(), P_g.shape[1], self.m[gi][k]
            E = torch.zeros(g, w + mk, 2 * n, dtype=PT.dtype, device=PT.device)
            E[:, :w, :n] = P_g
            onehot = torch.zeros(g, mk, n + 1, dtype=PT.dtype, device=PT.device)
            target = torch.where(_take(vmask, G)[:, :mk] > 0, _take(idx, G)[:, :mk], n)
            onehot.scatter_(2, target.expand(g, -1).unsqueeze(-1), 1.0)
            E[:, w:, :n] = onehot[..., :n]
            E[..., n:] = -E[..., :n]
            with torch.no_grad():
                H_k, d_k = self.magnitude_terms(k)
                sg = sigma[G].abs()
                unstable = (sigma[G] == 0).to(sg.dtype)
                a_k = self.prop.magnitude(self.chain.acts[k])[G]
                S = sg * H_k[G] + unstable * a_k  # |E|^T V
                err = sg * (d_k[G] + unit(PT.dtype) * H_k[G])  # P's error, sigma's product
            out[G] = self._substitute(E, k, gi, torch.cat([S, S], 1), torch.cat([err, err], 1))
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
            self.cache32.clear()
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

    def _block(self, gi: int, k: int) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Group gi's trimmed copy of layer k's unstable data (built when first needed: the
        layer-wise pass never needs the layers above its switch)."""
        if k not in self.blocks[gi]:
            u, G, mk = self.unstable[k], self.groups[gi], self.m[gi][k]
            rel = _take(u.rel, G)[..., :mk]  # [g, 4, m]: one gather for the four vectors
            self.blocks[gi][k] = (
                _take_block(self._unstable_PT(k), G, self.keep[gi][k], mk),
                rel[:, 0].unsqueeze(-1),  # uw [g, m, 1]
                rel[:, 1].unsqueeze(-1),  # dw
                rel[:, 2:3],  # ub [g, 1, m]
                rel[:, 3:4],  # db
            )
        return self.blocks[gi][k]

    def _switch_layer(self, gi: int, k: int) -> int | None:
        """Where rows of dense layer k should leave the layer-wise pass for the variable form
        (None: substitute in the variable form from the top).

        The variable form relaxes layer i's m_i unstable variables against a prefix of s_i
        rows (inputs and the unstable variables below i): cost m_i s_i per row. Layer-wise
        steps cost N_i N_{i-1} per row (full widths, one GEMM with the shared weights) and
        win once most neurons are unstable (wide state boxes); switching at layer j costs
        N_j s_j to express h_j in the variable form. Same bound either way: only the order of
        the (linear) products changes.
        """
        if self.strategy == "variables" or k == 0:
            return None
        widths = [self.ops[d].shape[0] for d in self.chain.dense]
        m = [self.m[gi][i] for i in range(k)]
        s = [self.keep[gi][i].numel() for i in range(k)]
        below = [0] * (k + 1)  # below[j] = sum_{i<j} m_i s_i
        for i in range(k):
            below[i + 1] = below[i] + m[i] * s[i]
        best, best_cost = None, below[k]
        if self.strategy == "layers":
            best_cost = float("inf")
        upper = 0.0  # layer-wise steps from layer k-1 down to j+1
        for j in range(k - 1, -1, -1):
            cost = LAYERWISE_COST * upper + widths[j] * s[j] + below[j]
            if cost < best_cost:
                best, best_cost = j, cost
            if j > 0:
                upper += widths[j] * widths[j - 1]
        return best

    def _relaxation_terms(self, i: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(uw, lw - uw, ub, lb - ub), each [B, 1, N_i], of layer i's activation at every
        neuron (stable ones: their exact slope and no intercept)."""
        if i not in self.full_rel:
            rel = self.prop.relaxation(self.chain.acts[i])
            uw, lw = rel.uw, rel.lw
            ub = torch.zeros_like(uw) if rel.ub is None else rel.ub
            lb = torch.zeros_like(lw) if rel.lb is None else rel.lb
            self.full_rel[i] = (uw, lw - uw, ub, lb - ub)
        return self.full_rel[i]

    def _layerwise(
        self, G: Tensor, gi: int, k: int, cols: Tensor, sides: str, switch: int
    ) -> Tensor:
        """Lower bounds [g, R] of rows of dense layer k for samples G: CROWN's layer-by-layer
        substitution through the weights down to layer `switch`, then the variable form."""
        if self.low:
            return self._layerwise32(G, gi, k, cols, sides, switch)
        dense = self.ops[self.chain.dense[k]]
        rows, sign = _signed_rows(cols, sides, dense.weight.dtype)
        lam = dense.weight[rows] * sign[:, None]  # coefficients on a_{k-1}: [g|1, R, N]
        lam = lam.expand(G.numel(), -1, -1)
        if dense.bias is not None:
            const = (dense.bias[rows] * sign).expand(G.numel(), -1)
        else:
            const = lam.new_zeros(lam.shape[:2])
        return self._through_layers(G, gi, lam, const, k - 1, switch, torch.zeros_like(const))

    def _group_terms(self, gi: int, k: int) -> Tensor:
        """[g, m_k, 3]: `relax_terms(k)` at group gi's unstable neurons (0 on padding)."""
        key = ("T", gi, k)
        if key not in self.cache32:
            G, mk = self.groups[gi], self.m[gi][k]
            with torch.no_grad():
                idx, vmask = self.index[k]
                ids = _take(idx, G)[:, :mk].expand(G.numel(), -1)
                vm = _take(vmask, G)[:, :mk].unsqueeze(-1)
                terms = torch.stack(self.relax_terms(k), -1)[G]  # [g, N_k, 3]
                gathered = torch.gather(terms, 1, ids.unsqueeze(-1).expand(-1, -1, 3))
                self.cache32[key] = gathered * vm
        return self.cache32[key]

    def _group_vectors(self, gi: int, i: int, kind: str) -> Tensor:
        """Per-group columns for a layer-wise step at layer i, per unit |coefficient| on a_i:
        [g, N_i, 1] the relaxation's budget ("relax"), plus the next GEMM's with W_i ("gemm"),
        or at the switch ("switch") [g, N_i, 2] (H_i, delta_i) per unit |coefficient| on h_i."""
        key = ("L", gi, i, kind)
        if key not in self.cache32:
            G = self.groups[gi]
            with torch.no_grad():
                if kind == "switch":
                    cols = torch.stack(self.magnitude_terms(i), -1)
                else:  # |new coefficients| <= |lam| max|slope| (1 + 3u): one product
                    cols = self.relax_terms(i)[2]
                    if kind == "gemm":
                        rel = self.prop.relaxation(self.chain.acts[i])
                        w = torch.maximum(rel.lw.abs(), rel.uw.abs())[:, 0]
                        cols = cols + 1.01 * w * self.prop.budget(self.chain.dense[i])
                    cols = cols.unsqueeze(-1)
                self.cache32[key] = cols[G]
        return self.cache32[key]

    def _through_layers(
        self,
        G: Tensor,
        gi: int,
        lam: Tensor,
        const: Tensor,
        top: int,
        switch: int,
        err: Tensor,
    ) -> Tensor:
        """Lower bounds [g, R] of `lam . a_top + const` (lam [g, R, N_top]): relax layers top
        .. switch one by one through the weights, then the variable form below `switch`.
        err [g, R] is the rows' rounding budget so far; each step here adds what the generic
        backward pass adds for it (a relaxation, a product with W_i), on the node values."""
        dt = lam.dtype
        for i in range(top, switch - 1, -1):
            uw, dw, ub, db = (t[G] for t in self._relaxation_terms(i))
            with torch.no_grad():  # this relaxation and (i > switch) the product with W_i
                kind = "gemm" if i > switch else "relax"
                err = err + torch.bmm(lam.abs(), self._group_vectors(gi, i, kind))[..., 0]
            rl = lam.clamp(min=0)
            icpt = torch.bmm(lam, ub.transpose(1, 2)) + torch.bmm(rl, db.transpose(1, 2))
            with torch.no_grad():
                err = err + 2 * unit(dt) * (const.abs() + icpt[..., 0].abs())
            const = const + icpt[..., 0]
            lam = lam * uw + rl * dw  # coefficients on h_i
            if i > switch:
                with torch.no_grad():
                    err = err + 2 * unit(dt) * const.abs()
                layer = self.ops[self.chain.dense[i]]
                if layer.bias is not None:
                    const = const + lam @ layer.bias
                lam = lam @ layer.weight  # one GEMM for the whole group
        block = _take_block(self.layer(switch), G, self.keep[gi][switch], lam.shape[-1])
        with torch.no_grad():
            # into the variable form: |terms| |lam|^T H_switch (+ the constant), the GEMM
            # with P_switch and the error P_switch carries
            Hd = torch.bmm(lam.abs(), self._group_vectors(gi, switch, "switch"))
            S = Hd[..., 0] + const.abs()
            err = err + Hd[..., 1] + gamma(block.shape[-1] + 4, dt) * S
        C = torch.matmul(block, lam.transpose(1, 2))  # [g, s_j, R]
        C = torch.cat([C[:, :1] + const.unsqueeze(1), C[:, 1:]], 1)
        return self._substitute(C, switch - 1, gi, S, err)

    # --- float32 rows with a rounding budget ---------------------------------------------------
    # Every product below runs in float32 on float64 data. Standard floating-point error
    # analysis bounds what each step can lose: a length-n dot product errs by at most
    # gamma_n sum |a_i b_i| (gamma_n = n u / (1 - n u), u = 2^-24), whatever the summation
    # order. E [g, R] accumulates those bounds as a bound on the change of the represented
    # linear function over the box (coefficients times magnitude bounds V of the variables),
    # S [g, R] bounds |C|^T V of the current coefficients; the row's bound is the float64
    # concretisation minus E, so it stays a bound.

    def _magnitudes(self, gi: int, k: int) -> Tensor:
        """V [g, s_k]: bounds on |v| in group gi's layout of layer k's prefix (1 for the
        constant row, the inputs, then each earlier layer's unstable activations)."""
        key = ("V", gi, k)
        if key not in self.cache32:
            G = self.groups[gi]
            if k == 0:
                x = torch.maximum(self.x_lo[G].abs(), self.x_hi[G].abs())
                V = torch.cat([torch.ones_like(x[:, :1]), x], 1)
            else:
                idx, vmask = self.index[k - 1]
                mk = self.m[gi][k - 1]
                a = self._activation_magnitude(k - 1)[G]
                ids = _take(idx, G)[:, :mk].expand(G.numel(), -1)
                a_u = torch.gather(a, 1, ids) * _take(vmask, G)[:, :mk]
                V = torch.cat([self._magnitudes(gi, k - 1), a_u], 1)
            self.cache32[key] = V
        return self.cache32[key]

    def _activation_magnitude(self, k: int) -> Tensor:
        """[B, N_k] bounds on |act(h_k)| from the (sound) pre-activation bounds."""
        key = ("A", k)
        if key not in self.cache32:
            lo, hi = self.prop.known[self.chain.dense[k]]
            act = self.ops[self.chain.acts[k]]
            self.cache32[key] = torch.maximum(act.fn(lo).abs(), act.fn(hi).abs())
        return self.cache32[key]

    def _blocks32(self, gi: int, k: int) -> tuple:
        """Layer k's variable-form block for group gi in float32, with the budget vectors."""
        key = ("B", gi, k)
        if key not in self.cache32:
            PT_u, uw, dw, ub, db = self._block(gi, k)
            m = self.m[gi][k]
            V = self._magnitudes(gi, k)
            Pabs = PT_u.abs()
            Ht = torch.matmul(V.unsqueeze(1), Pabs)  # [g, 1, m]: sum |terms| of h, >= |h|
            auw, adw = uw.transpose(1, 2).abs(), dw.transpose(1, 2).abs()
            T = _gamma(3) * (auw + adw) * Ht + _gamma(m + 3) * (ub.abs() + db.abs())
            Y = _gamma(m + 2) * Ht  # GEMM with the float32 P (cast and products)
            P, Q = T + auw * Y, adw * Y
            ubx = torch.cat([_batched(ub, Ht), -P, -auw * Ht], 1)  # [g, 3, m]
            dbx = torch.cat([_batched(db, Ht), 2 * P + Q, (2 * auw + adw) * Ht], 1)
            self.cache32[key] = (
                PT_u.float(), uw.float(), dw.float(), ubx.float(), dbx.float(), _gamma(m + 2)
            )  # fmt: skip
        return self.cache32[key]

    def _substitute32(self, C: Tensor, top: int, gi: int, E: Tensor, S: Tensor) -> Tensor:
        """`_substitute` in float32 with the rounding budget E (and |C|^T V bound S), [g, R]:
        float64 lower bounds."""
        for k in range(top, -1, -1):
            PT_u, uw, dw, ubx, dbx, gk = self._blocks32(gi, k)
            start, mk = self.keep[gi][k].numel(), self.m[gi][k]
            coef = C[:, start : start + mk]
            rc = coef.clamp(min=0)
            new = coef * uw
            new.addcmul_(rc, dw)
            t = torch.bmm(_batched(ubx, coef), coef) + torch.bmm(_batched(dbx, rc), rc)
            icpt = t[:, 0]
            # relaxation lines, new and intercept; the GEMM on the prefix (|C_prefix|^T V <=
            # S); the constant's addition
            E = E + t[:, 1] + gk * S + 2 * U32 * (S + icpt.abs())
            S = S + t[:, 2] + icpt.abs()
            C = torch.baddbmm(C[:, :start], _batched(PT_u, new), new)
            C[:, 0] += icpt
        c, rad = self.centre_radius[gi]
        X = C[:, 1:].double()
        if X.shape[0] == 1:
            val = c @ X[0] - rad @ X[0].abs()
        else:
            val = torch.bmm(c, X) - torch.bmm(rad, X.abs())
        return C[:, 0].double() + val[:, 0] - 1.01 * E.double()

    def _layerwise32(
        self, G: Tensor, gi: int, k: int, cols: Tensor, sides: str, switch: int
    ) -> Tensor:
        """`_layerwise` in float32 with the rounding budget (see `_substitute32`)."""
        dense = self.ops[self.chain.dense[k]]
        rows, sign = _signed_rows(cols, sides, torch.float32)
        g = G.numel()
        W32, Wmag = self._weight32(k)  # Wmag [B, N_k]: |W_k| A_{k-1} + |b_k| (float32)
        lam = (W32[rows] * sign[:, None]).expand(g, -1, -1)
        # the rows' cast to float32: u (|W_k| A_{k-1} + |b_k|) at each row
        E = torch.gather(Wmag[G], 1, rows.expand(g, -1)) * (U32 * 1.01)
        if dense.bias is not None:
            const = (dense.bias.float()[rows] * sign).expand(g, -1)
        else:
            const = torch.zeros_like(E)
        block, V, vl_s, vr_s = self._switch32(gi, switch)
        for i in range(k - 1, switch - 1, -1):
            uw, dw = (t[G] for t in self._relaxation32(i))
            if i > switch:
                vl, vr = (t[G] for t in self._budget_vectors(i))
            else:
                vl, vr = vl_s, vr_s
            rl = lam.clamp(min=0)
            t = torch.bmm(lam, vl) + torch.bmm(rl, vr)
            icpt = t[..., 0]
            const = const + icpt
            E = E + t[..., 1] + 2 * U32 * (const.abs() + icpt.abs())
            new = lam * uw
            new.addcmul_(rl, dw)
            lam = new
            if i > switch:
                layer = self.ops[self.chain.dense[i]]
                W32_i, _ = self._weight32(i)
                if layer.bias is not None:
                    bt = lam @ layer.bias.float()
                    const = const + bt
                    E = E + 2 * U32 * (const.abs() + bt.abs())
                lam = lam @ W32_i
        C = torch.matmul(block, lam.transpose(1, 2))  # [g, s_j, R]
        C[:, 0] += const
        E = E + 2 * U32 * (C[:, 0].abs() + const.abs())
        S = torch.bmm(V.unsqueeze(1), C.abs())[:, 0] * 1.01
        return self._substitute32(C, switch - 1, gi, E, S)

    def _relaxation32(self, i: int) -> tuple[Tensor, Tensor]:
        """(uw, lw - uw) of layer i in float32, [B, 1, N_i]."""
        key = ("R", i)
        if key not in self.cache32:
            uw, dw, _, _ = self._relaxation_terms(i)
            self.cache32[key] = (uw.float(), dw.float())
        return self.cache32[key]

    def _vectors(self, i: int, Y: Tensor, G: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Per neuron of layer i: the intercept and budget columns ([.., N_i, 2] float32) for
        a layer-wise step whose next product errs by at most Y per unit coefficient (Y for
        the whole batch, or for the samples G)."""
        uw, dw, ub, db = (t[:, 0] for t in self._relaxation_terms(i))
        lo, hi = self.prop.known[self.chain.dense[i]]
        H = torch.maximum(lo.abs(), hi.abs())
        n = uw.shape[1]
        auw, adw = uw.abs(), dw.abs()
        T = _gamma(3) * (auw + adw) * H + _gamma(n + 3) * (ub.abs() + db.abs())
        if G is not None:  # a group's switch layer
            T, auw, adw, ub, db = (t[G] for t in (T, auw, adw, ub, db))
        P, Q = T + auw * Y, adw * Y
        vl = torch.stack([ub, -P], -1).float()
        vr = torch.stack([db, 2 * P + Q], -1).float()
        return vl, vr

    def _budget_vectors(self, i: int) -> tuple[Tensor, Tensor]:
        """`_vectors` of layer i when the next step is the product with W_i (whole batch)."""
        key = ("L", i)
        if key not in self.cache32:
            _, Wmag = self._weight32(i)
            n = self.ops[self.chain.dense[i]].shape[0]
            self.cache32[key] = self._vectors(i, _gamma(n + 2) * Wmag.double())
        return self.cache32[key]

    def _switch32(self, gi: int, j: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Group gi's layer-j block of P in float32, its V (float32) and the budget vectors
        of the step into the variable form at layer j."""
        key = ("S", gi, j)
        if key not in self.cache32:
            G = self.groups[gi]
            n = self.ops[self.chain.dense[j]].shape[0]
            block = _take_block(self.layer(j), G, self.keep[gi][j], n)
            V = self._magnitudes(gi, j)
            Ht = torch.matmul(V.unsqueeze(1), block.abs())[:, 0]  # [g, N_j]
            vl, vr = self._vectors(j, _gamma(n + 2) * Ht, G)
            self.cache32[key] = (block.float(), V.float(), vl, vr)
        return self.cache32[key]

    def _weight32(self, i: int) -> tuple[Tensor, Tensor]:
        """W_i in float32 and [B, N_i] bounds |W_i| A_{i-1} + |b_i| on the sums of |terms| of
        h_i (float32)."""
        key = ("W", i)
        if key not in self.cache32:
            layer = self.ops[self.chain.dense[i]]
            mag = self._activation_magnitude(i - 1) @ layer.weight.abs().T
            if layer.bias is not None:
                mag = mag + layer.bias.abs()
            self.cache32[key] = (layer.weight.float(), mag.float())
        return self.cache32[key]

    def _substitute(self, C: Tensor, top: int, gi: int, S: Tensor, err: Tensor) -> Tensor:
        """Relax the unstable variables of layers top..0 into the inputs, then concretise.

        A coefficient c on a variable a with lw h + lb <= a <= uw h + ub becomes
        c uw + relu(c) (lw - uw) on h, and adds c ub + relu(c) (lb - ub) to the constant.
        Works on sample group gi, with every layer's variables trimmed to the group.
        S [g, R] bounds the rows' sums of |terms| and err [g, R] is their rounding budget so
        far (see the module docstring); the result is lowered by the final budget.
        """
        dt = C.dtype
        for k in range(top, -1, -1):
            PT_u, uw, dw, ub, db = self._block(gi, k)
            start, mk = self.keep[gi][k].numel(), self.m[gi][k]
            coef = C[:, start : start + mk]
            with torch.no_grad():
                # |coef| . (g, max|slope| delta, step) at layer k's unstable neurons
                D = torch.bmm(coef.abs().transpose(1, 2), self._group_terms(gi, k))  # [g, R, 3]
                S = S + D[..., 0]
                # the relaxation, the error P_k carries, the GEMM (mk terms) onto the prefix
                # and the constant's addition
                err = err + D[..., 2] + D[..., 1] + gamma(mk + 4, dt) * S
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
        with torch.no_grad():  # concretisation (centre and radius rounded too)
            err = err + gamma(2 * X.shape[1] + 8, dt) * S
        return round_down(C[:, 0] + val[:, 0] - err, 1.0)


def _signed_rows(cols: Tensor, sides: str, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Neuron ids [g or 1, R] of the bounded rows and their signs [R] (+1: lower bound of
    +e_i, -1: lower bound of -e_i, i.e. minus the upper bound), in the order rows() returns."""
    signs = {"both": (1.0, -1.0), "lower": (1.0,), "upper": (-1.0,)}[sides]
    rows = torch.cat([cols] * len(signs), 1)
    sign = torch.cat(
        [torch.full((cols.shape[1],), v, dtype=dtype, device=cols.device) for v in signs]
    )
    return rows, sign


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
