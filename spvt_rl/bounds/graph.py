"""Trace an `nn.Module` with torch.fx into a small graph of bound ops.

The module is traced once (cached per module object); every call then rebuilds the op list from
the module's *current* parameters, so gradients reach them and training updates are seen.
One concrete forward pass on three copies of the box centre gives each node's shape and the
values of input-independent nodes (constants such as registered buffers).
"""

from __future__ import annotations

import operator
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.fx as fx
import torch.nn.functional as F
from torch import Tensor, nn

from spvt_rl.bounds.errors import UnsupportedOperationError
from spvt_rl.bounds.ops.activation import ActivationOp, ReLUOp, SShapedOp, sigmoid_op, tanh_op
from spvt_rl.bounds.ops.base import AffineOp, ConstantOp, InputOp, Op
from spvt_rl.bounds.ops.linear import (
    Conv2dOp,
    ConvTranspose2dOp,
    DenseOp,
    ScaleOp,
    fold_scale_into,
)
from spvt_rl.bounds.ops.structure import ConcatOp, ReshapeOp, SumOp
from spvt_rl.bounds.rounding import TRANSCENDENTAL_ULPS, unit

_PROBE_BATCH = 3  # odd on purpose: a reshape that mixes samples cannot keep it as dim 0


@dataclass
class BoundGraph:
    """Ops in topological order; `output` is the index of the returned node."""

    ops: list[Op]
    output: int
    num_inputs: int
    consumers: list[list[int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.consumers = [[] for _ in self.ops]
        for i, op in enumerate(self.ops):
            for j in op.inputs:
                self.consumers[j].append(i)

    def ancestors(self, node: int) -> list[int]:
        """Indices of `node` and everything it depends on, in topological order."""
        seen = {node}
        stack = [node]
        while stack:
            for j in self.ops[stack.pop()].inputs:
                if j not in seen:
                    seen.add(j)
                    stack.append(j)
        return sorted(seen)


_TRACE_CACHE: weakref.WeakKeyDictionary[nn.Module, fx.Graph] = weakref.WeakKeyDictionary()


def _trace(module: nn.Module) -> fx.Graph:
    graph = _TRACE_CACHE.get(module)
    if graph is None:
        try:
            graph = fx.symbolic_trace(module).graph
        except Exception as err:  # fx raises many types; say what failed and why
            raise UnsupportedOperationError(
                f"torch.fx could not trace {type(module).__name__}.forward: {err}"
            ) from err
        _TRACE_CACHE[module] = graph
    return graph


def _node_where(node: fx.Node) -> str:
    stack = node.meta.get("nn_module_stack")
    if stack:
        path = list(stack.keys())[-1] if isinstance(stack, dict) else str(stack)
        return f"{node.name} (in module '{path}')"
    return node.name


def _fetch_attr(module: nn.Module, target: str) -> Any:
    obj: Any = module
    for part in target.split("."):
        obj = getattr(obj, part)
    return obj


_RELU_FUNCS = {F.relu, torch.relu}
_TANH_FUNCS = {torch.tanh, F.tanh}
_SIGMOID_FUNCS = {torch.sigmoid, F.sigmoid}
_ADD = {operator.add, torch.add}
_SUB = {operator.sub, torch.sub}
_MUL = {operator.mul, torch.mul}
_DIV = {operator.truediv, torch.div}
_NEG = {operator.neg, torch.neg}
_CAT = {torch.cat, torch.concat, torch.concatenate}
_RESHAPE_FUNCS = {torch.flatten, torch.reshape, torch.unsqueeze, torch.squeeze}
_RESHAPE_METHODS = {"view", "reshape", "flatten", "unsqueeze", "squeeze"}
_IDENTITY_METHODS = {"contiguous", "clone"}
_META_METHODS = {"size", "dim"}
_BATCHNORM = (nn.BatchNorm1d, nn.BatchNorm2d)


class _Builder:
    """Walks the fx graph once, producing ops; knows concrete values from the probe run."""

    def __init__(
        self, module: nn.Module, dtype: torch.dtype, smooth_s_shaped: bool, device: torch.device
    ) -> None:
        self.module = module
        self.dtype = dtype
        self.device = device
        self.smooth = smooth_s_shaped
        self.ops: list[Op] = []
        self.index: dict[fx.Node, int] = {}  # fx node -> op index (variables and used constants)
        self.value: dict[fx.Node, Any] = {}  # concrete values from the probe run
        self.variable: set[fx.Node] = set()  # nodes that depend on an input
        self.n_placeholders = 0

    # --- helpers --------------------------------------------------------------------------
    def cast(self, t: Tensor | None) -> Tensor | None:
        if t is None:
            return None
        return t.to(self.dtype) if t.is_floating_point() and t.dtype != self.dtype else t

    def shape(self, node: fx.Node) -> tuple[int, ...]:
        return tuple(self.value[node].shape[1:])

    def add(self, op: Op, node: fx.Node) -> int:
        self.ops.append(op)
        self.index[node] = len(self.ops) - 1
        return self.index[node]

    def constant_per_sample(self, value: Any, shape: tuple[int, ...], where: str) -> Tensor:
        """A constant operand as a tensor broadcastable to the per-sample shape."""
        if isinstance(value, (bool, int, float)):
            # A Python number is a real constant: make it in the bound dtype directly (going
            # through torch's default float32 would bound a slightly different network).
            t = torch.tensor(float(value), dtype=self.dtype, device=self.device)
        else:
            t = torch.as_tensor(value, device=self.device)
        if not t.is_floating_point():
            t = t.to(self.dtype)
        t = self.cast(t).to(self.device)
        if t.dim() > len(shape):
            lead = t.shape[: t.dim() - len(shape)]
            if any(d != 1 for d in lead):
                raise UnsupportedOperationError(
                    f"{where}: a constant of shape {tuple(t.shape)} would vary over the batch"
                )
            t = t.reshape(t.shape[t.dim() - len(shape) :])
        try:
            torch.broadcast_shapes(t.shape, shape)
        except RuntimeError as err:
            raise UnsupportedOperationError(
                f"{where}: constant of shape {tuple(t.shape)} does not broadcast to {shape}"
            ) from err
        if torch.broadcast_shapes(t.shape, shape) != torch.Size(shape):
            raise UnsupportedOperationError(
                f"{where}: a constant of shape {tuple(t.shape)} would change the shape {shape}"
            )
        return t

    def constant_op(self, node: fx.Node) -> int:
        """An op for an input-independent tensor used directly (e.g. concatenated)."""
        if node not in self.index:
            value = self.cast(self.value[node])
            if not isinstance(value, Tensor) or value.dim() == 0:
                raise UnsupportedOperationError(f"{_node_where(node)}: unsupported constant")
            if value.shape[0] != 1:
                raise UnsupportedOperationError(
                    f"{_node_where(node)}: constant tensor of shape {tuple(value.shape)} used "
                    "as a batched operand; give it a leading dimension of 1"
                )
            self.add(ConstantOp((), tuple(value.shape[1:]), node.name, value=value[0]), node)
        return self.index[node]

    # --- main -----------------------------------------------------------------------------
    def build(self, graph: fx.Graph, probes: Sequence[Tensor]) -> BoundGraph:
        placeholders = [n for n in graph.nodes if n.op == "placeholder"]
        if len(placeholders) != len(probes):
            raise UnsupportedOperationError(
                f"{type(self.module).__name__}.forward takes {len(placeholders)} inputs but "
                f"{len(probes)} boxes were given"
            )
        output = None
        for node in graph.nodes:
            if node.op == "output":
                output = node.args[0]
                break
            self.value[node] = self.run(node, probes)
            if node.op == "placeholder":
                self.variable.add(node)
                k = placeholders.index(node)
                self.add(InputOp((), self.shape(node), node.name, index=k), node)
                continue
            deps = [a for a in node.all_input_nodes if a in self.variable]
            if not deps:
                continue  # an input-independent value; folded into the ops that use it
            self.variable.add(node)
            value = self.value[node]
            if not isinstance(value, Tensor):
                if node.op == "call_method" and node.target in _META_METHODS:
                    self.variable.discard(node)  # shapes are fine: they are not bounded
                    continue
                if node.op == "call_function" and node.target is getattr:
                    self.variable.discard(node)
                    continue
                raise UnsupportedOperationError(
                    f"{_node_where(node)}: produces a non-tensor value from the inputs"
                )
            if value.dim() == 0 or value.shape[0] != _PROBE_BATCH:
                raise UnsupportedOperationError(
                    f"{_node_where(node)}: operation '{node.target}' does not keep the batch "
                    "as the first dimension"
                )
            self.convert(node)
        if not isinstance(output, fx.Node) or output not in self.variable:
            raise UnsupportedOperationError(
                f"{type(self.module).__name__}.forward must return one tensor that depends on "
                "its inputs"
            )
        return _simplify(BoundGraph(self.ops, self.index[output], len(placeholders)))

    def run(self, node: fx.Node, probes: Sequence[Tensor]) -> Any:
        def load(a: Any) -> Any:
            return fx.node.map_arg(a, lambda n: self.value[n])

        args, kwargs = load(node.args), load(node.kwargs)
        if node.op == "placeholder":
            self.n_placeholders += 1
            return probes[self.n_placeholders - 1]
        if node.op == "get_attr":
            return _fetch_attr(self.module, node.target)
        if node.op == "call_module":
            return self.module.get_submodule(node.target)(*args, **kwargs)
        if node.op == "call_function":
            return node.target(*args, **kwargs)
        if node.op == "call_method":
            return getattr(args[0], node.target)(*args[1:], **kwargs)
        raise UnsupportedOperationError(f"unsupported fx node kind {node.op!r}")

    def convert(self, node: fx.Node) -> None:
        if node.op == "call_module":
            self.convert_module(node, self.module.get_submodule(node.target))
        elif node.op in ("call_function", "call_method"):
            self.convert_function(node)
        else:
            raise UnsupportedOperationError(f"{_node_where(node)}: unsupported node {node.op}")

    def single_input(self, node: fx.Node, var_args: list[fx.Node], where: str) -> int:
        """The op's tensor operand (its first argument), which must be its only one."""
        if len(var_args) != 1 or node.args[0] is not var_args[0]:
            raise UnsupportedOperationError(f"{where}: expected one input-dependent tensor")
        return self.index[var_args[0]]

    def only_var_arg(self, node: fx.Node, where: str) -> int:
        tensors = [a for a in node.args if isinstance(a, fx.Node) and a in self.variable]
        extra = [a for a in node.args[1:] if isinstance(a, fx.Node)] + list(node.kwargs)
        if len(tensors) != 1 or node.args[0] is not tensors[0] or extra:
            raise UnsupportedOperationError(
                f"{where}: expected a single tensor input and no extra arguments"
            )
        return self.index[tensors[0]]

    def convert_module(self, node: fx.Node, m: nn.Module) -> None:
        where = f"{type(m).__name__} at '{node.target}'"
        shape = self.shape(node)
        x = self.only_var_arg(node, where)
        in_shape = self.ops[x].shape
        if isinstance(m, nn.Linear):
            self.add(
                DenseOp((x,), shape, node.target, self.cast(m.weight), self.cast(m.bias)), node
            )
        elif isinstance(m, nn.Conv2d):
            if m.padding_mode != "zeros":
                raise UnsupportedOperationError(f"{where}: padding_mode {m.padding_mode!r}")
            padding = _conv_padding(m, where)
            op = Conv2dOp(
                (x,), shape, node.target, weight=self.cast(m.weight), bias=self.cast(m.bias),
                stride=tuple(m.stride), padding=padding, dilation=tuple(m.dilation),
                groups=m.groups, in_shape=in_shape,
            )  # fmt: skip
            self.add(op, node)
        elif isinstance(m, nn.ConvTranspose2d):
            if m.padding_mode != "zeros":
                raise UnsupportedOperationError(f"{where}: padding_mode {m.padding_mode!r}")
            op = ConvTranspose2dOp(
                (x,), shape, node.target, weight=self.cast(m.weight), bias=self.cast(m.bias),
                stride=tuple(m.stride), padding=tuple(m.padding), dilation=tuple(m.dilation),
                groups=m.groups, in_shape=in_shape, output_padding=tuple(m.output_padding),
            )  # fmt: skip
            self.add(op, node)
        elif isinstance(m, _BATCHNORM):
            self.add(self.batchnorm(m, where, (x,), shape, node.target), node)
        elif isinstance(m, nn.ReLU):
            self.add(ReLUOp((x,), shape, node.target, natural_range=(0.0, None)), node)
        elif isinstance(m, nn.LeakyReLU):
            self.add(self.leaky((x,), shape, node.target, m.negative_slope, where), node)
        elif isinstance(m, nn.Tanh):
            self.add(self.s_shaped(tanh_op((x,), shape, node.target)), node)
        elif isinstance(m, nn.Sigmoid):
            self.add(self.s_shaped(sigmoid_op((x,), shape, node.target)), node)
        elif isinstance(m, (nn.Identity, nn.Dropout)):
            if isinstance(m, nn.Dropout) and m.training and m.p > 0:
                raise UnsupportedOperationError(
                    f"{where} is in training mode (random); call module.eval() first"
                )
            self.index[node] = x
        elif isinstance(m, (nn.Flatten, nn.Unflatten)):
            self.add(ReshapeOp((x,), shape, node.target, in_shape=in_shape), node)
        else:
            raise UnsupportedOperationError(f"unsupported module {where}")

    def s_shaped(self, op: SShapedOp) -> SShapedOp:
        op.smooth = self.smooth
        return op

    def leaky(self, inputs, shape, path, slope, where) -> ReLUOp:
        if not 0.0 <= slope <= 1.0:
            raise UnsupportedOperationError(f"{where}: negative_slope {slope} outside [0, 1]")
        rng = (0.0, None) if slope == 0 else (None, None)
        return ReLUOp(inputs, shape, path, natural_range=rng, negative_slope=float(slope))

    def batchnorm(self, m: nn.Module, where: str, inputs, shape, path) -> ScaleOp:
        if m.training:
            raise UnsupportedOperationError(
                f"{where} is in training mode: its output depends on the batch, so bounds "
                "would not be sound; call module.eval() first"
            )
        if m.running_mean is None or m.running_var is None:
            raise UnsupportedOperationError(f"{where} has no running statistics")
        channels = m.num_features
        if len(shape) == 0 or shape[0] != channels:
            raise UnsupportedOperationError(f"{where}: input shape {shape} has no channel dim")
        inv = torch.rsqrt(self.cast(m.running_var) + m.eps)
        scale = inv if m.weight is None else self.cast(m.weight) * inv
        mean = self.cast(m.running_mean)
        shift = -mean * scale
        # rounding of the folded constants against the real BatchNorm: the sum and rsqrt
        # (a few ulps) and the products; then the shift's product and sum
        u = unit(self.dtype)
        scale_err = (2 * TRANSCENDENTAL_ULPS + 8) * u * scale.abs()
        shift_err = mean.abs() * (scale_err + 2 * u * scale.abs())
        if m.bias is not None:
            shift = shift + self.cast(m.bias)
            shift_err = shift_err + 2 * u * self.cast(m.bias).abs()
        view = (channels,) + (1,) * (len(shape) - 1)
        return ScaleOp(
            inputs, shape, path, scale=scale.reshape(view), shift=shift.reshape(view),
            scale_err=scale_err.reshape(view), shift_err=1.01 * shift_err.reshape(view),
        )  # fmt: skip

    def convert_function(self, node: fx.Node) -> None:
        t = node.target
        where = _node_where(node)
        shape = self.shape(node)
        is_fn = node.op == "call_function"
        var_args = [a for a in node.all_input_nodes if a in self.variable]

        def name_is(methods: set[str], funcs: set[Callable]) -> bool:
            return (not is_fn and t in methods) or (is_fn and t in funcs)

        if name_is({"relu", "relu_"}, _RELU_FUNCS):
            x = self.single_input(node, var_args, where)
            self.add(ReLUOp((x,), shape, where, natural_range=(0.0, None)), node)
        elif is_fn and t is F.leaky_relu:
            slope = node.args[1] if len(node.args) > 1 else node.kwargs.get("negative_slope", 0.01)
            x = self.single_input(node, var_args, where)
            self.add(self.leaky((x,), shape, where, slope, where), node)
        elif name_is({"tanh"}, _TANH_FUNCS):
            x = self.single_input(node, var_args, where)
            self.add(self.s_shaped(tanh_op((x,), shape, where)), node)
        elif name_is({"sigmoid"}, _SIGMOID_FUNCS):
            x = self.single_input(node, var_args, where)
            self.add(self.s_shaped(sigmoid_op((x,), shape, where)), node)
        elif is_fn and t is F.linear:
            x, w = node.args[0], node.args[1]
            b = node.args[2] if len(node.args) > 2 else node.kwargs.get("bias")
            if len(var_args) != 1 or x not in self.variable:
                raise UnsupportedOperationError(f"{where}: F.linear with input-dependent weights")
            weight = self.cast(self.value[w])
            bias = self.cast(self.value[b]) if isinstance(b, fx.Node) else None
            self.add(DenseOp((self.index[x],), shape, where, weight, bias), node)
        elif is_fn and t is F.dropout:
            training = node.args[2] if len(node.args) > 2 else node.kwargs.get("training", True)
            if training:
                raise UnsupportedOperationError(f"{where}: F.dropout with training=True")
            self.index[node] = self.single_input(node, var_args, where)
        elif name_is(_IDENTITY_METHODS, set()):
            self.index[node] = self.single_input(node, var_args, where)
        elif name_is(_RESHAPE_METHODS, _RESHAPE_FUNCS):
            x = self.single_input(node, var_args, where)
            in_shape = self.ops[x].shape
            self.add(ReshapeOp((x,), shape, where, in_shape=in_shape), node)
        elif name_is({"add", "sub"}, _ADD | _SUB):
            sign = -1.0 if (t in _SUB or t == "sub") else 1.0
            if node.kwargs.get("alpha", 1) != 1:
                raise UnsupportedOperationError(f"{where}: add/sub with alpha != 1")
            self.add_or_sub(node, sign, shape, where)
        elif name_is({"mul", "div"}, _MUL | _DIV):
            self.mul_or_div(node, t in _DIV or t == "div", shape, where)
        elif name_is({"neg"}, _NEG):
            x = self.single_input(node, var_args, where)
            minus = torch.tensor(-1.0, dtype=self.dtype, device=self.device)
            self.add(ScaleOp((x,), shape, where, scale=minus), node)
        elif is_fn and t in _CAT:
            self.concat(node, shape, where)
        else:
            name = getattr(t, "__name__", str(t))
            raise UnsupportedOperationError(f"unsupported operation '{name}' at {where}")

    def add_or_sub(self, node: fx.Node, sign: float, shape, where: str) -> None:
        a, b = node.args[0], node.args[1]
        a_var = isinstance(a, fx.Node) and a in self.variable
        b_var = isinstance(b, fx.Node) and b in self.variable
        if a_var and b_var:
            ia, ib = self.index[a], self.index[b]
            if self.ops[ia].shape != shape or self.ops[ib].shape != shape:
                raise UnsupportedOperationError(f"{where}: add/sub of differently shaped tensors")
            self.add(SumOp((ia, ib), shape, where, signs=(1.0, sign)), node)
            return
        var, const = (a, b) if a_var else (b, a)
        value = self.value[const] if isinstance(const, fx.Node) else const
        if self.ops[self.index[var]].shape != shape:
            raise UnsupportedOperationError(f"{where}: adding a constant changes the shape")
        c = self.constant_per_sample(value, shape, where)
        if a_var:  # x + c or x - c
            op = ScaleOp((self.index[var],), shape, where, shift=c * sign)
        else:  # c + x or c - x
            scale = None if sign == 1 else torch.tensor(-1.0, dtype=self.dtype, device=self.device)
            op = ScaleOp((self.index[var],), shape, where, scale=scale, shift=c)
        self.add(op, node)

    def mul_or_div(self, node: fx.Node, divide: bool, shape, where: str) -> None:
        a, b = node.args[0], node.args[1]
        a_var = isinstance(a, fx.Node) and a in self.variable
        b_var = isinstance(b, fx.Node) and b in self.variable
        if a_var and b_var:
            raise UnsupportedOperationError(
                f"{where}: product of two input-dependent tensors (only constants are supported)"
            )
        if divide and not a_var:
            raise UnsupportedOperationError(f"{where}: division by an input-dependent tensor")
        if node.kwargs.get("rounding_mode") is not None:
            raise UnsupportedOperationError(f"{where}: division with rounding")
        var, const = (a, b) if a_var else (b, a)
        if self.ops[self.index[var]].shape != shape:
            raise UnsupportedOperationError(f"{where}: multiplying by a constant changes the shape")
        value = self.value[const] if isinstance(const, fx.Node) else const
        c = self.constant_per_sample(value, shape, where)
        err = None
        if divide:  # the reciprocal rounds: its error bound travels with it
            c = 1.0 / c
            err = 1.01 * unit(self.dtype) * c.abs()
        self.add(ScaleOp((self.index[var],), shape, where, scale=c, scale_err=err), node)

    def concat(self, node: fx.Node, shape, where: str) -> None:
        tensors = node.args[0]
        dim = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim", 0)
        full_ndim = len(shape) + 1
        dim = dim + full_ndim if dim < 0 else dim
        if dim == 0:
            raise UnsupportedOperationError(f"{where}: concatenation along the batch dimension")
        inputs, sizes = [], []
        for arg in tensors:
            if not isinstance(arg, fx.Node):
                raise UnsupportedOperationError(f"{where}: cat of a non-tensor")
            idx = self.index[arg] if arg in self.variable else self.constant_op(arg)
            inputs.append(idx)
            sizes.append(self.ops[idx].shape[dim - 1])
        self.add(ConcatOp(tuple(inputs), shape, where, dim=dim - 1, sizes=tuple(sizes)), node)


def _conv_padding(m: nn.Conv2d, where: str) -> tuple[int, int]:
    if isinstance(m.padding, str):
        if m.padding == "valid":
            return (0, 0)
        pads = []
        for k, d, s in zip(m.kernel_size, m.dilation, m.stride):
            total = d * (k - 1)
            if total % 2 or s != 1:
                raise UnsupportedOperationError(f"{where}: asymmetric 'same' padding")
            pads.append(total // 2)
        return pads[0], pads[1]
    return tuple(m.padding)


def _simplify(graph: BoundGraph) -> BoundGraph:
    """Fold elementwise scale/shift ops (eval BatchNorm, constant factors) into the dense or
    convolution op before them when nothing else reads that op's output; drop unused ops."""
    ops: list[Op | None] = list(graph.ops)
    for i, op in enumerate(ops):
        if not (isinstance(op, ScaleOp) and len(op.inputs) == 1):
            continue
        j = op.inputs[0]
        prev = ops[j]
        if not isinstance(prev, (DenseOp, Conv2dOp, ConvTranspose2dOp)):
            continue
        if len(graph.consumers[j]) != 1 or j == graph.output:
            continue
        fused = fold_scale_into(prev, op)
        if fused is not None:
            fused.path = f"{prev.path} + {op.path}"
            ops[i], ops[j] = fused, None
    kept = [i for i, op in enumerate(ops) if op is not None]
    remap = {old: new for new, old in enumerate(kept)}
    for i in kept:
        ops[i].inputs = tuple(remap[j] for j in ops[i].inputs)
    compact = BoundGraph([ops[i] for i in kept], 0, graph.num_inputs)
    out = remap[graph.output]
    needed = set(BoundGraph(compact.ops, out, graph.num_inputs).ancestors(out))
    needed |= {i for i, op in enumerate(compact.ops) if isinstance(op, InputOp)}
    order = sorted(needed)
    remap = {old: new for new, old in enumerate(order)}
    final = []
    for old in order:
        op = compact.ops[old]
        op.inputs = tuple(remap[j] for j in op.inputs)
        final.append(op)
    return BoundGraph(final, remap[out], graph.num_inputs)


def build_graph(
    module: nn.Module, centres: Sequence[Tensor], dtype: torch.dtype, smooth_s_shaped: bool
) -> BoundGraph:
    """The bound graph of `module` for inputs shaped like `centres` (one sample each)."""
    graph = _trace(module)
    param = next(iter(module.parameters()), None)
    probe_dtype = param.dtype if param is not None and param.is_floating_point() else dtype
    probes = [c[:1].expand(_PROBE_BATCH, *c.shape[1:]).to(probe_dtype) for c in centres]
    _check_modes(module, graph)
    _check_precision(module, dtype)
    return _Builder(module, dtype, smooth_s_shaped, centres[0].device).build(graph, probes)


def _check_precision(module: nn.Module, dtype: torch.dtype) -> None:
    """Refuse parameters more precise than the bound dtype: casting them would round the
    weights, and the bounds would describe another network than the real-number one."""
    eps = torch.finfo(dtype).eps
    for name, t in list(module.named_parameters()) + list(module.named_buffers()):
        if t.is_floating_point() and torch.finfo(t.dtype).eps < eps:
            raise UnsupportedOperationError(
                f"'{name}' is {t.dtype} but the boxes are {dtype}: casting the module would "
                f"round its weights; bound in {t.dtype} (pass {t.dtype} boxes) or convert the "
                "module first"
            )


def _check_modes(module: nn.Module, graph: fx.Graph) -> None:
    """Refuse training-mode BatchNorm before anything runs (a forward would update it)."""
    for node in graph.nodes:
        if node.op == "call_module":
            m = module.get_submodule(node.target)
            if isinstance(m, _BATCHNORM) and m.training:
                raise UnsupportedOperationError(
                    f"{type(m).__name__} at '{node.target}' is in training mode: its output "
                    "depends on the batch, so bounds would not be sound; call module.eval() first"
                )


__all__ = ["ActivationOp", "AffineOp", "BoundGraph", "build_graph"]
