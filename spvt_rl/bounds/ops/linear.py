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


def _centre_radius(bounds: Interval) -> Interval:
    lo, hi = bounds
    return (lo + hi) / 2, (hi - lo) / 2


@dataclass
class DenseOp(AffineOp):
    """y = x W^T + b over the last dimension (nn.Linear, F.linear)."""

    weight: Tensor | None = None  # [out, in]
    bias: Tensor | None = None  # [out]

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

    def backward_rows(self, idx: Tensor, sign: Tensor) -> tuple[Tensor, Tensor | None]:
        """Rows `sign * e_idx` of the output: gather weight rows instead of a matmul.

        `idx` [B, R] are output neuron indices (1-D outputs only), `sign` [R] is +1 or -1.
        """
        A_in = self.weight[idx] * sign[None, :, None]
        bias = None if self.bias is None else self.bias[idx] * sign[None, :]
        return A_in, bias


@dataclass
class Conv2dOp(AffineOp):
    """2-D convolution with zero padding."""

    weight: Tensor | None = None  # [out, in/groups, kh, kw]
    bias: Tensor | None = None
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)
    dilation: tuple[int, int] = (1, 1)
    groups: int = 1
    in_shape: tuple[int, ...] = ()

    def forward(self, x: Tensor) -> Tensor:
        return F.conv2d(
            x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups
        )

    def ibp(self, bounds: Interval) -> Interval:
        c, r = _centre_radius(bounds)
        c = self.forward(c)
        r = F.conv2d(
            r, self.weight.abs(), None, self.stride, self.padding, self.dilation, self.groups
        )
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
        A_in = F.conv_transpose2d(
            A.reshape(-1, *self.shape),
            self.weight,
            None,
            self.stride,
            self.padding,
            self._output_padding(),
            self.groups,
            self.dilation,
        ).reshape(*lead, *self.in_shape)
        bias = None if self.bias is None else A.sum((-1, -2)).matmul(self.bias)
        return [A_in], bias


@dataclass
class ConvTranspose2dOp(AffineOp):
    """2-D transposed convolution (the adjoint of a convolution) with zero padding."""

    weight: Tensor | None = None  # [in, out/groups, kh, kw]
    bias: Tensor | None = None
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)
    output_padding: tuple[int, int] = (0, 0)
    dilation: tuple[int, int] = (1, 1)
    groups: int = 1
    in_shape: tuple[int, ...] = ()

    def forward(self, x: Tensor) -> Tensor:
        return F.conv_transpose2d(
            x,
            self.weight,
            self.bias,
            self.stride,
            self.padding,
            self.output_padding,
            self.groups,
            self.dilation,
        )

    def ibp(self, bounds: Interval) -> Interval:
        c, r = _centre_radius(bounds)
        c = self.forward(c)
        r = F.conv_transpose2d(
            r,
            self.weight.abs(),
            None,
            self.stride,
            self.padding,
            self.output_padding,
            self.groups,
            self.dilation,
        )
        return c - r, c + r

    def backward(self, A: Tensor) -> tuple[list[Tensor | None], Tensor | None]:
        lead = A.shape[:2]
        A_in = F.conv2d(
            A.reshape(-1, *self.shape),
            self.weight,
            None,
            self.stride,
            self.padding,
            self.dilation,
            self.groups,
        ).reshape(*lead, *self.in_shape)
        bias = None if self.bias is None else A.sum((-1, -2)).matmul(self.bias)
        return [A_in], bias


@dataclass
class ScaleOp(AffineOp):
    """y = x * scale + shift, elementwise with constants broadcast over the per-sample shape.

    Eval-mode BatchNorm, multiplication/division by constants and addition of constants all
    become this op. `scale`/`shift` have at most as many dimensions as the per-sample shape.
    """

    scale: Tensor | None = None
    shift: Tensor | None = None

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


def fold_scale_into(op: AffineOp, scale: ScaleOp) -> AffineOp | None:
    """`scale(op(x))` as one op when `op` is dense/conv and the scale is per output channel."""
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
        weight = op.weight * s_vec[:, None]
        bias = op.bias * s_vec if op.bias is not None else None
        if t is not None:
            bias = t.expand(out) if bias is None else bias + t
        return DenseOp(op.inputs, op.shape, op.path, weight=weight, bias=bias)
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
        kwargs = {k: getattr(op, k) for k in op.__dataclass_fields__}
        weight = op.weight
        if s_c is not None:
            if isinstance(op, Conv2dOp):
                weight = weight * s_c[:, None, None, None]
            else:  # [in, out/groups, kh, kw]: output channel o = g * (out/groups) + j
                groups, per = op.groups, weight.shape[1]
                w = weight.reshape(groups, -1, per, *weight.shape[2:])
                weight = (w * s_c.reshape(groups, 1, per, 1, 1)).reshape(weight.shape)
        bias = op.bias
        if bias is not None and s_c is not None:
            bias = bias * s_c
        if t_c is not None:
            bias = t_c if bias is None else bias + t_c
        kwargs.update(weight=weight, bias=bias)
        return type(op)(**kwargs)
    return None
