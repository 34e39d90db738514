"""Bound propagation over a `BoundGraph`: IBP, backward CROWN and alpha-CROWN.

Walk the graph once in topological order. Every node gets an interval ("known bounds"): inputs
get their box, other nodes the IBP image of their inputs' known bounds, and the pre-activation
nodes (inputs of ReLU/Tanh/...) additionally a backward-CROWN bound when the method asks for
CROWN intermediates. The output is then bounded by one more backward pass (CROWN) or by the
optimised version of it (alpha-CROWN), and finally intersected with its IBP bound and with the
natural range of the last activation.

Floating point: every bound computed here holds for the real-number network (see
`spvt_rl.bounds.rounding`). IBP images move outward by each op's budget vector; a backward pass
accumulates, next to its value, |A| . budget for every step it takes (affine ops, relaxations,
additions of coefficients, the concretisation over the box) and subtracts the total, rounded
down, from the lower bound it returns.

Work sharing: the batch is the leading dimension of every coefficient tensor, so each layer is
one large matrix product with the (shared) weight; a pre-activation feeding only ReLUs is
bounded by CROWN only where IBP cannot prove the neuron stable (a stable ReLU's relaxation is
exact whatever its bounds), one padded row set per sample; the first step back from a dense
layer gathers weight rows instead of multiplying by an identity; rows are chunked to cap memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from spvt_rl.bounds.chain import ChainPath, box_exact, find_chain
from spvt_rl.bounds.graph import BoundGraph
from spvt_rl.bounds.ops.activation import ActivationOp, Relaxation, ReLUOp
from spvt_rl.bounds.ops.base import (
    AffineOp,
    ConstantOp,
    InputOp,
    Interval,
    abs_dot,
    concretize,
    flat_sum,
    row_dot,
)
from spvt_rl.bounds.ops.linear import DenseOp
from spvt_rl.bounds.rounding import gamma, magnitude, round_down, round_up, unit, widen

#: Fewest rows (per sample) for which the dense-chain pass is used instead of the generic one.
CHAIN_MIN_ROWS = 4
#: on the CPU, a generic backward pass takes at most this many bytes of coefficients of its
#: widest node (all samples, lower and upper rows), so that a pass's tensors stay near the
#: last-level cache; more rows are more passes. The drone's CNN generator + controller at
#: batch 32 (float32): 1 or 2 rows per pass took 15% less time than 8 (the same bounds)
CPU_PASS_BYTES = 16 * 2**20


@dataclass
class Settings:
    """Resolved options of one `compute_bounds` call (see its docstring)."""

    intermediate: str  # "ibp" | "crown"
    final: str  # "ibp" | "crown" | "alpha"
    intersect: bool = True
    intersect_intermediate: bool = False
    sparse: bool = True
    max_spec: int | None = None
    crown_max_neurons: int | None = None
    memory_budget: int = 256 * 2**20
    alpha_iterations: int = 20
    alpha_lr: float = 0.5
    alpha_lr_decay: float = 0.98
    fast_path: bool = True
    chain_strategy: str = "auto"
    row_precision: str = "same"


@dataclass(frozen=True)
class InputRows:
    """Extra output rows y_r = f(x)[index[r]] + sum_k <weights[k][r], x_k>: `index` [R] (flat
    output indices), `weights` one [R, *shape_k] tensor (or None) per input."""

    index: Tensor
    weights: tuple[Tensor | None, ...]


class Propagator:
    """Bounds for one batch of input boxes."""

    def __init__(
        self,
        graph: BoundGraph,
        boxes: list[Interval],
        settings: Settings,
        input_rows: InputRows | None = None,
    ) -> None:
        self.graph = graph
        self.input_rows = input_rows
        self.extra: Interval | None = None
        self.ops = graph.ops
        self.boxes = boxes
        self.settings = settings
        self.batch = boxes[0][0].shape[0]
        self.known: dict[int, Interval] = {}
        self._mag: dict[int, Tensor] = {}  # max(|lo|, |hi|) of known bounds (no grad)
        self._bud: dict[int, Tensor | None] = {}  # rounding budget vectors of affine ops
        self._act_bud: dict[int, Tensor] = {}  # ... and of the cached relaxations
        self._relax: dict[int, Relaxation] = {}
        self._ancestors: dict[int, list[int]] = {}
        # nodes whose known bounds are within their CROWN bounds at every neuron
        self._crowned: set[int] = set()
        self.stats: dict[str, int] = {"rows": 0}
        chain = find_chain(graph) if settings.fast_path else None
        self.chain = (
            ChainPath(
                self, chain, strategy=settings.chain_strategy, row_precision=settings.row_precision
            )
            if chain is not None
            else None
        )

    # --- forward walk ------------------------------------------------------------------------
    def run(self) -> Interval:
        try:
            return self._run()
        finally:
            # ChainPath and Propagator refer to each other: break the cycle so the large
            # per-sample tensors are freed now, not at the next garbage collection.
            self.chain = None
            self._relax.clear()

    def _run(self) -> Interval:
        ops, s = self.ops, self.settings
        targets = {op.inputs[0] for op in ops if isinstance(op, ActivationOp)}
        crown_targets = s.intermediate == "crown"
        # Plain IBP (from the input box alone) for the final intersection, kept separately
        # when the known bounds are raw CROWN bounds (they can be looser than IBP somewhere).
        plain: dict[int, Interval] | None = (
            {} if crown_targets and s.intersect and not s.intersect_intermediate else None
        )
        for i, op in enumerate(ops):
            if isinstance(op, InputOp):
                self.known[i] = self.boxes[op.index]
            elif isinstance(op, ConstantOp):
                v = op.value.expand(self.batch, *op.shape)
                self.known[i] = (v, v)
            else:
                ibp = op.ibp(*[self.known[j] for j in op.inputs])
                if isinstance(op, AffineOp):
                    ibp = _widen(ibp, self.budget(i))
                if plain is not None:
                    ins = [plain.get(j, self.known[j]) for j in op.inputs]
                    plain[i] = op.ibp(*ins)
                    if isinstance(op, AffineOp):
                        with torch.no_grad():
                            bud = op.budget([magnitude(*b) for b in ins])
                        plain[i] = _widen(plain[i], bud)
                if i in targets and i != self.graph.output and crown_targets:
                    ibp = self.crown_intermediate(i, ibp)
                self.known[i] = ibp
        out = self.graph.output
        lo, hi = self.known[out] if plain is None else plain[out]
        if s.final != "ibp" and not (plain is None and self._final_is_ibp(out)):
            rows = self.ops[out].shape
            n = _numel(rows)
            c_lo, c_hi = self.final_bounds(out, n)
            c_lo, c_hi = c_lo.reshape(lo.shape), c_hi.reshape(hi.shape)
            if s.intersect:
                lo, hi = torch.maximum(lo, c_lo), torch.minimum(hi, c_hi)
            else:
                lo, hi = c_lo, c_hi
        if s.intersect:
            lo, hi = self.clip_natural(out, lo, hi)
        if self.input_rows is not None:
            self.extra = self.input_row_bounds(out, lo, hi)
        return lo, hi

    def _final_is_ibp(self, out: int) -> bool:
        """True when the output is a monotone activation whose input has CROWN bounds at every
        neuron, and the result is intersected with the activation applied to those bounds
        (`intersect`, with the intermediate bounds intersected too): then the CROWN bound
        through the output's relaxation is never the tighter one.

        (The upper line a x + b of the output's relaxation lies above act on the input's
        known bounds [l, u], so its maximum over [l, u] is at least act(u); CROWN bounds the
        output by the maximum of that line over the input's own CROWN bounds, which contain
        [l, u]. So the intersection keeps act(u), and the output's backward pass can be
        skipped, at no cost in tightness beyond rounding; the lower bound likewise.)"""
        s = self.settings
        op = self.ops[out]
        return (
            s.intersect
            and s.final == "crown"
            and isinstance(op, ActivationOp)
            and op.inputs[0] in self._crowned
        )

    def input_row_bounds(self, out: int, lo: Tensor, hi: Tensor) -> Interval:
        """Bounds on the rows y_r = f(x)[index_r] + sum_k <W_k[r], x_k> (`InputRows`).

        CROWN bounds them in one backward pass that carries the input terms along, so the
        linear dependence of f on the inputs and the added terms cancel before the box is
        concretised (tighter than adding two boxes). The result is intersected with that
        plain sum of boxes, which is also all that the ibp method gives.
        """
        spec = self.input_rows
        idx = spec.index.to(lo.device)
        flat_lo, flat_hi = lo.flatten(1)[:, idx], hi.flatten(1)[:, idx]
        ibp_lo, ibp_hi = flat_lo, flat_hi
        nodes = {op.index: i for i, op in enumerate(self.ops) if isinstance(op, InputOp)}
        for k, W in enumerate(spec.weights):
            if W is not None:
                W = W.to(lo.dtype)[None]
                # the concretisation and the sum round: gamma |W| m, then outward
                bud = self._concretize_budget(W, nodes[k])
                ibp_lo = round_down(ibp_lo + (concretize(W, *self.boxes[k]) - bud), 1.0)
                ibp_hi = round_up(ibp_hi - (concretize(-W, *self.boxes[k]) - bud), 1.0)
        if self.settings.final == "ibp":
            return ibp_lo, ibp_hi
        seeds = {}
        for k, W in enumerate(spec.weights):
            if W is not None:
                W = W.to(lo.dtype)
                seeds[k] = torch.cat([W, -W])[None]
        val = self.backward(out, idx[None, :], input_seeds=seeds)
        r = idx.numel()
        return torch.maximum(val[:, :r], ibp_lo), torch.minimum(-val[:, r:], ibp_hi)

    def clip_natural(self, out: int, lo: Tensor, hi: Tensor) -> Interval:
        op = self.ops[out]
        if isinstance(op, ActivationOp):
            a, b = op.natural_range
            if a is not None:
                lo, hi = lo.clamp(min=a), hi.clamp(min=a)
            if b is not None:
                lo, hi = lo.clamp(max=b), hi.clamp(max=b)
        return lo, hi

    def magnitude(self, j: int) -> Tensor:
        """[B, *shape] bound on |value| of node j over the box (from its known bounds)."""
        if j not in self._mag:
            with torch.no_grad():
                self._mag[j] = magnitude(*self.known[j])
        return self._mag[j]

    def budget(self, i: int) -> Tensor | None:
        """Rounding budget vector of affine op i (None: exact), from its inputs' bounds."""
        if i not in self._bud:
            with torch.no_grad():
                self._bud[i] = self.ops[i].budget([self.magnitude(j) for j in self.ops[i].inputs])
        return self._bud[i]

    def crown_intermediate(self, i: int, ibp: Interval) -> Interval:
        """CROWN bounds of pre-activation node `i` (only unstable neurons if it feeds ReLUs)."""
        s = self.settings
        if box_exact(self.graph, i):
            self._crowned.add(i)
            return ibp  # one affine map of the input box: IBP is exact
        lo, hi = ibp
        shape = lo.shape
        lo_f, hi_f = lo.reshape(self.batch, -1), hi.reshape(self.batch, -1)
        n = lo_f.shape[1]
        relu_only = all(isinstance(self.ops[c], ReLUOp) for c in self.graph.consumers[i])
        if s.sparse and relu_only:
            with torch.no_grad():
                unstable = (lo_f < 0) & (hi_f > 0)
                counts = unstable.sum(1)
                r = int(counts.max()) if counts.numel() else 0
            if r == 0 or (s.crown_max_neurons is not None and r > s.crown_max_neurons):
                return ibp
            idx, valid = _compact(unstable, r)
            pad = torch.zeros(self.batch, 1, dtype=lo.dtype, device=lo.device)
            plain_relu = all(self.ops[c].negative_slope == 0 for c in self.graph.consumers[i])
            if plain_relu:
                # Upper bounds first: a neuron they prove dead needs no lower bound (its
                # relaxation is 0 whatever l is, and so is its IBP image).
                _, c_hi = self.rows_bounds(i, idx, valid=valid, sides="upper")
                new_hi = _scatter(hi_f, pad, idx, valid, c_hi)
                with torch.no_grad():
                    alive = valid & (c_hi > 0)
                    r_alive = int(alive.sum(1).max())
                    slots, valid_l = _compact(alive, r_alive)
                    idx_l = torch.gather(idx, 1, slots)
                new_lo = lo_f
                if r_alive > 0:
                    c_lo, _ = self.rows_bounds(i, idx_l, valid=valid_l, sides="lower")
                    new_lo = _scatter(lo_f, pad, idx_l, valid_l, c_lo)
            else:
                c_lo, c_hi = self.rows_bounds(i, idx, valid=valid)
                new_lo = _scatter(lo_f, pad, idx, valid, c_lo)
                new_hi = _scatter(hi_f, pad, idx, valid, c_hi)
        else:
            if s.crown_max_neurons is not None and n > s.crown_max_neurons:
                return ibp
            new_lo, new_hi = self.all_bounds(i, n)
            self._crowned.add(i)
        if s.intersect_intermediate:
            new_lo, new_hi = torch.maximum(new_lo, lo_f), torch.minimum(new_hi, hi_f)
        return new_lo.reshape(shape), new_hi.reshape(shape)

    # --- backward passes ---------------------------------------------------------------------
    def _row_chunk(self, start: int) -> int:
        s = self.settings
        if s.max_spec is not None:
            return max(1, int(s.max_spec))
        width = max(_numel(self.ops[j].shape) for j in self.ancestors(start))
        item = self.boxes[0][0].element_size()
        per_row = 2 * width * item * self.batch  # two rows (lower, upper) per neuron
        chunk = max(1, s.memory_budget // per_row)
        if self.boxes[0][0].device.type == "cpu":
            chunk = min(chunk, max(1, CPU_PASS_BYTES // per_row))
        return chunk

    def rows_bounds(
        self, start: int, idx: Tensor, alphas=None, valid=None, sides: str = "both"
    ) -> tuple[Tensor | None, Tensor | None]:
        """Lower/upper CROWN bounds of neurons `idx` [Bx, R] (flat indices) of node `start`;
        `valid` [B, R] optionally marks the rows that matter (the rest may be left at 0);
        `sides` ("both", "lower", "upper") says which bounds to compute (None for the other)."""
        # The chain pass pays off with many rows per sample; a handful of rows (a narrow
        # layer, the output) is cheaper through the generic pass, which batches all samples.
        blocks = 2 if sides == "both" else 1
        use_chain = (
            alphas is None
            and self.chain is not None
            and start in self.chain.layer_of
            and blocks * idx.shape[1] > CHAIN_MIN_ROWS
        )
        if use_chain:  # works in small sample groups: memory is no concern
            chunk = idx.shape[1] if self.settings.max_spec is None else int(self.settings.max_spec)
        else:
            chunk = self._row_chunk(start)
        lows, highs = [], []
        for k in range(0, idx.shape[1], chunk):
            part = idx[:, k : k + chunk]
            if use_chain:
                part_valid = None if valid is None else valid[:, k : k + chunk]
                val = self.chain.rows(start, part, part_valid, sides)
            else:
                val = self.backward(start, part, alphas, sides)
            r = part.shape[1]
            if sides == "both":
                lows.append(val[:, :r])
                highs.append(-val[:, r:])
            elif sides == "lower":
                lows.append(val)
            else:
                highs.append(-val)
        return (torch.cat(lows, 1) if lows else None), (torch.cat(highs, 1) if highs else None)

    def all_bounds(self, start: int, n: int) -> Interval:
        idx = torch.arange(n, device=self.boxes[0][0].device)[None, :]
        return self.rows_bounds(start, idx)

    def ancestors(self, start: int) -> list[int]:
        if start not in self._ancestors:
            self._ancestors[start] = self.graph.ancestors(start)
        return self._ancestors[start]

    def relaxation(self, n: int) -> Relaxation:
        if n not in self._relax:
            op = self.ops[n]
            lo, hi = self.known[op.inputs[0]]
            r = op.relax(lo, hi)
            self._relax[n] = Relaxation(
                r.lw.unsqueeze(1),
                None if r.lb is None else r.lb.unsqueeze(1),
                r.uw.unsqueeze(1),
                None if r.ub is None else r.ub.unsqueeze(1),
            )
        return self._relax[n]

    def backward(
        self,
        start: int,
        idx: Tensor,
        alphas=None,
        sides: str = "both",
        input_seeds: dict[int, Tensor] | None = None,
    ) -> Tensor:
        """Lower bounds [B, 2R] of the rows (+e_idx, -e_idx) of node `start` ([B, R] of the
        +e rows for sides="lower", of the -e rows for sides="upper").

        `input_seeds` maps an input position k to extra coefficients [1, 2R, *shape_k] on that
        input, added to each row before concretisation (rows of f(x) + W x; signed like the
        rows).

        `alphas` (alpha-CROWN) maps activation nodes to their per-row parameters and gives the
        (detached) known bounds to relax with; None uses the cached CROWN relaxations.
        """
        ops = self.ops
        dtype = self.boxes[0][0].dtype
        device = idx.device
        signs = {"both": (1.0, -1.0), "lower": (1.0,), "upper": (-1.0,)}[sides]
        idx2 = torch.cat([idx] * len(signs), 1)
        sign = torch.cat(
            [torch.full((idx.shape[1],), v, dtype=dtype, device=device) for v in signs]
        )
        self.stats["rows"] += idx2.shape[1] * max(idx.shape[0], 1)
        acc: dict[int, Tensor] = {}
        total: Tensor | int = 0
        # rounding budget: err bounds the effect of every rounded step on the rows;
        # the additions into `total` err by at most gamma(terms) sum |term|
        err: Tensor | int = 0
        terms: list[Tensor] = []
        op = ops[start]
        order = self.ancestors(start)[::-1]
        if isinstance(op, DenseOp) and len(op.shape) == 1:
            A_in, bias = op.backward_rows(idx2, sign)  # exact: rows of W and b
            acc[op.inputs[0]] = A_in
            if bias is not None:
                total = total + bias
                terms.append(bias)
            order = order[1:]
        else:
            n = _numel(op.shape)
            A0 = torch.zeros(idx2.shape[0], idx2.shape[1], n, dtype=dtype, device=device)
            A0.scatter_(2, idx2.unsqueeze(-1), sign[None, :, None].expand(idx2.shape[0], -1, 1))
            acc[start] = A0.reshape(idx2.shape[0], idx2.shape[1], *op.shape)
        for node, A_seed in self._input_nodes(input_seeds).items():
            if node in order or node in acc:
                err = err + self._accumulate(acc, node, A_seed)
            else:  # the output does not read this input: its term is concretised alone
                term = concretize(A_seed, *self.boxes[self.ops[node].index])
                err = err + self._concretize_budget(A_seed, node)
                total = total + term
                terms.append(term)
        for node in order:
            A = acc.pop(node, None)
            if A is None:
                continue
            op = ops[node]
            if isinstance(op, InputOp):
                term = concretize(A, *self.boxes[op.index])
                err = err + self._concretize_budget(A, node)
            elif isinstance(op, ConstantOp):
                term = flat_sum(A * op.value)
                with torch.no_grad():
                    n = _numel(op.shape)
                    err = err + gamma(n, dtype) * flat_sum(A.abs() * op.value.abs())
            elif isinstance(op, ActivationOp):
                if alphas is not None and node in alphas[0]:
                    lo, hi = alphas[1][op.inputs[0]]
                    rel = op.relax_alpha(lo, hi, alphas[0][node])
                    with torch.no_grad():
                        bud = _relaxation_budget(rel, self.magnitude(op.inputs[0]).unsqueeze(1))
                        err = err + flat_sum(A.abs() * bud)
                else:
                    rel = self.relaxation(node)
                    with torch.no_grad():
                        err = err + abs_dot(A, self.relaxation_budget(node))
                A_new, term = _apply_relaxation(A, rel)
                err = err + self._accumulate(acc, op.inputs[0], A_new)
            else:
                assert isinstance(op, AffineOp)
                A_ins, term = op.backward(A)
                bud = self.budget(node)
                if bud is not None:
                    with torch.no_grad():
                        err = err + abs_dot(A, bud)
                for j, A_j in zip(op.inputs, A_ins):
                    if A_j is not None:
                        err = err + self._accumulate(acc, j, A_j)
            if isinstance(term, Tensor):
                total = total + term
                terms.append(term)
        if isinstance(total, int):
            return torch.zeros(self.batch, idx2.shape[1], dtype=dtype, device=device)
        with torch.no_grad():
            spread = sum(t.abs() for t in terms)
            err = err + gamma(len(terms), dtype) * spread
        return round_down(total - err, 1.0).expand(self.batch, idx2.shape[1])

    def _concretize_budget(self, A: Tensor, node: int) -> Tensor:
        """Rounding of A . c - |A| . r (centre and radius rounded too): gamma |A| . m."""
        with torch.no_grad():
            m = self.magnitude(node)
            return gamma(2 * _numel(self.ops[node].shape), m.dtype) * abs_dot(A, m)

    def _accumulate(self, acc: dict[int, Tensor], j: int, A: Tensor) -> Tensor | int:
        """Add A to the coefficients on node j; returns the budget of that addition."""
        if j not in acc:
            acc[j] = A
            return 0
        with torch.no_grad():
            m = self.magnitude(j)
            e = 1.01 * unit(A.dtype) * (abs_dot(acc[j], m) + abs_dot(A, m))
        acc[j] = acc[j] + A
        return e

    def relaxation_budget(self, n: int) -> Tensor:
        """Budget vector of the cached relaxation of activation n."""
        if n not in self._act_bud:
            rel = self.relaxation(n)
            with torch.no_grad():
                m = self.magnitude(self.ops[n].inputs[0])
                self._act_bud[n] = _relaxation_budget(rel, m.unsqueeze(1))[:, 0]
        return self._act_bud[n]

    def _input_nodes(self, seeds: dict[int, Tensor] | None) -> dict[int, Tensor]:
        """Graph node of each seeded input position."""
        if not seeds:
            return {}
        nodes = {op.index: i for i, op in enumerate(self.ops) if isinstance(op, InputOp)}
        return {nodes[k]: A for k, A in seeds.items()}

    # --- output ------------------------------------------------------------------------------
    def final_bounds(self, out: int, n: int) -> Interval:
        if self.settings.final == "alpha":
            return self.alpha_bounds(out, n)
        if (
            self.chain is not None
            and self.settings.intermediate == "crown"
            and 2 * n > CHAIN_MIN_ROWS
        ):
            # (the chain pass pays off with many rows; for the output alone after IBP
            # intermediates, the generic pass is cheaper)
            val = self.chain.output_rows()
            return val[:, :n], -val[:, n:]
        return self.all_bounds(out, n)

    def alpha_bounds(self, out: int, n: int) -> Interval:
        """alpha-CROWN on the output: optimise relaxation parameters per output row."""
        s = self.settings
        device = self.boxes[0][0].device
        acts = [j for j in self.ancestors(out) if isinstance(self.ops[j], ActivationOp)]
        chunk = self._row_chunk(out)
        lows, highs = [], []
        for k in range(0, n, chunk):
            idx = torch.arange(k, min(n, k + chunk), device=device)[None, :]
            rows = 2 * idx.shape[1]
            with torch.inference_mode(False), torch.enable_grad():
                fixed = {j: tuple(t.detach().clone() for t in self.known[j]) for j in self.known}
                params = {}
                for j in acts:
                    lo, hi = fixed[self.ops[j].inputs[0]]
                    a = self.ops[j].alpha_init(lo, hi, rows)
                    if a is not None:
                        params[j] = a.requires_grad_(True)
                best_val = None
                best = {j: a.detach().clone() for j, a in params.items()}
                steps = s.alpha_iterations if params else 0
                if steps:
                    optim = torch.optim.Adam(list(params.values()), lr=s.alpha_lr)
                    sched = torch.optim.lr_scheduler.ExponentialLR(optim, s.alpha_lr_decay)
                for it in range(steps + 1 if params else 0):
                    for j, a in params.items():
                        lo, hi = fixed[self.ops[j].inputs[0]]
                        self.ops[j].alpha_project(lo, hi, a)
                    val = self.backward(out, idx, (params, fixed))
                    with torch.no_grad():
                        if best_val is None:
                            improved = torch.ones_like(val, dtype=torch.bool)
                            best_val = val.detach().clone()
                        else:
                            improved = val > best_val
                            best_val = torch.maximum(best_val, val.detach())
                        for j, a in params.items():
                            best[j] = _select_rows(
                                improved, a.detach(), best[j], self.ops[j].alpha_batch_dim
                            )
                    if it == steps:
                        break
                    grads = torch.autograd.grad(-val.sum(), list(params.values()))
                    for a, g in zip(params.values(), grads):
                        a.grad = g
                    optim.step()
                    sched.step()
            # Recompute with the best parameters and the live (differentiable) known bounds.
            val = self.backward(out, idx, (best, self.known))
            r = idx.shape[1]
            lows.append(val[:, :r])
            highs.append(-val[:, r:])
        return torch.cat(lows, 1), torch.cat(highs, 1)


def _compact(mask: Tensor, r: int) -> tuple[Tensor, Tensor]:
    """Per sample, the positions where `mask` [B, N] holds, first, padded to r: (idx, valid)."""
    with torch.no_grad():
        order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :r]
        valid = torch.arange(r, device=mask.device)[None, :] < mask.sum(1)[:, None]
    return order, valid


def _scatter(base: Tensor, pad: Tensor, idx: Tensor, valid: Tensor, values: Tensor) -> Tensor:
    """`base` [B, N] with `values` [B, R] written at idx where valid (differentiably)."""
    n = base.shape[1]
    write = torch.where(valid, idx, n)  # column n is a scratch slot
    return torch.cat([base, pad], 1).scatter(1, write, values)[:, :n]


def _select_rows(improved: Tensor, new: Tensor, old: Tensor, batch_dim: int) -> Tensor:
    """Per (sample, row) take `new` where `improved` [B, R]; params have B at `batch_dim`."""
    shape = (1,) * batch_dim + tuple(improved.shape) + (1,) * (new.dim() - batch_dim - 2)
    return torch.where(improved.reshape(shape), new, old)


def _widen(bounds: Interval, budget: Tensor | None) -> Interval:
    return bounds if budget is None else widen(bounds[0], bounds[1], budget)


def _relaxation_budget(rel: Relaxation, m: Tensor) -> Tensor:
    """Per unit |coefficient|: the rounding of the new coefficients (one product each,
    felt at |x| <= m) and of the intercept sums (length n)."""
    n = _numel(tuple(m.shape[2:]))
    dtype = m.dtype
    w = torch.maximum(rel.lw.abs(), rel.uw.abs())
    bud = 2 * unit(dtype) * w * m
    b = None
    for t in (rel.lb, rel.ub):
        if t is not None:
            b = t.abs() if b is None else torch.maximum(b, t.abs())
    if b is not None:
        bud = bud + gamma(n + 2, dtype) * b
    return bud


def _apply_relaxation(A: Tensor, rel: Relaxation) -> tuple[Tensor, Tensor]:
    """Positive coefficients take the lower line, negative ones the upper line.

    A * where(A >= 0, lw, uw) is exactly pos * lw + neg * uw (one of the two terms is 0) in
    fewer passes over A, which on the drone's image layers is the cost; the intercepts are
    the same length-n sums (any order is within the pass's gamma_n budget)."""
    nonneg = A >= 0
    A_new = A * torch.where(nonneg, rel.lw, rel.uw)
    if rel.lb is None and rel.ub is None:
        return A_new, 0
    if rel.lb is None:
        return A_new, _intercepts(A.clamp(max=0), rel.ub)
    if rel.ub is None:
        return A_new, _intercepts(A.clamp(min=0), rel.lb)
    return A_new, flat_sum(A * torch.where(nonneg, rel.lb, rel.ub))


def _intercepts(T: Tensor, b: Tensor) -> Tensor:
    """sum over the neurons of T [Bx, R, *shape] * b: one product for a relaxation shared by
    the rows (b [Bb, 1, *shape]), elementwise for per-row ones (alpha-CROWN's [B, R, *shape])."""
    return row_dot(T, b[:, 0]) if b.shape[1] == 1 else flat_sum(T * b)


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n
