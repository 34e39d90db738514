"""`compute_bounds`: the one entry point of the bound engine."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from spvt_rl.bounds.chain import STRATEGIES, find_chain
from spvt_rl.bounds.crown import InputRows, Propagator, Settings
from spvt_rl.bounds.errors import BoundsError
from spvt_rl.bounds.graph import build_graph

#: Default samples per pass for dense chains (MLPs) when `max_batch` is not given.
AUTO_CHAIN_BATCH = 256

#: method name -> (how intermediate bounds are computed, how the output is bounded)
METHODS = {
    "ibp": ("ibp", "ibp"),
    "crown": ("crown", "crown"),
    "crown-ibp": ("ibp", "crown"),
    "alpha-crown": ("crown", "alpha"),
}


def normalize_method(method: str) -> str:
    """Accept `crown_ibp` / `alpha_crown` (config file names) and any capitalisation."""
    name = str(method).strip().lower().replace("_", "-")
    if name not in METHODS:
        raise BoundsError(f"unknown bound method {method!r}; choose one of {sorted(METHODS)}")
    return name


def _as_tuple(x: Tensor | Sequence[Tensor], what: str) -> tuple[Tensor, ...]:
    if isinstance(x, Tensor):
        return (x,)
    if isinstance(x, (tuple, list)) and x and all(isinstance(t, Tensor) for t in x):
        return tuple(x)
    raise BoundsError(f"{what} must be a tensor or a non-empty tuple of tensors")


def _validate(lower: tuple[Tensor, ...], upper: tuple[Tensor, ...]) -> None:
    if len(lower) != len(upper):
        raise BoundsError(f"{len(lower)} lower bounds but {len(upper)} upper bounds")
    dtype, device, batch = lower[0].dtype, lower[0].device, None
    for k, (lo, hi) in enumerate(zip(lower, upper)):
        name = f"input {k}" if len(lower) > 1 else "input"
        if lo.shape != hi.shape:
            raise BoundsError(f"{name}: lower has shape {tuple(lo.shape)}, upper {tuple(hi.shape)}")
        if lo.dim() < 2:
            raise BoundsError(
                f"{name}: boxes need a batch dimension and a feature dimension, got shape "
                f"{tuple(lo.shape)} (use x[None] for a single sample)"
            )
        for t in (lo, hi):
            if not t.is_floating_point():
                raise BoundsError(f"{name}: bounds must be floating point, got {t.dtype}")
            if t.dtype != dtype:
                raise BoundsError(f"all bounds must share one dtype ({dtype} and {t.dtype} given)")
            if t.device != device:
                raise BoundsError(f"all bounds must be on one device ({device} and {t.device})")
        if batch is None:
            batch = lo.shape[0]
        elif lo.shape[0] != batch:
            raise BoundsError(f"{name}: batch size {lo.shape[0]} differs from {batch}")
        with torch.no_grad():
            if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
                raise BoundsError(f"{name}: bounds contain NaN or infinite values")
            bad = lo > hi
            if bad.any():
                where = tuple(int(i) for i in bad.nonzero()[0])
                raise BoundsError(
                    f"{name}: lower > upper at index {where} "
                    f"({float(lo[where]):.6g} > {float(hi[where]):.6g})"
                )


def compute_bounds(
    module: nn.Module,
    lower: Tensor | Sequence[Tensor],
    upper: Tensor | Sequence[Tensor],
    method: str = "crown",
    *,
    intersect: bool = True,
    intersect_intermediate: bool = True,
    max_batch: int | None = None,
    max_spec: int | None = None,
    memory_budget_mb: float = 256.0,
    sparse: bool = True,
    crown_max_neurons: int | None = None,
    intermediate: str | None = None,
    alpha_iterations: int = 20,
    alpha_lr: float = 0.5,
    alpha_lr_decay: float = 0.98,
    smooth_s_shaped: bool = True,
    fast_path: bool = True,
    chain_strategy: str = "auto",
    row_precision: str = "same",
    input_rows: InputRows | None = None,
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor, Tensor]:
    """Elementwise bounds on `module(x)` for every `x` in the per-sample boxes.

    Args:
        module: any `nn.Module` whose forward traces with torch.fx into supported ops; it is
            called as `module(*inputs)`. BatchNorm/Dropout must be in eval mode.
        lower, upper: `[B, ...]` tensors (or tuples of them, one per forward argument) with
            `lower <= upper`; one dtype and device. float64 boxes compute in float64 even for
            float32 modules. Bounds hold for the real-number network (weights and literals as
            exact reals): every bound carries a rounding budget in the boxes' dtype (float32
            boxes: float32's unit roundoff), see `spvt_rl.bounds.rounding`. A module whose
            parameters are more precise than the boxes is refused (its weights would round).
        method: `ibp`, `crown` (CROWN intermediates and output), `crown-ibp` (IBP
            intermediates, CROWN output) or `alpha-crown` (CROWN intermediates, output bounds
            optimised over the relaxation parameters, starting from CROWN).
        intersect: intersect the returned bound with the IBP bound and with the natural range
            of the last activation (tanh: [-1, 1]). `False` gives the raw CROWN result, as
            other CROWN implementations (auto_LiRPA's "CROWN") report it.
        intersect_intermediate: also intersect every CROWN intermediate (pre-activation) bound
            with the IBP image of the bounds before it, and use those tighter IBP images at
            the end. Sound and often much tighter (tighter relaxations downstream; not on every
            output, since ReLU's adaptive lower slope is not monotone in the bounds), and on
            the authors' CARLA pair faster too (`tools/bench_bounds.py --vs-auto-lirpa`), so
            on by default; `False` (with `intersect=False`) gives the standard CROWN bound
            that other implementations report.
        max_batch: process at most this many samples at a time (caps memory). Default: all
            at once, or 256 for dense chains (MLPs), whose fast pass stores per-sample matrices.
        max_spec: at most this many neurons per backward pass (default: from the budget).
        memory_budget_mb: target size of one coefficient tensor when choosing `max_spec`.
        sparse: bound a pre-activation that feeds only ReLUs by CROWN only where IBP cannot
            prove the neuron stable; the stable ones keep their IBP bounds (much less work).
            Their relaxation is exact either way, but the result is not always the same as
            with `sparse=False`: there those neurons take CROWN bounds, which (without
            `intersect_intermediate`) can be looser than IBP, even unstable, and the IBP
            terms of later layers change with them, so the two results can differ slightly
            in either direction. Both are sound.
        crown_max_neurons: pre-activation layers that would need CROWN bounds for more
            neurons than this keep their IBP bounds instead (sound, looser, much faster on
            large convolutional layers). None: no cap.
        intermediate: alpha-crown only: "crown" (default) or "ibp" intermediate bounds.
        alpha_iterations, alpha_lr, alpha_lr_decay: Adam steps, learning rate and its
            per-step decay for alpha-crown.
        smooth_s_shaped: the tanh/sigmoid relaxation of auto_LiRPA's newest release (the
            midpoint tangent where it is a valid bound; it differs from the classic CROWN
            relaxation only on intervals that straddle 0). On by default: it costs the same
            and is tighter on balance (on the authors' CARLA generator with the README's SPVT
            controller, tighter on 3.6% to 19.8% of the outputs by up to 0.13, looser on at most
            1.6% by at most 5.4e-4; `tools/bench_bounds.py --vs-auto-lirpa`); False gives the
            classic relaxation (the shipped configs pin it, so the shipped figures reproduce).
        fast_path: use the exact dense-chain pass for MLP-shaped graphs (same bounds up to
            rounding, much faster); False forces the generic backward pass.
        chain_strategy: how the fast path substitutes the rows of intermediate layers:
            "variables" (in terms of the unstable neurons below; cheap when few are
            unstable), "layers" (layer by layer through the weights, then the variable form
            near the inputs; cheap when most are unstable) or "auto" (per sample group, the
            cheaper of the two by a flop count). All three give the same bounds in exact
            arithmetic; their rounding budgets differ (with float32 rows by enough to change a
            few marginal reach verdicts: 0.74 against 0.77 of lane's SPVT states at K = 20).
        row_precision: "same" (the boxes' dtype) or "float32": with float64 boxes, the fast
            path's intermediate-bound products run in float32 (about twice as fast on a CPU)
            and each such bound is lowered by a worst-case bound on its float32 rounding
            error, so it stays a bound; the output bound itself is computed in float64.

        input_rows: also bound the rows y_r = f(x)[index_r] + sum_k <W_k[r], x_k> of an
            `InputRows` spec, in the same pass (CROWN keeps the terms' linear dependence on
            the inputs until the box is concretised: a relational bound, e.g. a state plus
            the control it receives). Then four tensors are returned: lb, ub, row_lb, row_ub
            ([B, R] each).

    Returns:
        `(lb, ub)` shaped like `module(x)` (plus `(row_lb, row_ub)` with `input_rows`);
        differentiable w.r.t. the module's parameters.
    """
    if not isinstance(module, nn.Module):
        raise BoundsError(f"module must be an nn.Module, got {type(module).__name__}")
    name = normalize_method(method)
    lows, highs = _as_tuple(lower, "lower"), _as_tuple(upper, "upper")
    _validate(lows, highs)
    intermediate_kind, final = METHODS[name]
    if intermediate is not None:
        if name != "alpha-crown":
            raise BoundsError("`intermediate` is an alpha-crown option")
        if intermediate not in ("crown", "ibp"):
            raise BoundsError(f"intermediate must be 'crown' or 'ibp', got {intermediate!r}")
        intermediate_kind = intermediate
    for label, v in (("max_batch", max_batch), ("max_spec", max_spec)):
        if v is not None and int(v) < 1:
            raise BoundsError(f"{label} must be a positive integer, got {v}")
    if alpha_iterations < 0 or alpha_lr <= 0:
        raise BoundsError("alpha_iterations must be >= 0 and alpha_lr > 0")
    settings = Settings(
        intermediate=intermediate_kind,
        final=final,
        intersect=bool(intersect),
        intersect_intermediate=bool(intersect_intermediate),
        sparse=bool(sparse),
        max_spec=max_spec,
        crown_max_neurons=crown_max_neurons,
        memory_budget=int(memory_budget_mb * 2**20),
        alpha_iterations=int(alpha_iterations),
        alpha_lr=float(alpha_lr),
        alpha_lr_decay=float(alpha_lr_decay),
        fast_path=bool(fast_path),
        chain_strategy=_chain_strategy(chain_strategy),
        row_precision=_row_precision(row_precision, lows[0].device),
    )
    device = lows[0].device
    for p in list(module.parameters()) + list(module.buffers()):
        if p.device != device:
            raise BoundsError(f"module is on {p.device} but the boxes are on {device}")
        break
    if final == "alpha" and torch.is_inference_mode_enabled():
        # Optimising the relaxation needs autograd; inference tensors cannot take part.
        with torch.inference_mode(False):
            lows = tuple(t.clone() for t in lows)
            highs = tuple(t.clone() for t in highs)
            return _run(module, lows, highs, settings, max_batch, smooth_s_shaped, input_rows)
    return _run(module, lows, highs, settings, max_batch, smooth_s_shaped, input_rows)


def _chain_strategy(value: str) -> str:
    if value not in STRATEGIES:
        raise BoundsError(f"chain_strategy must be one of {', '.join(STRATEGIES)}, got {value!r}")
    return value


def _row_precision(value: str, device: torch.device) -> str:
    if value not in ("same", "float32"):
        raise BoundsError(f"row_precision must be 'same' or 'float32', got {value!r}")
    if value == "float32" and device.type == "cuda" and torch.backends.cuda.matmul.allow_tf32:
        raise BoundsError(
            "row_precision='float32' assumes IEEE float32 products; TF32 matmuls are enabled "
            "(torch.backends.cuda.matmul.allow_tf32), so its rounding budget would not hold"
        )
    return value


def _check_input_rows(rows: InputRows, lows: tuple[Tensor, ...], n_out: int) -> None:
    if not isinstance(rows, InputRows):
        raise BoundsError(f"input_rows must be an InputRows, got {type(rows).__name__}")
    index = rows.index
    if index.ndim != 1 or index.dtype != torch.long or index.numel() == 0:
        raise BoundsError("input_rows.index must be a non-empty 1-D long tensor")
    if int(index.min()) < 0 or int(index.max()) >= n_out:
        raise BoundsError(f"input_rows.index must lie in [0, {n_out}) (the module's outputs)")
    if len(rows.weights) != len(lows):
        raise BoundsError(
            f"input_rows has {len(rows.weights)} weight entries for {len(lows)} inputs"
        )
    for k, (W, lo) in enumerate(zip(rows.weights, lows)):
        want = (index.numel(), *lo.shape[1:])
        if W is not None and tuple(W.shape) != want:
            raise BoundsError(
                f"input_rows.weights[{k}] must have shape {want}, got {tuple(W.shape)}"
            )
        if W is not None and not torch.isfinite(W).all():
            raise BoundsError(f"input_rows.weights[{k}] contains NaN or infinite values")


def _run(module, lows, highs, settings, max_batch, smooth, input_rows=None) -> tuple:
    centres = [(lo + hi) / 2 for lo, hi in zip(lows, highs)]
    graph = build_graph(module, centres, lows[0].dtype, smooth)
    batch = lows[0].shape[0]
    if max_batch is None:
        # The dense-chain pass keeps per-sample coefficient matrices: cap the chunk so they
        # stay around a hundred MB; the generic pass caps memory by chunking rows instead.
        chain = settings.fast_path and settings.final != "ibp" and find_chain(graph) is not None
        step = min(batch, AUTO_CHAIN_BATCH) if chain else batch
    else:
        step = int(max_batch)
    if input_rows is not None:
        _check_input_rows(input_rows, lows, math.prod(graph.ops[graph.output].shape))
    out_lo, out_hi, row_lo, row_hi = [], [], [], []
    for k in range(0, batch, step):
        boxes = [(lo[k : k + step], hi[k : k + step]) for lo, hi in zip(lows, highs)]
        propagator = Propagator(graph, boxes, settings, input_rows)
        lo, hi = propagator.run()
        out_lo.append(lo)
        out_hi.append(hi)
        if input_rows is not None:
            row_lo.append(propagator.extra[0])
            row_hi.append(propagator.extra[1])
    result = (torch.cat(out_lo), torch.cat(out_hi)) if len(out_lo) > 1 else (out_lo[0], out_hi[0])
    if input_rows is None:
        return result
    return (*result, torch.cat(row_lo), torch.cat(row_hi))
