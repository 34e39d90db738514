"""Affine layers: dense, 2-D convolution, transposed convolution, elementwise scale/shift.

IBP uses the centre-radius form (`W c + b`, `|W| r`), which is exact for one affine layer.
The backward rule multiplies the coefficients by the layer's adjoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from spvt_rl.bounds.ops.base import AffineOp, Interval, flat_sum
from spvt_rl.bounds.rounding import gamma, unit


def _centre_radius(bounds: Interval) -> Interval:
    lo, hi = bounds
    return (lo + hi) / 2, (hi - lo) / 2


def _affine_budget(
    Gw: Tensor, bias: Tensor | None, fan: int, n_out: int, err: Tensor | None
) -> Tensor:
    """gamma |W| m for sums of up to `fan` products, gamma |b| for the bias (which a backward
    step sums over all `n_out` outputs), plus the representation error `err` of the op's own
    constants (None: they are the network's exact values)."""
    bud = gamma(fan, Gw.dtype) * Gw
    if bias is not None:
        bud = bud + gamma(n_out + fan, Gw.dtype) * bias
    return bud if err is None else bud + err


@dataclass
class DenseOp(AffineOp):
    """y = x W^T + b over the last dimension (nn.Linear, F.linear)."""

    weight: Tensor | None = None  # [out, in]
    bias: Tensor | None = None  # [out]
    #: bounds on |real - stored| of the weights and bias (None: stored exactly), e.g. after
    #: folding a BatchNorm scale into them
    weight_err: Tensor | None = None
    bias_err: Tensor | None = None

    def forward(self, x: Tensor) -> Tensor:
        return F.linear(x, self.weight, self.bias)

    def ibp(self, bounds: Interval) -> Interval:
        c, r = _centre_radius(bounds)
        c = F.linear(c, self.weight, self.bias)
        r = F.linear(r, self.weight.abs())
        return c - r, c + r

    def backward(self, A: Tensor) -> tuple[list[Tensor | None], Tensor | None]:
        A_in = A.matmul(self.weight)
        bias = None if self.bias is None else flat_sum(A.matmul(self.bias))
        return [A_in], bias

    def budget(self, mags: list[Tensor]) -> Tensor:
        m = mags[0]
        Gw = F.linear(m, self.weight.abs())
        err = None if self.weight_err is None else F.linear(m, self.weight_err)
        if self.bias_err is not None:
            err = self.bias_err.expand_as(Gw) if err is None else err + self.bias_err
        bias = None if self.bias is None else self.bias.abs()
        n_in, n_out = self.weight.shape[1], self.weight.shape[0]
        # IBP sums n_in products per output, a backward step n_out per input
        return _affine_budget(Gw, bias, n_in + n_out, n_out, err)

    def backward_rows(self, idx: Tensor, sign: Tensor) -> tuple[Tensor, Tensor | None]:
        """Rows `sign * e_idx` of the output: gather weight rows instead of a matmul.

        `idx` [B, R] are output neuron indices (1-D outputs only), `sign` [R] is +1 or -1.
        """
        A_in = self.weight[idx] * sign[None, :, None]
        bias = None if self.bias is None else self.bias[idx] * sign[None, :]
        return A_in, bias


@dataclass
class _ConvFields(AffineOp):
    """The fields a convolution and a transposed convolution share."""

    # Conv2d: [out, in/groups, kh, kw]; transposed: [in, out/groups, kh, kw]
    weight: Tensor | None = None
    bias: Tensor | None = None
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)
    dilation: tuple[int, int] = (1, 1)
    groups: int = 1
    in_shape: tuple[int, ...] = ()
    weight_err: Tensor | None = None  # as in DenseOp
    bias_err: Tensor | None = None

    def _correlate(self, x: Tensor, w: Tensor, bias: Tensor | None = None) -> Tensor:
        """`conv2d` of x with weight w and this op's stride, padding, dilation and groups."""
        return F.conv2d(x, w, bias, self.stride, self.padding, self.dilation, self.groups)

    def _transpose(
        self, x: Tensor, w: Tensor, output_padding: tuple[int, int], bias: Tensor | None = None
    ) -> Tensor:
        """`conv_transpose2d` of x with weight w and this op's geometry: a transposed
        convolution's forward pass, and a convolution's backward (its adjoint)."""
        return F.conv_transpose2d(
            x, w, bias, self.stride, self.padding, output_padding, self.groups, self.dilation
        )


@dataclass
class Conv2dOp(_ConvFields):
    """2-D convolution with zero padding."""

    def forward(self, x: Tensor) -> Tensor:
        return self._correlate(x, self.weight, self.bias)

    def ibp(self, bounds: Interval) -> Interval:
        c, r = _centre_radius(bounds)
        c = self.forward(c)
        r = self._apply(r, self.weight.abs())
        return c - r, c + r

    def _output_padding(self) -> tuple[int, int]:
        pads = []
        for i in range(2):
            k = self.weight.shape[2 + i]
            full = (
                (self.shape[1 + i] - 1) * self.stride[i]
                - 2 * self.padding[i]
                + self.dilation[i] * (k - 1)
                + 1
            )
            pads.append(self.in_shape[1 + i] - full)
        return pads[0], pads[1]

    def backward(self, A: Tensor) -> tuple[list[Tensor | None], Tensor | None]:
        lead = A.shape[:2]
        A_in = self._transpose(A.reshape(-1, *self.shape), self.weight, self._output_padding())
        A_in = A_in.reshape(*lead, *self.in_shape)
        bias = None if self.bias is None else A.sum((-1, -2)).matmul(self.bias)
        return [A_in], bias

    def _apply(self, m: Tensor, w: Tensor) -> Tensor:
        return self._correlate(m, w)

    def budget(self, mags: list[Tensor]) -> Tensor:
        w = self.weight
        # products per output (IBP) plus per input (the adjoint of a backward step)
        fan = (w.shape[1] + w.shape[0] // self.groups) * w.shape[2] * w.shape[3]
        return _conv_budget(self, mags[0], fan)


def _conv_budget(op, m: Tensor, fan_in: int) -> Tensor:
    Gw = op._apply(m, op.weight.abs())
    bias = None if op.bias is None else op.bias.abs()[:, None, None]
    n_out = op.shape[0] * op.shape[1] * op.shape[2]
    return _affine_budget(Gw, bias, fan_in, n_out, _conv_error(op, m))


def _conv_error(op, m: Tensor) -> Tensor | None:
    err = None if op.weight_err is None else op._apply(m, op.weight_err)
    if op.bias_err is not None:
        b = op.bias_err[:, None, None]
        err = b.expand(m.shape[0], *op.shape) if err is None else err + b
    return err


@dataclass
class ConvTranspose2dOp(_ConvFields):
    """2-D transposed convolution (the adjoint of a convolution) with zero padding."""

    output_padding: tuple[int, int] = (0, 0)

    def forward(self, x: Tensor) -> Tensor:
        return self._transpose(x, self.weight, self.output_padding, self.bias)

    def ibp(self, bounds: Interval) -> Interval:
        c, r = _centre_radius(bounds)
        c = self.forward(c)
        r = self._apply(r, self.weight.abs())
        return c - r, c + r

    def backward(self, A: Tensor) -> tuple[list[Tensor | None], Tensor | None]:
        lead = A.shape[:2]
        A_in = self._correlate(A.reshape(-1, *self.shape), self.weight)
        # with output_padding >= stride (allowed when the dilation is larger) the correlation
        # also covers positions past the input: they are no inputs, drop them
        A_in = A_in[..., : self.in_shape[1], : self.in_shape[2]].reshape(*lead, *self.in_shape)
        bias = None if self.bias is None else A.sum((-1, -2)).matmul(self.bias)
        return [A_in], bias

    def _apply(self, m: Tensor, w: Tensor) -> Tensor:
        return self._transpose(m, w, self.output_padding)

    def budget(self, mags: list[Tensor]) -> Tensor:
        w = self.weight
        fan = (w.shape[0] // self.groups + w.shape[1]) * w.shape[2] * w.shape[3]
        return _conv_budget(self, mags[0], fan)


@dataclass
class ScaleOp(AffineOp):
    """y = x * scale + shift, elementwise with constants broadcast over the per-sample shape.

    Eval-mode BatchNorm, multiplication/division by constants and addition of constants all
    become this op. `scale`/`shift` have at most as many dimensions as the per-sample shape.
    """

    scale: Tensor | None = None
    shift: Tensor | None = None
    #: bounds on |real - stored| of scale and shift (None: exact), e.g. the rounding of the
    #: reciprocal of a divisor or of an eval BatchNorm's rsqrt
    scale_err: Tensor | None = None
    shift_err: Tensor | None = None

    def forward(self, x: Tensor) -> Tensor:
        y = x if self.scale is None else x * self.scale
        return y if self.shift is None else y + self.shift

    def ibp(self, bounds: Interval) -> Interval:
        c, r = _centre_radius(bounds)
        c = self.forward(c)
        if self.scale is not None:
            r = r * self.scale.abs()
        return c - r, c + r

    def backward(self, A: Tensor) -> tuple[list[Tensor | None], Tensor | None]:
        A_in = A if self.scale is None else A * self.scale
        if self.shift is None:
            return [A_in], None
        return [A_in], flat_sum(A * self.shift)

    def budget(self, mags: list[Tensor]) -> Tensor:
        # elementwise products (a few roundings); a backward step sums the shift over all
        # features
        m = mags[0]
        G = m if self.scale is None else m * self.scale.abs()
        bud = gamma(4, G.dtype) * G
        if self.shift is not None:
            bud = bud + gamma(self.shape_numel(), G.dtype) * self.shift.abs()
        if self.scale_err is not None:
            bud = bud + m * self.scale_err
        if self.shift_err is not None:
            bud = bud + self.shift_err
        return bud

    def shape_numel(self) -> int:
        n = 1
        for d in self.shape:
            n *= d
        return n


def _fold_errors(w_abs: Tensor, w_err: Tensor | None, s: Tensor, s_err: Tensor | None) -> Tensor:
    """Bound on |real - stored| of weights w * s (per output channel, broadcast like `w`):
    the product's rounding plus the errors the factors carried."""
    u = unit(w_abs.dtype)
    err = w_abs * (s.abs() * u if s_err is None else s.abs() * u + s_err * (1 + u))
    if w_err is not None:
        err = err + w_err * (s.abs() if s_err is None else s.abs() + s_err)
    return 1.01 * err


def _fold_bias_errors(
    b: Tensor | None,
    b_err: Tensor | None,
    s: Tensor,
    s_err: Tensor | None,
    t: Tensor | None,
    t_err: Tensor | None,
) -> Tensor | None:
    """Bound on |real - stored| of the folded bias b * s + t (per output channel)."""
    u = unit(s.dtype)
    err = None
    if b is not None:
        err = 2 * u * b.abs() * s.abs()
        if s_err is not None:
            err = err + b.abs() * s_err
        if b_err is not None:
            err = err + b_err * (s.abs() if s_err is None else s.abs() + s_err)
    if t is not None:
        e_t = 2 * u * t.abs() if t_err is None else 2 * u * t.abs() + t_err
        err = e_t if err is None else err + e_t
    return None if err is None else 1.01 * err


def fold_scale_into(op: AffineOp, scale: ScaleOp) -> AffineOp | None:
    """`scale(op(x))` as one op when `op` is dense/conv and the scale is per output channel.

    The folded constants are rounded products: their error bounds travel in the op's
    `weight_err` / `bias_err` (see `spvt_rl.bounds.rounding`)."""
    s = scale.scale
    t = scale.shift
    if isinstance(op, DenseOp):
        out = op.weight.shape[0]
        if len(op.shape) != 1:
            return None
        s_vec = torch.ones(out, dtype=op.weight.dtype, device=op.weight.device) if s is None else s
        s_vec = s_vec.expand(out) if s_vec.dim() <= 1 else None
        if s_vec is None or (t is not None and t.dim() > 1):
            return None
        s_err = None if scale.scale_err is None else scale.scale_err.expand(out)
        t_err = None if scale.shift_err is None else scale.shift_err.expand(out)
        weight = op.weight * s_vec[:, None]
        w_err = None if op.weight_err is None else op.weight_err
        weight_err = _fold_errors(
            op.weight.abs(), w_err, s_vec[:, None], None if s_err is None else s_err[:, None]
        )
        bias = op.bias * s_vec if op.bias is not None else None
        t_vec = None if t is None else t.expand(out)
        bias_err = _fold_bias_errors(op.bias, op.bias_err, s_vec, s_err, t_vec, t_err)
        if t is not None:
            bias = t_vec if bias is None else bias + t
        return DenseOp(
            op.inputs, op.shape, op.path, weight=weight, bias=bias,
            weight_err=weight_err, bias_err=bias_err,
        )  # fmt: skip
    if isinstance(op, (Conv2dOp, ConvTranspose2dOp)):
        channels = op.shape[0]

        def per_channel(v: Tensor | None) -> Tensor | bool | None:
            if v is None:
                return None
            if v.dim() == 0 or v.numel() == 1:
                return v.reshape(1).expand(channels)
            if v.dim() == 3 and v.shape[1:] == (1, 1) and v.shape[0] == channels:
                return v.reshape(channels)
            return False

        s_c, t_c = per_channel(s), per_channel(t)
        if s_c is False or t_c is False:
            return None
        s_e, t_e = per_channel(scale.scale_err), per_channel(scale.shift_err)
        kwargs = {k: getattr(op, k) for k in op.__dataclass_fields__}

        def times_channel(w: Tensor, c: Tensor) -> Tensor:
            if isinstance(op, Conv2dOp):
                return w * c[:, None, None, None]
            # [in, out/groups, kh, kw]: output channel o = g * (out/groups) + j
            groups, per = op.groups, w.shape[1]
            w5 = w.reshape(groups, -1, per, *w.shape[2:])
            return (w5 * c.reshape(groups, 1, per, 1, 1)).reshape(w.shape)

        weight, weight_err = op.weight, op.weight_err
        if s_c is not None:
            u = unit(weight.dtype)
            err = times_channel(weight.abs(), s_c.abs() * u + (0 if s_e is None else s_e))
            if weight_err is not None:
                err = err + times_channel(weight_err, s_c.abs() + (0 if s_e is None else s_e))
            weight = times_channel(weight, s_c)
            weight_err = 1.01 * err
        bias, bias_err = op.bias, op.bias_err
        one = torch.ones(channels, dtype=weight.dtype, device=weight.device)
        if bias is not None or t_c is not None:
            bias_err = _fold_bias_errors(bias, bias_err, one if s_c is None else s_c, s_e, t_c, t_e)
        if bias is not None and s_c is not None:
            bias = bias * s_c
        if t_c is not None:
            bias = t_c if bias is None else bias + t_c
        kwargs.update(weight=weight, bias=bias, weight_err=weight_err, bias_err=bias_err)
        return type(op)(**kwargs)
    return None
