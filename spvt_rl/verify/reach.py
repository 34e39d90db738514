"""Closed-loop reachability: generator -> controller -> known dynamics, K steps of boxes.

For a batch of initial state boxes and k = 0..K-1:

1. condition box from the state box (`task.condition_bounds`);
2. action box of controller(generator(z, condition)) over z in the latent box and the condition
   box, from ONE `compute_bounds` pass through `perception_module(g, c, b)` (the exact fused
   dense chain for an additive generator + MLP controller where its precondition holds,
   `spvt_rl.verify.fusion`; else `PerceptionController(g, c)`); with
   `image_eps > 0` (Assumption 1's epsilon, L-inf) two passes instead: the generator's image
   box, widened by eps and clipped to [-1, 1] (sound because true camera images lie in [-1, 1],
   the project's image convention), then the controller on that image box;
3. next state box from `task.step_bounds` (sound interval dynamics); with `coupled=True` and a
   task that offers `step_coupling` (the bicycle tasks), the same bound pass also bounds rows
   that tie the action to the state it acts on (a + psi / k), and `task.coupled_step_bounds`
   uses them: the steering's correction of the heading is kept (`spvt_rl.tasks.coupling`);
4. safety check `task.box_is_safe` (a box with any non-finite bound is unsafe).

With `split_widths`, a sample's reachable set is a union of pieces carried from step to step:
steps 1-3 run on each piece, step 4 asks every next piece to be safe, and the next pieces are
put back on a grid of at most `max_pieces` cells (`spvt_rl.verify.split`). Tighter, at the
price of one bound pass per piece; the per-step boxes reported are the hulls of the pieces.
With `stop_when_decided` too, pieces whose dynamics-only reach is safe to step K leave the grid
and are stepped under any action (no bound pass); they stay in the union.

A sample whose box is found unsafe stops being propagated: its later boxes are *frozen* at the
last computed box (the unsafe one), and `propagated[t, i]` says whether box t of sample i was
actually computed. `verified_steps[i]` is the largest k such that boxes 0..k are all verified
safe (K when all are; -1 when the initial box itself is unsafe).

Differentiable: with `keep_graph=True` the boxes carry the autograd graph to the networks'
parameters (and to s0 if it requires grad) for the safety loss; by default the pass runs under
`torch.no_grad()` (verification only).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.fx as fx
import torch.nn.functional as F
from torch import Tensor, nn

from spvt_rl.bounds import InputRows, compute_bounds
from spvt_rl.models.closed_loop import perception_module
from spvt_rl.tasks.base import Task
from spvt_rl.verify.dynamics_only import (
    dynamics_only_reach,
    dynamics_only_step,
    full_action_box,
    safe_rows,
)
from spvt_rl.verify.fusion import bound_composition
from spvt_rl.verify.split import (
    DEFAULT_MAX_PIECES,
    all_pieces_safe,
    check_split,
    merge_pieces,
    regrid,
    split_boxes,
)

METHODS = ("ibp", "crown", "crown-ibp", "alpha-crown")


#: tolerance below which an action box counts as the whole output range
SATURATION_TOL = 1e-6


@dataclass
class ReachResult:
    """Per-step state boxes [K+1, B, state_dim], action boxes [K, B, action_dim], the mask of
    computed boxes [K+1, B] and the verified-step count per sample [B] (long)."""

    lower: Tensor
    upper: Tensor
    action_lower: Tensor
    action_upper: Tensor
    propagated: Tensor
    verified_steps: Tensor
    #: with splitting, per step t = 0..K the pieces (lo [P, n], hi [P, n], sample index [P])
    #: whose union holds the reachable set (the boxes above are their hulls); None otherwise
    pieces: list[tuple[Tensor, Tensor, Tensor]] | None = None
    #: [K] long: the boxes (with splitting, the pieces) that a bound pass bounded at each
    #: step: a count of the reach's work that does not depend on the machine or its load
    #: (each box's cost still grows with its width: wider boxes leave more neurons unstable)
    boxes_bounded: Tensor | None = None

    @property
    def horizon(self) -> int:
        return self.lower.shape[0] - 1

    def verified(self, k: int) -> Tensor:
        """Bool [B]: verified safe for horizon k."""
        return self.verified_steps >= k


def normalise_method(method: str) -> str:
    """Accept config spellings (crown_ibp, alpha_crown) for the engine's method names."""
    name = str(method).lower().replace("_", "-")
    if name not in METHODS:
        raise ValueError(f"unknown bound method {method!r}; choose one of {', '.join(METHODS)}")
    return name


def _check_eval_mode(*modules: nn.Module) -> None:
    for module in modules:
        for sub in module.modules():
            if isinstance(sub, nn.modules.batchnorm._BatchNorm) and sub.training:
                raise ValueError(
                    "reach needs BatchNorm in eval mode (running statistics) for sound, "
                    "batch-independent bounds; call .eval() on the generator and controller"
                )


# ops that only move values around: the output range is that of their input
_SHAPE_MODULES = (nn.Flatten, nn.Unflatten, nn.Identity)
_SHAPE_FUNCTIONS = (torch.flatten, torch.reshape, torch.squeeze, torch.unsqueeze)
_SHAPE_METHODS = ("view", "reshape", "flatten", "squeeze", "unsqueeze", "contiguous")
_SQUASH_MODULES: dict[type[nn.Module], tuple[float, float]] = {
    nn.Tanh: (-1.0, 1.0),
    nn.Sigmoid: (0.0, 1.0),
}
_SQUASH_FUNCTIONS: dict[Any, tuple[float, float]] = {
    torch.tanh: (-1.0, 1.0),
    F.tanh: (-1.0, 1.0),
    torch.sigmoid: (0.0, 1.0),
    F.sigmoid: (0.0, 1.0),
}
_SQUASH_METHODS = {"tanh": (-1.0, 1.0), "sigmoid": (0.0, 1.0)}
_CLAMP_FUNCTIONS = (torch.clamp, torch.clip, F.hardtanh)
_CLAMP_METHODS = ("clamp", "clip")
#: per fx node kind: (squashing targets -> output range, clamp targets, shape-only targets)
_TARGET_TABLES = {
    "call_function": (_SQUASH_FUNCTIONS, _CLAMP_FUNCTIONS, _SHAPE_FUNCTIONS),
    "call_method": (_SQUASH_METHODS, _CLAMP_METHODS, _SHAPE_METHODS),
}


def _clamp_range(node: fx.Node) -> tuple[float, float] | None:
    """(min, max) of a clamp/clip/hardtanh node with two constant limits, else None."""
    args, kwargs = list(node.args[1:]), dict(node.kwargs)
    is_hardtanh = node.target is F.hardtanh
    names = ("min_val", "max_val") if is_hardtanh else ("min", "max")
    limits = [kwargs.get(n, args[i] if i < len(args) else None) for i, n in enumerate(names)]
    if is_hardtanh:  # F.hardtanh's defaults are -1 and 1
        limits = [-1.0 if limits[0] is None else limits[0], 1.0 if limits[1] is None else limits[1]]
    if not all(isinstance(v, (int, float)) for v in limits):
        return None
    return float(limits[0]), float(limits[1])


def controller_output_range(controller: nn.Module) -> tuple[tuple[float, float] | None, str]:
    """The range the controller's output lies in by construction, and what decided it.

    Read off the traced graph: the last operation before the output (shape ops skipped) must be
    a squashing one, tanh [-1, 1], sigmoid [0, 1] or a clamp/hardtanh with constant limits.
    (None, reason) when it is anything else (e.g. a final Linear: unbounded)."""
    try:
        graph = fx.symbolic_trace(controller).graph
    except Exception as err:  # fx raises many types; say what failed
        return None, f"torch.fx could not trace it ({type(err).__name__}: {err})"
    out = next(n for n in graph.nodes if n.op == "output")
    node = out.args[0]
    while isinstance(node, fx.Node):
        where = f"{node.op} {node.target}"
        if node.op == "call_module":
            sub = controller.get_submodule(str(node.target))
            where = f"{type(sub).__name__} ({node.target})"
            if isinstance(sub, _SHAPE_MODULES):
                node = node.args[0]
                continue
            if isinstance(sub, nn.Hardtanh):
                return (float(sub.min_val), float(sub.max_val)), f"final {where}"
            for kind, bounds in _SQUASH_MODULES.items():
                if isinstance(sub, kind):
                    return bounds, f"final {where}"
        elif node.op in _TARGET_TABLES:
            squash, clamps, shapes = _TARGET_TABLES[node.op]
            if node.op == "call_method":
                where = f".{node.target}()"
            else:
                where = getattr(node.target, "__name__", str(node.target))
            if node.target in squash:
                return squash[node.target], f"final {where}"
            if node.target in clamps:
                limits = _clamp_range(node)
                if limits is not None:
                    return limits, f"final {where}"
            if node.target in shapes:
                node = node.args[0]
                continue
        elif node.op == "placeholder":
            where = "its input (no layer at all)"
        return None, f"its last operation is {where}, which does not bound its output"
    return None, "it does not return a single tensor"


def check_controller_output(controller: nn.Module, task: Task, name: str | None = None) -> None:
    """Refuse a controller whose output is not bounded to the task's controller-output range.

    The task's dynamics take outputs in `task.output_range` ([-1, 1]) and the deployed loop
    clips to it (the env); bounds on an unbounded output would certify another system (and
    the coupled step's monotonicity argument would not hold)."""
    low, high = task.output_range
    bounds, reason = controller_output_range(controller)
    label = f"controller {name!r}" if name else "the controller"
    label += f" ({type(controller).__name__})"
    if bounds is None:
        raise ValueError(
            f"{label} is not bounded to the action range [{low:g}, {high:g}] of task "
            f"{task.name!r}: {reason}. The task maps outputs in that range to its actions; end "
            "the controller with nn.Tanh() (or a clamp to that range)"
        )
    if bounds[0] < low or bounds[1] > high:
        raise ValueError(
            f"{label} outputs values in [{bounds[0]:g}, {bounds[1]:g}] ({reason}), outside the "
            f"action range [{low:g}, {high:g}] of task {task.name!r}; end it with nn.Tanh()"
        )


def _probe(module: nn.Module, *inputs: Tensor) -> Tensor | str:
    """module(*inputs) without gradients, or the error text when the call fails."""
    try:
        with torch.no_grad():
            out = module(*inputs)
    except Exception as err:  # shape errors come as RuntimeError, ValueError, ...
        return f"{type(err).__name__}: {err}"
    return out if isinstance(out, Tensor) else f"it returned {type(out).__name__}, not a tensor"


def check_model_shapes(
    task: Task,
    generator: nn.Module | None = None,
    controller: nn.Module | None = None,
    *,
    generator_name: str | None = None,
    controller_name: str | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> None:
    """One probe call each: the generator must map (z, condition) to images
    [B, *task.image_shape] and the controller such images to outputs [B, action_dim]; a
    mismatch (e.g. a controller trained on other images) raises a ValueError naming the
    module and both shapes before any bound pass."""
    ref = next((t for m in (generator, controller) if m is not None for t in m.parameters()), None)
    dtype = dtype or (ref.dtype if ref is not None else torch.float32)
    device = device or (ref.device if ref is not None else "cpu")
    image = (2, *task.image_shape)
    if generator is not None:
        label = f"generator {generator_name!r}" if generator_name else "the generator"
        z = torch.zeros(2, task.latent_dim, dtype=dtype, device=device)
        c = torch.zeros(2, task.condition_dim, dtype=dtype, device=device)
        out = _probe(generator, z, c)
        if isinstance(out, str) or tuple(out.shape) != image:
            got = out if isinstance(out, str) else f"images {list(out.shape)}"
            raise ValueError(
                f"{label} ({type(generator).__name__}) does not fit task {task.name!r}: from "
                f"latents [2, {task.latent_dim}] and conditions [2, {task.condition_dim}] it "
                f"should give images {list(image)}; got {got}"
            )
    if controller is not None:
        label = f"controller {controller_name!r}" if controller_name else "the controller"
        out = _probe(controller, torch.zeros(image, dtype=dtype, device=device))
        want = (2, task.action_dim)
        if isinstance(out, str) or tuple(out.shape) != want:
            got = out if isinstance(out, str) else f"outputs {list(out.shape)}"
            raise ValueError(
                f"{label} ({type(controller).__name__}) does not take the images of task "
                f"{task.name!r}: on images {list(image)} it should give outputs {list(want)}; "
                f"got {got}"
            )


def action_bounds(*args: Any, **bound_options: Any) -> tuple[Tensor, Tensor]:
    """Box on the controller output over z in the latent box and s in [s_lo, s_hi]:
    `step_inputs(generator, controller, task, s_lo, s_hi, method, image_eps, ...)` without
    the coupling rows."""
    a_lo, a_hi, _, _ = step_inputs(*args, coupled=False, **bound_options)
    return a_lo, a_hi


def coupling_rows(task: Task, dtype: torch.dtype, device: torch.device):
    """The task's `InputRows` for the (z, condition) composition, or None."""
    spec = task.step_coupling()
    if spec is None:
        return None
    index, weights = spec
    return InputRows(index.to(device), (None, weights.to(device=device, dtype=dtype)))


def step_inputs(
    generator: nn.Module,
    controller: nn.Module,
    task: Task,
    s_lo: Tensor,
    s_hi: Tensor,
    method: str = "crown",
    image_eps: float = 0.0,
    *,
    coupled: bool = True,
    module: nn.Module | None = None,
    **bound_options: Any,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """Action box (a_lo, a_hi) and, when `coupled` and the task offers them, the bounds of
    its coupling rows (else None, None). One bound pass either way (two with image_eps > 0,
    where the controller no longer sees the state and nothing is coupled). `module`: a
    prebuilt `perception_module(generator, controller, task.latent_bound)` to reuse."""
    method = normalise_method(method)
    c_lo, c_hi = task.condition_bounds(s_lo, s_hi)
    z_lo, z_hi = task.latent_box(s_lo.shape[0], device=s_lo.device, dtype=s_lo.dtype)
    if image_eps == 0:
        if module is None:
            module = perception_module(generator, controller, task.latent_bound)
        rows = coupling_rows(task, s_lo.dtype, s_lo.device) if coupled else None
        return bound_composition(module, (z_lo, c_lo), (z_hi, c_hi), method, rows, **bound_options)
    if image_eps < 0:
        raise ValueError(f"image_eps must be >= 0, got {image_eps}")
    img_lo, img_hi = compute_bounds(
        generator, (z_lo, c_lo), (z_hi, c_hi), method=method, **bound_options
    )
    img_lo = torch.clamp(img_lo - image_eps, min=-1.0)
    img_hi = torch.clamp(img_hi + image_eps, max=1.0)
    a_lo, a_hi = compute_bounds(controller, img_lo, img_hi, method=method, **bound_options)
    return a_lo, a_hi, None, None


def next_box(
    task: Task, lo: Tensor, hi: Tensor, a_lo: Tensor, a_hi: Tensor, y_lo, y_hi
) -> tuple[Tensor, Tensor]:
    """The step's state box: coupled when the coupling rows were bounded."""
    if y_lo is None:
        return task.step_bounds(lo, hi, a_lo, a_hi)
    return task.coupled_step_bounds(lo, hi, a_lo, a_hi, y_lo, y_hi)


def _step(generator, controller, task, lo, hi, method, image_eps, coupled, opts, module):
    """Action box and next state box of one step for each box [B, n];
    `module`: the composition built once per reach (None with image_eps > 0)."""
    a_lo, a_hi, y_lo, y_hi = step_inputs(
        generator, controller, task, lo, hi, method, image_eps, coupled=coupled, module=module,
        **opts,
    )  # fmt: skip
    return a_lo, a_hi, *next_box(task, lo, hi, a_lo, a_hi, y_lo, y_hi)


def _split_step(bound_step: Callable, task: Task, pieces: tuple, n_boxes: int) -> tuple:
    """One step of the pieces (lo, hi, owner) of `n_boxes` samples, each bounded by
    `bound_step(lo, hi)` (`_step`): per sample the hull of the pieces' action boxes and next
    boxes, whether every next piece is safe, and the next pieces (`spvt_rl.verify.split`)."""
    p_lo, p_hi, owner = pieces
    a_lo, a_hi, n_lo, n_hi = bound_step(p_lo, p_hi)
    ok = all_pieces_safe(safe_rows(task, n_lo, n_hi), owner, n_boxes)
    return (
        *merge_pieces(a_lo, a_hi, owner, n_boxes),
        *merge_pieces(n_lo, n_hi, owner, n_boxes),
        ok,
        (n_lo, n_hi, owner),
    )


def _check_inputs(task: Task, s0_lo: Tensor, s0_hi: Tensor, horizon: int) -> None:
    if s0_lo.shape != s0_hi.shape or s0_lo.ndim != 2 or s0_lo.shape[1] != task.state_dim:
        raise ValueError(
            f"initial boxes must both be [B, {task.state_dim}] for task {task.name!r}, got "
            f"{tuple(s0_lo.shape)} and {tuple(s0_hi.shape)}"
        )
    if not (torch.isfinite(s0_lo).all() and torch.isfinite(s0_hi).all()):
        raise ValueError("initial state boxes contain NaN or infinite values")
    if bool((s0_lo > s0_hi).any()):
        raise ValueError("initial state boxes have lower > upper")
    if int(horizon) < 0:
        raise ValueError(f"horizon K must be >= 0, got {horizon}")


def reach(
    generator: nn.Module,
    controller: nn.Module,
    task: Task,
    s0_lo: Tensor,
    s0_hi: Tensor,
    K: int,
    method: str = "crown",
    image_eps: float = 0.0,
    *,
    keep_graph: bool = False,
    coupled: bool = True,
    split_widths: Sequence[float | None] | None = None,
    max_pieces: int = DEFAULT_MAX_PIECES,
    on_step: Callable[[int], None] | None = None,
    stop_when_decided: bool = False,
    stop_when_saturated: bool = False,
    **bound_options: Any,
) -> ReachResult:
    """K steps of sound reachable boxes from [s0_lo, s0_hi] ([B, state_dim]); see the module
    docstring. `coupled=False` steps with the action box alone (the paper's recipe);
    `split_widths` (one entry per state variable, None = never cut it) carries each sample's
    set as a union of pieces, at most `max_pieces` per sample and step
    (`spvt_rl.verify.split`; `ReachResult.pieces` holds them);
    `bound_options` go to `compute_bounds` (e.g. max_batch); `on_step(k)` is called after each
    step (progress bars). `stop_when_decided`: once the dynamics-only reach from a state's box
    (any action, `spvt_rl.verify.dynamics_only`) stays safe up to step K, from the initial box
    or a later one, the state is safe for K steps under every controller: it counts K and is
    bounded no further (sound; its boxes after that step are not computed, `propagated` is
    False there); with `split_widths` the same test runs on each piece: a piece the dynamics
    alone keep safe to step K is stepped from then on by the interval step under any action
    instead of bounded (its sample's action box is then the whole range), so the grid's cells
    go to the pieces that still need the controller. `stop_when_saturated`: once a state's
    action box is the whole output range in every dimension, the controller constrains
    nothing at that step; its remaining steps are counted by the dynamics-only reach from its
    next box, and it is bounded no further.
    Sound, and in exact arithmetic never more steps than the full reach (whose later action
    boxes lie inside the range and whose steps are at least as tight as the interval step), at
    the cost of the rare state whose later bound passes would narrow again; in floating point
    a state on the margin can count a step more or less, as the rounding of its bounds depends
    on the batch it is bounded with; not with `split_widths`."""
    _check_inputs(task, s0_lo, s0_hi, K)
    _check_eval_mode(generator, controller)
    check_controller_output(controller, task)
    check_model_shapes(task, generator, controller, dtype=s0_lo.dtype, device=s0_lo.device)
    method = normalise_method(method)
    split = check_split(split_widths, task.state_dim, max_pieces)
    if stop_when_saturated and split is not None:
        raise ValueError(
            "stop_when_saturated (verify.skip_saturated) does not combine with state splitting "
            "(split_widths): a saturated state's remaining steps come from its box, not its pieces"
        )
    with torch.set_grad_enabled(keep_graph and torch.is_grad_enabled()):
        return _reach(
            generator, controller, task, s0_lo, s0_hi, int(K), method, image_eps,
            on_step, bool(coupled), (split, int(max_pieces)), bound_options,
            (bool(stop_when_decided), bool(stop_when_saturated)),
        )  # fmt: skip


def _stop_decided(task, lo, hi, rows, remaining, split, steps, active, K) -> None:
    """Rows whose boxes the dynamics-only reach keeps safe for the `remaining` steps are safe
    to step K under any controller: count K, stop bounding them (in place)."""
    if rows.numel() == 0:
        return
    rest = dynamics_only_reach(
        task, lo[rows], hi[rows], remaining, split_widths=split[0], max_pieces=split[1]
    )
    decided = rows[rest.verified_steps >= remaining]
    steps[decided] = K
    active[decided] = False


def _decide_pieces(task, pieces, pool, remaining, steps, active, K) -> tuple:
    """With splitting and `stop_when_decided`: move the pieces (lo, hi, owner) whose
    dynamics-only reach stays safe for the `remaining` steps into the `pool` (they need no
    bound pass again); a sample left with no other piece is safe to step K under every
    controller: it counts K and is bounded no further (in place). Returns (pieces, pool)."""
    lo, hi, owner = pieces
    if owner.numel() == 0:
        return pieces, pool
    done = dynamics_only_reach(task, lo, hi, remaining).verified_steps >= remaining
    if not bool(done.any()):
        return pieces, pool
    moved = tuple(t[done] for t in pieces)
    pool = moved if pool is None else tuple(torch.cat([a, b]) for a, b in zip(pool, moved))
    rest = tuple(t[~done] for t in pieces)
    left = torch.zeros_like(active)
    left[rest[2]] = True
    gone = torch.unique(owner[done])
    gone = gone[~left[gone]]
    steps[gone] = K
    active[gone] = False
    return rest, pool


def _step_pool(task, pool, active, step: tuple) -> tuple:
    """One step of the pooled pieces of the active samples by the interval step under any
    action (`dynamics_only_step`, the step their decision used, so they stay safe), folded
    into the step's per-sample results `step` = (a_lo, a_hi, n_lo, n_hi, ok) ([B, ...]): next
    boxes take the pooled pieces' hull too, and a sample with pooled pieces gets the whole
    action range as its action box (its pooled states may take any action). Returns the
    stepped pool and the folded results."""
    live = active[pool[2]]
    p_lo, p_hi, owner = (t[live] for t in pool)
    if owner.numel() == 0:
        return (p_lo, p_hi, owner), step
    a_lo, a_hi, n_lo, n_hi, ok = step
    batch = a_lo.shape[0]
    q_lo, q_hi = dynamics_only_step(task, p_lo, p_hi)
    h_lo, h_hi = merge_pieces(q_lo, q_hi, owner, batch)
    has = torch.zeros(batch, dtype=torch.bool, device=owner.device)
    has[owner] = True
    f_lo, f_hi = full_action_box(task, batch, a_lo)
    a_lo = torch.where(has[:, None], torch.minimum(a_lo, f_lo), a_lo)
    a_hi = torch.where(has[:, None], torch.maximum(a_hi, f_hi), a_hi)
    ok = ok & all_pieces_safe(safe_rows(task, q_lo, q_hi), owner, batch)
    folded = (a_lo, a_hi, torch.minimum(n_lo, h_lo), torch.maximum(n_hi, h_hi), ok)
    return (q_lo, q_hi, owner), folded


def saturated_rows(task: Task, a_lo: Tensor, a_hi: Tensor) -> Tensor:
    """Bool [B]: action boxes that cover the whole output range (`task.output_range`, up to
    `SATURATION_TOL`) in every dimension: the controller constrains nothing there."""
    low, high = task.output_range
    tol = SATURATION_TOL * max(1.0, abs(float(low)), abs(float(high)))
    return ((a_lo <= float(low) + tol) & (a_hi >= float(high) - tol)).all(dim=1)


def _stop_saturated(task, rows, a_lo, a_hi, n_lo, n_hi, k, K, steps, active) -> None:
    """Rows (safe after step k + 1, action boxes [R, a], next boxes [R, n]) whose action box
    is the whole output range: count k + 1 plus the dynamics-only steps from the next box,
    stop bounding them (in place)."""
    full = saturated_rows(task, a_lo, a_hi)
    if not bool(full.any()):
        return
    sel = full.nonzero(as_tuple=True)[0]
    if k + 1 < K:
        rest = dynamics_only_reach(task, n_lo[sel], n_hi[sel], K - k - 1).verified_steps
        steps[rows[sel]] = k + 1 + rest.clamp(min=0)
    active[rows[sel]] = False


def _reach(
    generator, controller, task, s0_lo, s0_hi, K, method, image_eps, on_step, coupled, split,
    opts, stops,
):  # fmt: skip
    stop_when_decided, stop_when_saturated = stops
    batch, device = s0_lo.shape[0], s0_lo.device
    lo, hi = s0_lo, s0_hi
    active = safe_rows(task, lo, hi)
    steps = torch.where(active, 0, -1).to(torch.long)
    los, his, masks = [lo], [hi], [torch.ones(batch, dtype=torch.bool, device=device)]
    a_dim = task.action_dim
    a_nan = torch.full((batch, a_dim), float("nan"), dtype=lo.dtype, device=device)
    a_los, a_his = [], []
    piece_log: list[tuple[Tensor, Tensor, Tensor]] = []
    bounded = torch.zeros(K, dtype=torch.long)
    # one composition for all steps: its bound graph is traced once (a fused module fits its
    # pixel offsets to each step's boxes in place)
    module = perception_module(generator, controller, task.latent_bound) if image_eps == 0 else None

    def bound_step(b_lo: Tensor, b_hi: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return _step(
            generator, controller, task, b_lo, b_hi, method, image_eps, coupled, opts, module
        )

    if stop_when_decided and K > 0:  # states the dynamics decide before any bound pass
        _stop_decided(task, lo, hi, active.nonzero(as_tuple=True)[0], K, split, steps, active, K)
    widths, max_pieces = split
    pieces = None  # with splitting: the active samples' pieces (lo, hi, owner = sample index)
    pool = None  # ... and with stop_when_decided those the dynamics alone keep safe to step K
    if widths is not None:
        rows = active.nonzero(as_tuple=True)[0]
        p_lo, p_hi, local = split_boxes(lo[rows], hi[rows], widths, max_pieces)
        pieces = (p_lo, p_hi, rows[local])
        piece_log.append(pieces)
    for k in range(K):
        idx = active.nonzero(as_tuple=True)[0]
        if idx.numel() == 0:
            los.append(lo)
            his.append(hi)
            masks.append(torch.zeros_like(masks[0]))
            a_los.append(a_nan)
            a_his.append(a_nan)
            if on_step is not None:
                on_step(k)
            continue
        if pieces is None:
            sub_lo, sub_hi = lo.index_select(0, idx), hi.index_select(0, idx)
            a_lo, a_hi, n_lo, n_hi = bound_step(sub_lo, sub_hi)
            ok = safe_rows(task, n_lo, n_hi)
            bounded[k] = idx.numel()
        else:
            live = active[pieces[2]]
            pieces = tuple(t[live] for t in pieces)
            bounded[k] = pieces[2].numel()
            a_lo, a_hi, n_lo, n_hi, ok, stepped = _split_step(bound_step, task, pieces, batch)
            union = stepped
            if pool is not None:
                pool, (a_lo, a_hi, n_lo, n_hi, ok) = _step_pool(
                    task, pool, active, (a_lo, a_hi, n_lo, n_hi, ok)
                )
                union = tuple(torch.cat([a, b]) for a, b in zip(stepped, pool))
            a_lo, a_hi, n_lo, n_hi, ok = (
                t.index_select(0, idx) for t in (a_lo, a_hi, n_lo, n_hi, ok)
            )
            piece_log.append(union)
        lo, hi = lo.index_copy(0, idx, n_lo), hi.index_copy(0, idx, n_hi)
        a_los.append(a_nan.index_copy(0, idx, a_lo))
        a_his.append(a_nan.index_copy(0, idx, a_hi))
        mask = torch.zeros_like(masks[0])
        mask[idx] = True
        los.append(lo)
        his.append(hi)
        masks.append(mask)
        steps[idx[ok]] = k + 1
        active[idx[~ok]] = False
        if stop_when_saturated:
            safe = ok.nonzero(as_tuple=True)[0]
            _stop_saturated(
                task, idx[safe], a_lo[safe], a_hi[safe], n_lo[safe], n_hi[safe], k, K, steps,
                active,
            )  # fmt: skip
        if stop_when_decided and k + 1 < K:
            _stop_decided(task, lo, hi, idx[ok], K - k - 1, split, steps, active, K)
        if pieces is not None and k + 1 < K:
            keep = active[stepped[2]]
            pieces = tuple(t[keep] for t in stepped)
            if stop_when_decided:
                pieces, pool = _decide_pieces(task, pieces, pool, K - k - 1, steps, active, K)
            pieces = regrid(*pieces, widths, max_pieces)
        if on_step is not None:
            on_step(k)
    empty = lo.new_empty(0, batch, a_dim)
    return ReachResult(
        lower=torch.stack(los),
        upper=torch.stack(his),
        action_lower=torch.stack(a_los) if a_los else empty,
        action_upper=torch.stack(a_his) if a_his else empty,
        propagated=torch.stack(masks),
        verified_steps=steps,
        pieces=piece_log or None,
        boxes_bounded=bounded,
    )
