"""Soundness fuzzer for `spvt_rl.bounds.compute_bounds` and `spvt_rl.verify.reach` (issue 13).

It keeps drawing random things and attacks every bound the engine returns:

* **networks** built from a small JSON-able spec that mixes every supported op: Linear, Conv2d,
  ConvTranspose2d (odd kernels, strides, paddings, dilations, output paddings), BatchNorm1d/2d in
  eval mode with random running statistics, ReLU / LeakyReLU / Tanh / Sigmoid (module and
  functional forms), view / flatten, cat of two branches, residual add, a constant buffer
  product and Python float literals in the forward (`x / 255 * 0.9 - 0.1`); one- and two-input
  modules (a tuple of boxes, like the generator g(z, s)); sometimes extreme weights (1e-4 to 1e6)
  or BatchNorm variances; boxes from points and 1e-12 wide to 1e3 wide, around 0, around 1 and
  near 1e4; every method (ibp, crown, crown-ibp, alpha-crown) with random options (intersect,
  intersect_intermediate, sparse, fast_path, chain_strategy, row_precision, smooth_s_shaped,
  crown_max_neurons, max_batch, alpha's intermediate, input_rows). Each box is attacked with
  its corners, uniform samples and PGD (signed gradient ascent and descent on outputs).
* **closed loops** on the real tasks (taxi, lane, minicity, drone, carla_ref when the authors'
  files are present) with small random generator and controller nets (a controller sometimes
  without its final tanh, which reach must refuse) or the project's AdditiveLatentGenerator +
  MLPController (which reach fuses into one chain when it can), point and small initial boxes,
  every method, coupled step on/off and state-box splitting on/off. Attack: sampled initial
  states and latent sequences (box corners included) and the project's falsifier; every
  sampled state and action must lie in the box of its step, and no box verified safe may
  contain an unsafe sampled trajectory.

What counts as a violation (the rigorous part)
----------------------------------------------
The engine claims its bounds hold for the *real-number* network (DESIGN.md: "float32 or float64
with a rounding budget (or outward rounding) on every bound"): weights and running statistics
as stored, literals as the Python floats written in the forward, real +, *, /, sqrt, tanh, exp.
A float64 forward pass is not that network: it rounds (about 1e-16 relative per op), so judging
a float64 bound by a float64 forward would both miss real violations and report false ones. So:

1. Every sample is evaluated by an independent reference forward in 64-bit-mantissa
   `numpy.longdouble` (x87 extended, 2^11 times more precise than float64; conv layers become
   their exact dense matrices). A sample whose reference lies outside [lb, ub] -- strictly, no
   tolerance -- is a *suspect*.
2. The worst suspects are re-evaluated in 256-bit `mpmath` arithmetic; a suspect is a
   violation when that value passes the bound by more than 2^-120 (1 + |bound|), which is far
   above the 256-bit evaluation's own error and far below a float64 ulp. When the per-network
   budget of 256-bit evaluations is spent, a suspect counts only if its extended-precision
   excess is above 1e-12 (1 + |bound| + |reference|), far beyond that evaluation's error.
   So every reported violation is real; none is a rounding artefact of the check itself.
   The one blind zone: an excess below the extended evaluation's error (about 1e-18 of the
   magnitudes) on a sample the 256-bit check never saw; no rounding budget is that small.
3. No tolerance is granted to the engine: its own rounding budget (or outward rounding) is
   what must make a bound hold for the real-number value. float32 runs (`--dtype float32`,
   float32 modules and boxes) are judged the same way.
4. Closed loops are rolled out in the same extended precision (the networks' reference
   forward and an extended-precision port of the bicycle and quadrotor steps with the
   constants the code computes); states and actions must lie in their boxes, strictly. The
   safety of a sampled state is judged on its extended-precision value rounded to float64.
   Refusals (BoundsError or ValueError naming the problem, e.g. a controller whose output is
   not bounded to the action range) are counted and listed, never counted as violations;
   any other exception is a crash, listed (grouped by message) with a reproduction.

`--device cuda` computes the bounds (and reach) there; sampling, PGD and every reference stay
on the CPU. Each violation (and crash) writes a reproduction to `--out`: a `.pt` file with
the network spec (or the loop's models, boxes and settings), its state_dict, the boxes, the
method and options and the offending point; replay it with
`python tools/fuzz_soundness.py --replay FILE.pt`.

Usage (from the repository root, one thread):
    OMP_NUM_THREADS=1 python tools/fuzz_soundness.py --seed 0 --networks 500 --loops 100 \\
        --samples 2100 --out outputs/fuzz --minutes 15
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import random
import re
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mpmath
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

REPO_ROOT = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("spvt_rl") is None:  # PYTHONPATH may point at another snapshot
    sys.path.insert(0, str(REPO_ROOT))

from spvt_rl.bounds import BoundsError, InputRows, compute_bounds  # noqa: E402
from spvt_rl.tasks.base import Task  # noqa: E402
from spvt_rl.verify.reach import ReachResult  # noqa: E402

METHODS = ("ibp", "crown", "crown-ibp", "alpha-crown")
MP_PREC = 256
MP_SLACK = 2.0**-120
LD_CERTAIN = 1e-12
MP_PER_NETWORK = 8
LITERALS = (255.0, 0.9, 0.1, 1e-3, 3.3, 0.7, 1.0 / 3.0, 2.0, -1.5, 1e4, 0.5)


# ---- reference arithmetic --------------------------------------------------------------------
@dataclass(frozen=True)
class Backend:
    """Elementwise arithmetic for the reference forward: extended (longdouble) or 256-bit."""

    name: str
    cast: Callable[[np.ndarray], np.ndarray]
    tanh: Callable[[np.ndarray], np.ndarray]
    exp: Callable[[np.ndarray], np.ndarray]
    sqrt: Callable[[np.ndarray], np.ndarray]
    sin: Callable[[np.ndarray], np.ndarray]
    cos: Callable[[np.ndarray], np.ndarray]
    tan: Callable[[np.ndarray], np.ndarray]


def _ld_cast(a: Any) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).astype(np.longdouble)


def _vec(f: Callable) -> Callable[[np.ndarray], np.ndarray]:
    return np.vectorize(f, otypes=[object])


LD = Backend("longdouble", _ld_cast, np.tanh, np.exp, np.sqrt, np.sin, np.cos, np.tan)
MP = Backend(
    "mpmath",
    lambda a: _vec(lambda v: mpmath.mpf(float(v)))(np.asarray(a, dtype=np.float64)),
    _vec(mpmath.tanh), _vec(mpmath.exp), _vec(mpmath.sqrt),
    _vec(mpmath.sin), _vec(mpmath.cos), _vec(mpmath.tan),
)  # fmt: skip


def to_numpy(t: Tensor) -> np.ndarray:
    """A float tensor as float64 numpy (exact for float32 and float64)."""
    return t.detach().to("cpu", torch.float64).numpy()


# ---- network blocks: a torch forward and an independent reference forward -------------------
class Block(nn.Module):
    """One step of a spec network; `ref(x, B)` evaluates it on [N, *shape] backend arrays."""

    def ref(self, x: np.ndarray, B: Backend) -> np.ndarray:
        raise NotImplementedError


class Affine(Block):
    """Linear, Conv2d or ConvTranspose2d; the reference uses its exact dense matrix."""

    def __init__(self, layer: nn.Module, in_shape: Sequence[int]) -> None:
        super().__init__()
        self.layer = layer
        self.in_shape = tuple(in_shape)

    def forward(self, x: Tensor) -> Tensor:
        return self.layer(x)

    def matrix(self) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
        """(M [out, in], bias [out], out_shape): one weight per (output, input) pair, so the
        product with basis vectors is exact."""
        m = self.layer
        w = m.weight.detach().double()
        n = math.prod(self.in_shape)
        eye = torch.eye(n, dtype=torch.float64).view(n, *self.in_shape)
        with torch.no_grad():
            if isinstance(m, nn.Linear):
                out = F.linear(eye, w)
            elif isinstance(m, nn.Conv2d):
                out = F.conv2d(eye, w, None, m.stride, m.padding, m.dilation, m.groups)
            else:
                out = F.conv_transpose2d(
                    eye, w, None, m.stride, m.padding, m.output_padding, m.groups, m.dilation
                )
        shape = tuple(out.shape[1:])
        bias = torch.zeros(shape, dtype=torch.float64)
        if m.bias is not None:
            b = m.bias.detach().double()
            bias = bias + (b if len(shape) == 1 else b.view(-1, 1, 1))
        return to_numpy(out.reshape(n, -1).T), to_numpy(bias.reshape(-1)), shape

    def ref(self, x: np.ndarray, B: Backend) -> np.ndarray:
        M, b, shape = self.matrix()
        y = np.matmul(x.reshape(len(x), -1), B.cast(M.T)) + B.cast(b)
        return y.reshape(len(x), *shape)


class Norm(Block):
    """BatchNorm1d/2d in eval mode; reference (x - mean) / sqrt(var + eps) * weight + bias."""

    def __init__(self, bn: nn.Module) -> None:
        super().__init__()
        self.bn = bn

    def forward(self, x: Tensor) -> Tensor:
        return self.bn(x)

    def ref(self, x: np.ndarray, B: Backend) -> np.ndarray:
        bn = self.bn
        view = (-1,) + (1,) * (x.ndim - 2)
        mean, var = (B.cast(to_numpy(t)).reshape(view) for t in (bn.running_mean, bn.running_var))
        w, b = (B.cast(to_numpy(t)).reshape(view) for t in (bn.weight, bn.bias))
        return (x - mean) / B.sqrt(var + bn.eps) * w + b


class Act(Block):
    """relu / leaky / tanh / sigmoid, as an nn module or a functional call."""

    def __init__(self, fn: str, functional: bool, slope: float = 0.01) -> None:
        super().__init__()
        self.fn, self.functional, self.slope = fn, functional, float(slope)
        modules = {"relu": nn.ReLU(), "leaky": nn.LeakyReLU(self.slope), "tanh": nn.Tanh()}
        self.module = modules.get(fn, nn.Sigmoid())

    def forward(self, x: Tensor) -> Tensor:
        if not self.functional:
            return self.module(x)
        if self.fn == "relu":
            return torch.relu(x)
        if self.fn == "leaky":
            return F.leaky_relu(x, self.slope)
        return torch.tanh(x) if self.fn == "tanh" else torch.sigmoid(x)

    def ref(self, x: np.ndarray, B: Backend) -> np.ndarray:
        if self.fn == "relu":
            return np.where(x > 0, x, x * 0)
        if self.fn == "leaky":
            return np.where(x > 0, x, x * self.slope)
        return B.tanh(x) if self.fn == "tanh" else 1 / (1 + B.exp(-x))


class Literal(Block):
    """Python float literals in the forward: x * c, x / c, x + c, x - c, c - x, -x."""

    def __init__(self, ops: Sequence[Sequence[Any]]) -> None:
        super().__init__()
        self.ops = [(str(o[0]), float(o[1]) if len(o) > 1 else 0.0) for o in ops]

    def forward(self, x: Tensor) -> Tensor:
        for op, c in self.ops:
            x = self.literal(op, c, x)
        return x

    @staticmethod
    def literal(op: str, c: float, x: Any) -> Any:
        if op == "mul":
            return x * c
        if op == "div":
            return x / c
        if op == "add":
            return x + c
        if op == "sub":
            return x - c
        return c - x if op == "rsub" else -x

    def ref(self, x: np.ndarray, B: Backend) -> np.ndarray:
        for op, c in self.ops:
            x = self.literal(op, c, x)
        return x


class Scale(Block):
    """x * buffer (a per-feature constant, like the generators' condition_scale)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.register_buffer("scale", torch.ones(n, dtype=torch.float64))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.scale

    def ref(self, x: np.ndarray, B: Backend) -> np.ndarray:
        return x * B.cast(to_numpy(self.scale))


class View(Block):
    """x.view(-1, *shape), or x.flatten(1) / nn.Flatten() when shape is None."""

    def __init__(self, shape: Sequence[int] | None, module: bool = False) -> None:
        super().__init__()
        self.shape = None if shape is None else tuple(shape)
        self.flat = nn.Flatten() if module else None

    def forward(self, x: Tensor) -> Tensor:
        if self.shape is not None:
            return x.view(-1, *self.shape)
        return self.flat(x) if self.flat is not None else x.flatten(1)

    def ref(self, x: np.ndarray, B: Backend) -> np.ndarray:
        return x.reshape(len(x), *(self.shape or (-1,)))


class Residual(Block):
    """x + body(x)."""

    def __init__(self, body: list[Block]) -> None:
        super().__init__()
        self.body = nn.ModuleList(body)

    def forward(self, x: Tensor) -> Tensor:
        y = x
        for b in self.body:
            y = b(y)
        return x + y

    def ref(self, x: np.ndarray, B: Backend) -> np.ndarray:
        y = x
        for b in self.body:
            y = b.ref(y, B)
        return x + y


class Branch(Block):
    """torch.cat([left(x), right(x)], dim=1)."""

    def __init__(self, left: list[Block], right: list[Block]) -> None:
        super().__init__()
        self.left, self.right = nn.ModuleList(left), nn.ModuleList(right)

    def forward(self, x: Tensor) -> Tensor:
        a, b = x, x
        for m in self.left:
            a = m(a)
        for m in self.right:
            b = m(b)
        return torch.cat([a, b], dim=1)

    def ref(self, x: np.ndarray, B: Backend) -> np.ndarray:
        a, b = x, x
        for m in self.left:
            a = m.ref(a, B)
        for m in self.right:
            b = m.ref(b, B)
        return np.concatenate([a, b], axis=1)


class SpecNet(nn.Module):
    """Inputs -> per-input literals -> cat (two inputs) -> body. Built by `build_net(spec)`."""

    def __init__(self, spec: dict) -> None:
        super().__init__()
        self.spec = spec
        self.pre = nn.ModuleList(Literal(ops) for ops in spec["pre"])
        self.body = nn.ModuleList(_blocks(spec["body"]))

    def run(self, xs: Sequence[Tensor]) -> Tensor:
        parts = [p(x) for p, x in zip(self.pre, xs)]
        x = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
        for b in self.body:
            x = b(x)
        return x

    def ref(self, xs: Sequence[np.ndarray], B: Backend) -> np.ndarray:
        """Reference outputs [N, n_out] for inputs given as backend arrays [N, *shape_k]."""
        with np.errstate(over="ignore"):  # exp(-x) = inf in a sigmoid is exact enough: 1/inf
            return self._ref(xs, B)

    def _ref(self, xs: Sequence[np.ndarray], B: Backend) -> np.ndarray:
        parts = [p.ref(x, B) for p, x in zip(self.pre, xs)]
        x = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
        for b in self.body:
            x = b.ref(x, B)
        return x.reshape(len(x), -1)


class Net1(SpecNet):
    def forward(self, x: Tensor) -> Tensor:
        return self.run([x])


class Net2(SpecNet):
    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        return self.run([x, y])


def _blocks(layers: list[dict]) -> list[Block]:
    return [_block(layer) for layer in layers]


def _block(s: dict) -> Block:
    """One block from its spec entry (see `draw_layers` for the kinds)."""
    kind = s["kind"]
    if kind == "linear":
        return Affine(nn.Linear(s["in"], s["out"], bias=s.get("bias", True)), (s["in"],))
    if kind == "conv":
        c = s["in_shape"][0]
        conv = nn.Conv2d(c, s["out"], s["k"], s["stride"], s["pad"], s["dil"], bias=s["bias"])
        return Affine(conv, s["in_shape"])
    if kind == "deconv":
        c = s["in_shape"][0]
        layer = nn.ConvTranspose2d(
            c, s["out"], s["k"], s["stride"], s["pad"], s["outpad"], bias=s["bias"],
            dilation=s["dil"],
        )  # fmt: skip
        return Affine(layer, s["in_shape"])
    if kind == "bn":
        shape = s["shape"]
        return Norm(nn.BatchNorm1d(shape[0]) if len(shape) == 1 else nn.BatchNorm2d(shape[0]))
    if kind == "act":
        return Act(s["fn"], s["functional"], s.get("slope", 0.01))
    if kind == "lit":
        return Literal(s["ops"])
    if kind == "scale":
        return Scale(s["n"])
    if kind == "view":
        return View(s.get("shape"), s.get("module", False))
    if kind == "res":
        return Residual(_blocks(s["body"]))
    if kind == "cat":
        return Branch(_blocks(s["left"]), _blocks(s["right"]))
    raise ValueError(f"unknown block kind {kind!r}")


def build_net(spec: dict) -> SpecNet:
    """A float64 eval-mode module from its spec (weights at their init until randomised)."""
    cls = Net1 if len(spec["inputs"]) == 1 else Net2
    return cls(spec).double().eval()


def build_model(spec: dict) -> nn.Module:
    """A spec network, or one of the project's own models (spec {"project": name, ...}:
    AdditiveLatentGenerator, which reach fuses with an MLPController, or MLPController)."""
    if "project" not in spec:
        return build_net(spec)
    from spvt_rl.models.controller import MLPController
    from spvt_rl.models.generator import AdditiveLatentGenerator

    cls = AdditiveLatentGenerator if spec["project"] == "additive" else MLPController
    net = cls(**spec["kwargs"]).double().eval()
    net.spec = spec
    return net


def reference(net: nn.Module, xs: Sequence[np.ndarray], B: Backend) -> np.ndarray:
    """Reference outputs [N, n_out] of a spec network or of a project model."""
    if isinstance(net, SpecNet):
        return net.ref(xs, B)
    if net.spec["project"] == "additive":  # tanh?(scene(c * scale)) + latent(z)
        z, c = xs
        scene = _sequential_ref(net.scene, c * B.cast(to_numpy(net.condition_scale)), B)
        return scene + Affine(net.latent, (z.shape[1],)).ref(z, B)
    return _sequential_ref(net.network, xs[0].reshape(len(xs[0]), -1), B)


def _sequential_ref(seq: nn.Sequential, x: np.ndarray, B: Backend) -> np.ndarray:
    """Linear / BatchNorm1d / ReLU / Tanh layers of a project model, on [N, d] arrays."""
    for m in seq:
        if isinstance(m, nn.Linear):
            x = Affine(m, (x.shape[1],)).ref(x, B)
        elif isinstance(m, nn.BatchNorm1d):
            x = Norm(m).ref(x, B)
        else:
            x = Act("relu" if isinstance(m, nn.ReLU) else "tanh", False).ref(x, B)
    return x


# ---- drawing random specs --------------------------------------------------------------------
MAX_NUMEL = 48


def _conv_out(h: int, k: int, s: int, p: int, d: int) -> int:
    return (h + 2 * p - d * (k - 1) - 1) // s + 1


def _deconv_out(h: int, k: int, s: int, p: int, op: int, d: int) -> int:
    return (h - 1) * s - 2 * p + d * (k - 1) + op + 1


def _act_spec(
    rng: random.Random, fns: Sequence[str] = ("relu", "leaky", "tanh", "sigmoid")
) -> dict:
    fn = rng.choice(fns)
    slope = rng.choice([0.0, 0.01, 0.2, 0.5, 1.0])
    return {"kind": "act", "fn": fn, "functional": rng.random() < 0.4, "slope": slope}


def _lit_spec(rng: random.Random) -> dict:
    ops = [[rng.choice(["mul", "div", "add", "sub", "rsub"]), rng.choice(LITERALS)]]
    ops += [["mul", rng.choice(LITERALS)]] if rng.random() < 0.5 else []
    return {"kind": "lit", "ops": ops + ([["neg"]] if rng.random() < 0.2 else [])}


def _conv_spec(rng: random.Random, shape: tuple[int, ...]) -> tuple[dict, tuple[int, ...]] | None:
    """A Conv2d or ConvTranspose2d that fits the size budget, or None."""
    _, h, w = shape
    for _ in range(8):
        k, s, d = rng.choice([1, 2, 3]), rng.choice([1, 1, 2]), rng.choice([1, 1, 2])
        out = rng.randint(1, 3)
        bias = rng.random() < 0.8
        if rng.random() < 0.5:
            p = rng.randint(0, k // 2 + d - 1)
            oh, ow = _conv_out(h, k, s, p, d), _conv_out(w, k, s, p, d)
            spec = {"kind": "conv", "in_shape": list(shape), "out": out, "k": k, "stride": s,
                    "pad": p, "dil": d, "bias": bias}  # fmt: skip
        else:
            p = rng.randint(0, max(0, d * (k - 1)))
            op = rng.randint(0, max(s, d) - 1)
            oh, ow = _deconv_out(h, k, s, p, op, d), _deconv_out(w, k, s, p, op, d)
            spec = {"kind": "deconv", "in_shape": list(shape), "out": out, "k": k, "stride": s,
                    "pad": p, "outpad": op, "dil": d, "bias": bias}  # fmt: skip
        if oh >= 1 and ow >= 1 and out * oh * ow <= MAX_NUMEL:
            return spec, (out, oh, ow)
    return None


def draw_layers(rng: random.Random, shape: tuple[int, ...], depth: int) -> tuple[list, tuple]:
    """`depth` random layers from a per-sample `shape` ((n,) or (c, h, w)); returns the layer
    specs and the final shape."""
    layers: list[dict] = []
    for _ in range(depth):
        r = rng.random()
        if len(shape) == 3:
            if r < 0.45:
                conv = _conv_spec(rng, shape)
                if conv is not None:
                    layers.append(conv[0])
                    shape = conv[1]
            elif r < 0.6:
                layers.append({"kind": "bn", "shape": list(shape)})
            elif r < 0.8:
                layers.append(_act_spec(rng))
            elif r < 0.87:
                c, d = shape[0], rng.choice([1, 2])
                conv = {"kind": "conv", "in_shape": list(shape), "out": c, "k": 3, "stride": 1,
                        "pad": d, "dil": d, "bias": True}  # fmt: skip
                layers.append({"kind": "res", "body": [_act_spec(rng), conv]})
            elif r < 0.93:
                left, right = _conv_spec(rng, shape), None
                if left is not None:
                    right = dict(left[0], out=rng.randint(1, 2))
                    if (
                        left[1][0] + right["out"] <= 4
                        and (left[1][0] + right["out"]) * math.prod(left[1][1:]) <= MAX_NUMEL
                    ):
                        layers.append({"kind": "cat", "left": [left[0]], "right": [right]})
                        shape = (left[1][0] + right["out"], *left[1][1:])
            else:
                layers.append({"kind": "view", "module": rng.random() < 0.5})
                shape = (math.prod(shape),)
            continue
        n = shape[0]
        if r < 0.3:
            out = rng.randint(1, 8)
            layers.append({"kind": "linear", "in": n, "out": out, "bias": rng.random() < 0.9})
            shape = (out,)
        elif r < 0.5:
            layers.append(_act_spec(rng))
        elif r < 0.58:
            layers.append({"kind": "bn", "shape": [n]})
        elif r < 0.68:
            layers.append(_lit_spec(rng))
        elif r < 0.72:
            layers.append({"kind": "scale", "n": n})
        elif r < 0.8:
            body = [{"kind": "linear", "in": n, "out": n}, _act_spec(rng)]
            layers.append({"kind": "res", "body": body})
        elif r < 0.87:
            a, b = rng.randint(1, 4), rng.randint(1, 4)
            left = [{"kind": "linear", "in": n, "out": a}, _act_spec(rng)]
            right = [{"kind": "linear", "in": n, "out": b}]
            layers.append({"kind": "cat", "left": left, "right": right})
            shape = (a + b,)
        else:
            c, h, w = rng.randint(1, 2), rng.randint(1, 4), rng.randint(1, 4)
            layers.append({"kind": "linear", "in": n, "out": c * h * w})
            layers.append({"kind": "view", "shape": [c, h, w]})
            shape = (c, h, w)
    return layers, shape


def draw_spec(
    rng: random.Random,
    inputs: Sequence[Sequence[int]],
    n_out: int | None = None,
    depth: int | None = None,
    final: str | None = None,
) -> dict:
    """A random network spec: inputs of the given per-sample shapes (several inputs are 1-D
    and concatenated), about `depth` layers, `n_out` outputs (random when None) and
    optionally a final activation."""
    pre = [[] if rng.random() < 0.6 else _lit_spec(rng)["ops"] for _ in inputs]
    if rng.random() < 0.1:
        pre[0] = [["div", 255.0], ["mul", 0.9], ["sub", 0.1]]
    depth = rng.randint(1, 6) if depth is None else depth
    start = tuple(inputs[0]) if len(inputs) == 1 else (sum(s[0] for s in inputs),)
    layers, shape = draw_layers(rng, start, depth)
    if len(shape) == 3:
        layers.append({"kind": "view", "module": False})
        shape = (math.prod(shape),)
    out = n_out if n_out is not None else rng.randint(1, 4)
    if n_out is not None or rng.random() < 0.7 or not layers or layers[-1]["kind"] != "linear":
        layers.append({"kind": "linear", "in": shape[0], "out": out})
    if final is not None:
        layers.append({"kind": "act", "fn": final, "functional": rng.random() < 0.3})
    elif rng.random() < 0.3:
        layers.append(_act_spec(rng, ("tanh", "sigmoid")))
    return {"inputs": [[int(d) for d in s] for s in inputs], "pre": pre, "body": layers}


def randomize(net: nn.Module, rng: random.Random, seed: int, extreme: float) -> None:
    """Random weights (gain 0.5-3, sometimes 1e-4..1e6 with probability `extreme`), biases,
    BatchNorm statistics (sometimes tiny variances) and buffer scales."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
                fan = max(1, m.weight[0].numel())
                gain = rng.choice([0.5, 1.5, 3.0])
                if rng.random() < extreme:
                    gain *= rng.choice([1e-4, 1e3, 1e6])
                m.weight.copy_(torch.randn(m.weight.shape, generator=gen, dtype=torch.float64))
                m.weight.mul_(gain / fan**0.5)
                if m.bias is not None:
                    big = 1e3 if rng.random() < extreme else 1.0
                    m.bias.copy_(torch.randn(m.bias.shape, generator=gen, dtype=torch.float64))
                    m.bias.mul_(0.5 * big)
            elif isinstance(m, nn.modules.batchnorm._BatchNorm):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=gen, dtype=torch.float64) * 0.5)
                var = torch.rand(n, generator=gen, dtype=torch.float64) + 0.1
                m.running_var.copy_(var * (1e-6 if rng.random() < extreme else 1.0))
                m.weight.copy_(torch.randn(n, generator=gen, dtype=torch.float64))
                m.bias.copy_(torch.randn(n, generator=gen, dtype=torch.float64) * 0.3)
            elif isinstance(m, Scale):
                m.scale.copy_(torch.randn(m.scale.shape, generator=gen, dtype=torch.float64) * 2)


def as_dtype(net: nn.Module, dtype: torch.dtype) -> tuple[nn.Module, nn.Module]:
    """(the module in `dtype`, a float64 copy with exactly the same weights)."""
    low = build_model(net.spec).to(dtype).eval()
    low.load_state_dict(net.state_dict())
    exact = build_model(net.spec)
    exact.load_state_dict(low.state_dict())
    return low, exact


# ---- boxes and samples -----------------------------------------------------------------------
WIDTHS = (0.0, 1e-12, 1e-10, 5e-9, 1e-7, 1e-4, 1e-2, 0.5, 3.0, 1e3)
CENTRES = ("zero", "unit", "small", "near1e4")


def draw_boxes(
    rng: random.Random, seed: int, shapes: Sequence[Sequence[int]], n: int, dtype: torch.dtype
) -> tuple[list[Tensor], list[Tensor], list[str]]:
    """`n` boxes per input (one batch), each with its own centre and width class; returns
    lows, highs and a label per box ('near1e4/w=1e-12')."""
    gen = torch.Generator().manual_seed(seed)
    labels = [f"{rng.choice(CENTRES)}/w={rng.choice(WIDTHS):g}" for _ in range(n)]
    lows, highs = [], []
    for shape in shapes:
        lo, hi = [], []
        for label in labels:
            where, width = label.split("/w=")
            c = torch.randn(*shape, generator=gen, dtype=torch.float64)
            c = {"zero": 0 * c, "unit": c, "small": 1e-3 * c, "near1e4": 1e4 + c}[where]
            r = float(width) * torch.rand(*shape, generator=gen, dtype=torch.float64)
            r = r * (torch.rand(*shape, generator=gen, dtype=torch.float64) > 0.2)
            lo.append((c - r).to(dtype))
            hi.append((c + r).to(dtype))
        lows.append(torch.stack(lo))
        highs.append(torch.stack(hi))
    return lows, highs, labels


def box_points(lo: Tensor, hi: Tensor, u: Tensor) -> Tensor:
    """lo + u (hi - lo) for u in [0, 1], clamped into the box; u in {0, 1} gives exact corners."""
    x = lo + u * (hi - lo)
    x = torch.where(u == 0, lo, torch.where(u == 1, hi, x))
    return torch.minimum(torch.maximum(x, lo), hi)


def corner_and_uniform(
    lows: Sequence[Tensor], highs: Sequence[Tensor], m: int, gen: torch.Generator
) -> list[Tensor]:
    """m points per box [B, m, *shape] per input: the all-low and all-high corners, random
    corners (a third) and uniform points; all inputs' corners are drawn together."""
    out = []
    for lo, hi in zip(lows, highs):
        u = torch.rand(lo.shape[0], m, *lo.shape[1:], generator=gen, dtype=torch.float64)
        u[:, : m // 3] = u[:, : m // 3].round()
        u[:, 0], u[:, 1 % m] = 0.0, 1.0
        out.append(box_points(lo.unsqueeze(1), hi.unsqueeze(1), u.to(lo.dtype)))
    return out


def pgd_points(
    net64: nn.Module,
    lows: Sequence[Tensor],
    highs: Sequence[Tensor],
    m: int,
    gen: torch.Generator,
    steps: int = 8,
) -> list[Tensor]:
    """m points per box from signed-gradient ascent / descent on the outputs (each point
    pushes one output up or down), from uniform starts, computed in float64."""
    B = lows[0].shape[0]
    lo64 = [lo.double().unsqueeze(1) for lo in lows]
    hi64 = [hi.double().unsqueeze(1) for hi in highs]
    xs = [box_points(lo, hi, torch.rand(B, m, *lo.shape[2:], generator=gen, dtype=torch.float64))
          for lo, hi in zip(lo64, hi64)]  # fmt: skip
    with torch.no_grad():
        n_out = net64(*(x[:, 0] for x in xs)).reshape(B, -1).shape[1]
    target = torch.randint(0, n_out, (m,), generator=gen)
    sign = torch.where(torch.arange(m) % 2 == 0, 1.0, -1.0).double()
    for t in range(steps):
        xs = [x.detach().requires_grad_(True) for x in xs]
        y = net64(*(x.reshape(B * m, *x.shape[2:]) for x in xs)).reshape(B, m, -1)
        objective = (y.gather(2, target.view(1, m, 1).expand(B, m, 1))[..., 0] * sign).sum()
        grads = torch.autograd.grad(objective, xs, allow_unused=True)
        alpha = 0.5 * 0.6**t
        xs = [
            x
            if g is None
            else torch.minimum(torch.maximum(x + alpha * g.sign() * (hi - lo), lo), hi)
            for x, g, lo, hi in zip(xs, grads, lo64, hi64)
        ]
    return [
        torch.minimum(torch.maximum(x.detach().to(lo.dtype), lo.unsqueeze(1)), hi.unsqueeze(1))
        for x, lo, hi in zip(xs, lows, highs)
    ]


# ---- bound runs ------------------------------------------------------------------------------
def draw_run(rng: random.Random, method: str | None, dtype: torch.dtype) -> dict:
    """A method and random options (`method` None: random method too)."""
    method = method or rng.choice(METHODS)
    opts: dict[str, Any] = {"max_batch": rng.choice([None, None, 1, 2])}
    if rng.random() < 0.3:
        opts["max_spec"] = rng.choice([1, 3])
    if method != "ibp":
        opts.update(
            intersect=rng.random() < 0.6,
            intersect_intermediate=rng.random() < 0.5,
            sparse=rng.random() < 0.7,
            fast_path=rng.random() < 0.7,
            chain_strategy=rng.choice(["auto", "variables", "layers"]),
            smooth_s_shaped=rng.random() < 0.3,
            crown_max_neurons=rng.choice([None, None, None, 0, 3]),
        )
        if dtype == torch.float64 and rng.random() < 0.3:
            opts["row_precision"] = "float32"
    if method == "alpha-crown":
        opts["alpha_iterations"] = rng.choice([0, 2, 4])
        if rng.random() < 0.3:
            opts["intermediate"] = "ibp"
    return {"method": method, "options": opts, "input_rows": rng.random() < 0.25}


def make_rows(
    rng: random.Random, seed: int, n_out: int, shapes: list[tuple[int, ...]], dtype: torch.dtype
) -> InputRows:
    """Random InputRows: 1-3 output indices plus random linear terms of some inputs."""
    gen = torch.Generator().manual_seed(seed)
    R = rng.randint(1, 3)
    index = torch.randint(0, n_out, (R,), generator=gen)
    weights = tuple(
        None if rng.random() < 0.3 else torch.randn(R, *s, generator=gen, dtype=dtype) * 2
        for s in shapes
    )
    return InputRows(index, weights)


def rows_reference(
    rows: InputRows, ref: np.ndarray, xs: Sequence[np.ndarray], B: Backend
) -> np.ndarray:
    """Reference values of the rows f(x)[index] + sum_k <W_k, x_k> ([N, R])."""
    out = ref[:, to_numpy(rows.index).astype(int)]
    for W, x in zip(rows.weights, xs):
        if W is not None:
            out = out + np.matmul(x.reshape(len(x), -1), B.cast(to_numpy(W).reshape(len(W), -1).T))
    return out


# ---- violations ------------------------------------------------------------------------------
@dataclass
class Violation:
    """A sample outside its bound, confirmed by the rigorous reference."""

    kind: str  # bound, row, state, action, safety
    where: str  # method / options or task / options
    absolute: float
    relative: float
    confirmed_by: str
    tags: list[str]
    repro: str = ""


@dataclass
class Report:
    """Counts and findings of a fuzz run."""

    networks: int = 0
    bound_runs: int = 0
    loops: int = 0
    reach_runs: int = 0
    network_samples: int = 0
    loop_trajectories: int = 0
    loop_states: int = 0
    suspects: int = 0
    mp_checks: int = 0
    refused: Counter = field(default_factory=Counter)
    errors: list[str] = field(default_factory=list)
    crash_kinds: dict[str, list[str]] = field(default_factory=dict)
    violations: list[Violation] = field(default_factory=list)

    @property
    def samples(self) -> int:
        return self.network_samples + self.loop_trajectories

    def worst(self) -> Violation | None:
        return max(self.violations, key=lambda v: v.relative, default=None)

    def worst_absolute(self) -> Violation | None:
        return max(self.violations, key=lambda v: v.absolute, default=None)


def is_refusal(err: Exception) -> bool:
    """A clear refusal: a BoundsError, or a ValueError / NotImplementedError that a `raise` of
    the project's own checks threw. The same types thrown inside torch (an empty torch.cat,
    a shape mismatch) are crashes: they hid a real bug once."""
    if isinstance(err, BoundsError):
        return True
    if not isinstance(err, ValueError | NotImplementedError):
        return False
    frames = traceback.extract_tb(err.__traceback__)
    if not frames:
        return False
    last = frames[-1]
    return "spvt_rl" in Path(last.filename).parts and (last.line or "").lstrip().startswith("raise")


def _short(err: Exception) -> str:
    text = f"{type(err).__name__}: {err}".splitlines()[0]
    return text[:160]


def note_crash(report: Report, where: str, err: Exception, path: str) -> None:
    """Keep a crash (an exception that is not a clear refusal), grouped by its message with
    the numbers taken out."""
    line = f"{where}: {_short(err)} {path}"
    report.errors.append(line)
    report.crash_kinds.setdefault(re.sub(r"[0-9]+", "N", _short(err)), []).append(line)


def net_tags(spec: dict) -> list[str]:
    """Op kinds in a spec (for grouping findings): 'tanh', 'conv', 'lit', ..."""
    tags: set[str] = set()

    def walk(layers: list[dict]) -> None:
        for s in layers:
            kind = s["kind"]
            tags.add(s["fn"] if kind == "act" else kind)
            for key in ("body", "left", "right"):
                if key in s:
                    walk(s[key])

    walk(spec["body"])
    if any(spec["pre"]):
        tags.add("lit")
    return sorted(tags)


def cpu_state(net: nn.Module) -> dict:
    """A state_dict on the CPU (reproductions load anywhere)."""
    return {k: v.detach().cpu() for k, v in net.state_dict().items()}


def save(out: Path | None, name: str, payload: dict) -> str:
    """Write a reproduction `.pt` (and nothing when out is None); returns its path."""
    if out is None:
        return ""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.pt"
    torch.save(payload, path)
    return str(path)


# ---- one network -----------------------------------------------------------------------------
@dataclass
class Target:
    """One bound run's output to compare: lower/upper [B, n] and reference [B, m, n]."""

    kind: str  # "bound" (the module's outputs) or "row" (input_rows)
    lb: np.ndarray
    ub: np.ndarray
    ref: np.ndarray


class NetworkCase:
    """A random network, its boxes, its attacked samples and their references."""

    def __init__(
        self, index: int, seed: int, samples: int, dtype: torch.dtype, device: str = "cpu"
    ) -> None:
        rng = random.Random(seed)
        self.device = torch.device(device)
        self.rng, self.seed, self.index, self.dtype = rng, seed, index, dtype
        inputs = [[rng.randint(1, 5)]] + ([[rng.randint(1, 3)]] if rng.random() < 0.3 else [])
        if rng.random() < 0.15:  # an image input
            inputs = [[rng.randint(1, 2), rng.randint(1, 5), rng.randint(1, 5)]]
        self.spec = draw_spec(rng, inputs)
        net = build_net(self.spec)
        extreme = 0.15 if dtype == torch.float64 else 0.0
        randomize(net, rng, seed, extreme)
        self.net, self.net64 = as_dtype(net, dtype)
        self.net.to(self.device)  # bounded there; sampling and references stay on the CPU
        self.shapes = [tuple(s) for s in self.spec["inputs"]]
        n_boxes = rng.randint(2, 4)
        self.lows, self.highs, self.labels = draw_boxes(rng, seed, self.shapes, n_boxes, dtype)
        m = max(4, samples // n_boxes)
        gen = torch.Generator().manual_seed(seed + 1)
        pts = corner_and_uniform(self.lows, self.highs, m - m // 3, gen)
        pgd = pgd_points(self.net64, self.lows, self.highs, m // 3, gen)
        self.points = [torch.cat([a, b], dim=1) for a, b in zip(pts, pgd)]  # [B, m, *shape]
        self.m = self.points[0].shape[1]
        flat = [p.reshape(n_boxes * self.m, *p.shape[2:]) for p in self.points]
        self.ld_inputs = [LD.cast(to_numpy(p)) for p in flat]
        self.ref = self.net64.ref(self.ld_inputs, LD).reshape(n_boxes, self.m, -1)
        self.n_out = self.ref.shape[2]
        self.mp_cache: dict[tuple[int, int], tuple[np.ndarray, list[np.ndarray]]] = {}

    @property
    def n_samples(self) -> int:
        return self.ref.shape[0] * self.m

    def mp_value(self, b: int, s: int, j: int, rows: InputRows | None, report: Report) -> Any:
        """256-bit reference of output (or row) j at sample s of box b; None when the
        per-network budget of 256-bit evaluations is spent."""
        if (b, s) not in self.mp_cache:
            if len(self.mp_cache) >= MP_PER_NETWORK:
                return None
            report.mp_checks += 1
            xs = [MP.cast(to_numpy(p[b, s : s + 1])) for p in self.points]
            self.mp_cache[(b, s)] = (self.net64.ref(xs, MP), xs)
        out, xs = self.mp_cache[(b, s)]
        return out[0, j] if rows is None else rows_reference(rows, out, xs, MP)[0, j]

    def confirm(
        self, b: int, s: int, j: int, rows: InputRows | None, upper: bool, bound: float,
        ld_value: float, report: Report,
    ) -> tuple[float, float, str] | None:  # fmt: skip
        """(absolute, relative, by) when the suspect is a real violation, else None."""
        with mpmath.workprec(MP_PREC):
            value = self.mp_value(b, s, j, rows, report)
            if value is not None:
                excess = value - bound if upper else bound - value
                if excess <= MP_SLACK * (1 + abs(bound)):
                    return None
                return float(excess), float(excess / max(abs(value), 1e-300)), "mpmath-256"
        excess = ld_value - bound if upper else bound - ld_value
        if not excess > LD_CERTAIN * (1 + abs(bound) + abs(ld_value)):
            return None
        return excess, excess / max(abs(ld_value), 1e-300), "longdouble"

    def run(self, run: dict, report: Report, out: Path | None) -> None:
        """Bound the boxes with one method/options and attack the bounds."""
        lows, highs = (tuple(t.to(self.device) for t in ts) for ts in (self.lows, self.highs))
        lo, hi = (lows[0], highs[0]) if len(lows) == 1 else (lows, highs)
        rows = None
        if run["input_rows"]:
            rows = make_rows(self.rng, self.seed + 7, self.n_out, self.shapes, self.dtype)
            rows = InputRows(rows.index.to(self.device),
                             tuple(None if w is None else w.to(self.device) for w in rows.weights))  # fmt: skip
        where = f"{run['method']} {json.dumps(run['options'], sort_keys=True)}"
        where += " +input_rows" if rows is not None else ""
        report.bound_runs += 1
        try:
            res = compute_bounds(self.net, lo, hi, run["method"], input_rows=rows, **run["options"])
        except Exception as err:  # a crash is a finding too: keep fuzzing, list it
            if is_refusal(err):
                report.refused[_short(err)] += 1
                return
            path = save(out, f"net{self.index:05d}_run{report.bound_runs:06d}_crash",
                        self.payload(run, rows, 0))  # fmt: skip
            note_crash(report, f"network {self.index} {where}", err, path)
            return
        flat = [LD.cast(to_numpy(t).reshape(t.shape[0], -1)) for t in res]
        targets = [Target("bound", flat[0], flat[1], self.ref)]
        if rows is not None:
            rref = rows_reference(rows, self.ref.reshape(-1, self.n_out), self.ld_inputs, LD)
            targets.append(Target("row", flat[2], flat[3], rref.reshape(len(flat[2]), self.m, -1)))
        for t in targets:
            if np.isnan(t.lb).any() or np.isnan(t.ub).any():
                self.record(report, out, t.kind, where, math.inf, math.inf, "nan bound",
                            run, rows, 0, 0, 0, "nan")  # fmt: skip
                continue
            for upper in (True, False):
                bound = t.ub if upper else t.lb
                excess = (t.ref - bound[:, None]) if upper else (bound[:, None] - t.ref)
                excess = np.where(np.isnan(excess), -np.inf, excess)
                n_bad = int((excess > 0).sum())
                if n_bad == 0:
                    continue
                report.suspects += n_bad
                b, s, j = (int(i) for i in np.unravel_index(int(np.argmax(excess)), excess.shape))
                found = self.confirm(b, s, j, rows if t.kind == "row" else None, upper,
                                     float(bound[b, j]), float(t.ref[b, s, j]), report)  # fmt: skip
                if found is not None:
                    side = "upper" if upper else "lower"
                    self.record(report, out, t.kind, where, *found, run, rows, b, s, j, side)

    def payload(self, run: dict, rows: InputRows | None, box: int) -> dict:
        """What a reproduction needs: spec, weights, boxes, method, options."""
        return {
            "what": "network", "spec": self.spec, "state_dict": cpu_state(self.net),
            "dtype": str(self.dtype), "lower": self.lows, "upper": self.highs, "box": box,
            "method": run["method"], "options": run["options"], "input_rows": rows,
        }  # fmt: skip

    def record(
        self, report: Report, out: Path | None, kind: str, where: str, a: float, r: float,
        by: str, run: dict, rows: InputRows | None, b: int, s: int, j: int, side: str,
    ) -> None:  # fmt: skip
        """Keep a confirmed violation and write its reproduction."""
        tags = [*net_tags(self.spec), self.labels[b], str(self.dtype).replace("torch.", "")]
        name = f"net{self.index:05d}_run{report.bound_runs:06d}_{kind}_{side}"
        payload = self.payload(run, rows, b)
        payload.update(point=[p[b, s] for p in self.points], output=j, side=side, kind=kind,
                       absolute=a, relative=r)  # fmt: skip
        report.violations.append(Violation(kind, where, a, r, by, tags, save(out, name, payload)))


def fuzz_network(
    index: int, seed: int, samples: int, dtype: torch.dtype, report: Report, out: Path | None,
    device: str = "cpu",
) -> None:  # fmt: skip
    """One random network: every method with its default options, then four random runs
    (random method and options)."""
    case = NetworkCase(index, seed, samples, dtype, device)
    report.networks += 1
    report.network_samples += case.n_samples
    runs = [{"method": m, "options": {"alpha_iterations": 3} if m == "alpha-crown" else {},
             "input_rows": False} for m in METHODS]  # fmt: skip
    runs += [draw_run(case.rng, None, dtype) for _ in range(4)]
    for run in runs:
        case.run(run, report, out)


# ---- closed loops ----------------------------------------------------------------------------
def carla_reference_dir() -> Path | None:
    """The authors' CARLA files, if present (SPVT_REFERENCE_DIR or ../shared/reference)."""
    env = os.environ.get("SPVT_REFERENCE_DIR")
    path = Path(env) if env else REPO_ROOT.parent / "shared" / "reference" / "spvt_carla"
    return path if (path / "carla_states.pt").is_file() else None


def task_names() -> list[str]:
    names = ["taxi", "lane", "minicity", "drone"]
    return [*names, "carla_ref"] if carla_reference_dir() is not None else names


def make_task(name: str) -> Task:
    """The task with its default parameters (carla_ref from the authors' files)."""
    from spvt_rl.tasks import make_task as project_make_task

    cfg: dict[str, Any] = {"name": name}
    if name == "carla_ref":
        cfg["params"] = {"reference_dir": str(carla_reference_dir())}
    if name == "minicity":
        cfg["params"] = {"condition_pad": 2}
    return project_make_task(cfg)


def ld_condition(task: Task, s: np.ndarray, B: Backend = LD) -> np.ndarray:
    """The generator condition of extended-precision states (a port of `task.condition`)."""
    name = task.name
    if name == "drone":
        half = s[:, 3:6] * 0.5
        (cr, cp, cy), (sr, sp, sy) = B.cos(half).T, B.sin(half).T
        q = [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
             cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]  # fmt: skip
        return np.concatenate([s[:, 0:3], np.stack(q, axis=1)], axis=1)
    if name == "carla_ref":
        return s[:, :2]
    pad = getattr(task, "condition_pad", 0)
    return np.concatenate([s, s[:, :pad] * 0], axis=1) if pad else s


def ld_step(task: Task, s: np.ndarray, a: np.ndarray, B: Backend = LD) -> np.ndarray:
    """The next state in extended precision (ports of the bicycle and quadrotor steps, with
    the constants the Python code computes)."""
    dyn = task.dynamics
    if task.name != "drone":
        phi = a[:, 0] * task.max_steer
        psi = s[:, 1] + dyn.turn_gain * B.tan(phi)
        d = s[:, 0] + (dyn.speed * dyn.dt) * B.sin(s[:, 1])
        return np.concatenate([np.stack([d, psi], axis=1), s[:, 2:]], axis=1)
    low, high = B.cast(to_numpy(task.action_low)), B.cast(to_numpy(task.action_high))
    u = low + (a + 1.0) * 0.5 * (high - low)
    phi, theta, psi = s[:, 3], s[:, 4], s[:, 5]
    cphi, sphi, cth, sth = B.cos(phi), B.sin(phi), B.cos(theta), B.sin(theta)
    cpsi, spsi = B.cos(psi), B.sin(psi)
    direction = [cpsi * sth * cphi + spsi * sphi, spsi * sth * cphi - cpsi * sphi, cth * cphi]
    acc = [d_ * (u[:, 0] / dyn.mass) for d_ in direction]
    acc[2] = acc[2] - dyn.gravity
    p, q, r = s[:, 9], s[:, 10], s[:, 11]
    cx, cy, cz = dyn._gyro
    inv = [1.0 / i for i in dyn.inertia]
    omega_dot = [u[:, 1] * inv[0] + cx * q * r, u[:, 2] * inv[1] + cy * p * r,
                 u[:, 3] * inv[2] + cz * p * q]  # fmt: skip
    ar = q * sphi + r * cphi
    rates = [p + ar * B.tan(theta), q * cphi - r * sphi, ar / cth]
    deriv = np.stack([s[:, 6], s[:, 7], s[:, 8], *rates, *acc, *omega_dot], axis=1)
    return s + dyn.dt * deriv


def ld_rollout(
    task: Task, gen: nn.Module, ctrl: nn.Module, s0: np.ndarray, zs: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Extended-precision closed loop: states [K+1, N, n] and outputs [K, N, a]."""
    states, actions, s = [s0], [], s0
    with np.errstate(all="ignore"):
        for z in zs:
            image = reference(gen, [z, ld_condition(task, s)], LD)
            a = reference(ctrl, [image.reshape(len(z), *task.image_shape)], LD)
            s = ld_step(task, s, a)
            states.append(s)
            actions.append(a)
    return np.stack(states), np.stack(actions)


def state_scale(task: Task) -> Tensor:
    """A typical half width per state variable (initial box radii are fractions of it)."""
    if task.name == "drone":
        return task.initial_half_width.double()
    scale = torch.zeros(task.state_dim, dtype=torch.float64)
    scale[0], scale[1] = 0.1 * task.beta, 0.05
    return scale


def draw_models(rng: random.Random, task: Task) -> tuple[dict, dict]:
    """Generator and controller specs for `task`: random spec networks, or (30%, tasks with
    small images) the project's AdditiveLatentGenerator and MLPController, which reach fuses
    into one chain when the scene has no output Tanh and the controller no BatchNorm."""
    image = list(task.image_shape)
    if rng.random() < 0.3 and math.prod(image) <= 512:
        hidden = [rng.randint(3, 8)] * rng.randint(1, 2)
        scale = [rng.choice([1.0, 100.0, 57.29577951308232]) for _ in range(task.condition_dim)]
        gen = {"project": "additive", "kwargs": {
            "latent_dim": task.latent_dim, "condition_dim": task.condition_dim,
            "image_shape": image, "hidden": hidden, "condition_scale": scale,
            "scene_activation": rng.choice(["none", "none", "tanh"])}}  # fmt: skip
        ctrl = {"project": "mlp", "kwargs": {
            "image_shape": image, "action_dim": task.action_dim,
            "hidden": [rng.randint(2, 8)] * rng.randint(1, 2), "batchnorm": rng.random() < 0.3}}  # fmt: skip
        return gen, ctrl
    gen_spec = draw_spec(rng, [[task.latent_dim], [task.condition_dim]], math.prod(image),
                         rng.randint(1, 3), final="tanh" if rng.random() < 0.7 else None)  # fmt: skip
    gen_spec["body"].append({"kind": "view", "shape": image})
    bounded = rng.random() < 0.85
    ctrl_spec = draw_spec(rng, [image], task.action_dim, rng.randint(1, 3),
                          final="tanh" if bounded else None)  # fmt: skip
    if math.prod(image) > 512:  # the drone's 64x64 images: a dense layer first keeps CROWN cheap
        width = rng.randint(2, 8)
        ctrl_spec = draw_spec(rng, [[width]], task.action_dim, rng.randint(1, 3),
                              final="tanh" if bounded else None)  # fmt: skip
        ctrl_spec.update(inputs=[image], pre=[[]])
        ctrl_spec["body"][:0] = [{"kind": "view"}, {"kind": "linear", "in": math.prod(image),
                                                     "out": width}]  # fmt: skip
    if not bounded and rng.random() < 0.7:
        ctrl_spec["body"].append({"kind": "lit", "ops": [["mul", rng.choice([3.0, 5.0])]]})
    return gen_spec, ctrl_spec


def draw_loop(rng: random.Random, seed: int, task: Task, dtype: torch.dtype) -> dict:
    """Random generator/controller specs, initial boxes and reach settings for `task`."""
    gen_spec, ctrl_spec = draw_models(rng, task)
    gen = torch.Generator().manual_seed(seed)
    B = rng.randint(3, 6)
    centre = task.sample_initial_states(B, gen).double()
    radius = state_scale(task) * rng.choice([0.0, 1e-9, 1e-4, 1e-2, 0.1])
    radius = radius * torch.rand(B, task.state_dim, generator=gen, dtype=torch.float64)
    radius[: B // 3] = 0.0  # some point states in every loop
    split = None
    if rng.random() < 0.3:
        split = [None] * task.state_dim
        split[0], split[1] = (
            float(radius[:, 0].max()) / 2 or None,
            float(radius[:, 1].max()) / 2 or None,
        )
    opts: dict[str, Any] = {}
    method = rng.choice(METHODS)
    if method != "ibp":
        opts["intersect_intermediate"] = rng.random() < 0.5
    if method == "alpha-crown":
        opts["alpha_iterations"] = 2
    stops = random.Random(seed + 7)  # its own stream: the draws above stay as they were
    if split is None and stops.random() < 0.3:
        opts["stop_when_saturated"] = True  # counts from the dynamics-only reach once saturated
    if stops.random() < 0.3:
        opts["stop_when_decided"] = True
    return {
        "gen_spec": gen_spec, "ctrl_spec": ctrl_spec, "lo": (centre - radius).to(dtype),
        "hi": (centre + radius).to(dtype), "K": rng.randint(2, 5 if task.name == "drone" else 8),
        "method": method, "coupled": rng.random() < 0.6, "split_widths": split,
        "max_pieces": rng.choice([2, 4, 8]), "options": opts,
    }  # fmt: skip


def loop_samples(
    task: Task, lo: Tensor, hi: Tensor, K: int, m: int, gen: torch.Generator
) -> tuple[Tensor, list[Tensor]]:
    """m initial states per box (corners, uniform) and latent sequences (half corners)."""
    B, n = lo.shape
    u = torch.rand(B, m, n, generator=gen, dtype=torch.float64)
    u[:, : m // 3] = u[:, : m // 3].round()
    s0 = box_points(lo.double().unsqueeze(1), hi.double().unsqueeze(1), u).reshape(B * m, n)
    zs = []
    for _ in range(K):
        z = task.sample_latent(B * m, gen, dtype=torch.float64)
        corner = torch.rand(B * m, 1, generator=gen) < 0.5
        zs.append(torch.where(corner, torch.sign(z) * task.latent_bound, z))
    return s0, zs


def fuzz_loop(
    index: int, seed: int, dtype: torch.dtype, report: Report, out: Path | None, m: int = 16,
    device: str = "cpu",
) -> None:  # fmt: skip
    """One random closed loop: reach, then containment and falsification attacks."""
    from spvt_rl.verify.reach import reach

    rng = random.Random(seed)
    task = make_task(rng.choice(task_names()))
    loop = draw_loop(rng, seed, task, dtype)
    nets = []
    for key in ("gen_spec", "ctrl_spec"):
        net = build_model(loop[key])
        randomize(net, rng, seed + len(nets), 0.0)
        nets.append(as_dtype(net, dtype))
    (gen, gen64), (ctrl, ctrl64) = nets
    report.loops += 1
    report.reach_runs += 1
    where = (f"{task.name} {loop['method']} coupled={loop['coupled']} "
             f"split={loop['split_widths']} {loop['options']}")  # fmt: skip
    try:
        dev = torch.device(device)
        res = reach(gen.to(dev), ctrl.to(dev), task, loop["lo"].to(dev), loop["hi"].to(dev),
                    loop["K"], loop["method"],
                    coupled=loop["coupled"], split_widths=loop["split_widths"],
                    max_pieces=loop["max_pieces"], **loop["options"])  # fmt: skip
    except Exception as err:
        if is_refusal(err):
            report.refused[_short(err)] += 1
            return
        path = save(out, f"loop{index:05d}_crash",
                    {"what": "loop", "task": task.name, "loop": loop, "gen_state": cpu_state(gen),
                     "ctrl_state": cpu_state(ctrl), "dtype": str(dtype), "crash": _short(err)})  # fmt: skip
        note_crash(report, f"loop {index} {where}", err, path)
        return
    res = dataclasses.replace(res, **{f.name: getattr(res, f.name).cpu()
                                      for f in dataclasses.fields(res) if f.name != "pieces"})  # fmt: skip
    if res.pieces is not None:
        res.pieces = [tuple(t.cpu() for t in step) for step in res.pieces]
    g = torch.Generator().manual_seed(seed + 3)
    s0, zs = loop_samples(task, loop["lo"], loop["hi"], loop["K"], m, g)
    states, actions = ld_rollout(task, gen64, ctrl64, LD.cast(to_numpy(s0)),
                                 [LD.cast(to_numpy(z)) for z in zs])  # fmt: skip
    report.loop_trajectories += s0.shape[0]
    report.loop_states += states.shape[0] * states.shape[1]
    B = loop["lo"].shape[0]
    context = {"task": task.name, "loop": loop, "gen_state": cpu_state(gen),
               "ctrl_state": cpu_state(ctrl), "dtype": str(dtype), "s0": s0, "zs": zs}  # fmt: skip
    found = containment(res, states, actions, B, m)
    found += piece_containment(res, states, B, m)
    found += sampled_safety(task, res, states, B, m)
    found += falsified(task, res, gen64, ctrl64, loop, seed)
    tags = [task.name, loop["method"], f"coupled={loop['coupled']}",
            "split" if loop["split_widths"] else "nosplit", str(dtype).replace("torch.", "")]  # fmt: skip
    if "project" in loop["gen_spec"]:
        tags.append(
            f"project-models(scene_activation={loop['gen_spec']['kwargs']['scene_activation']})"
        )
    elif loop["ctrl_spec"]["body"][-1].get("fn") != "tanh":
        tags.append("unbounded-controller")
    if "project" not in loop["gen_spec"]:
        tags += sorted({*net_tags(loop["gen_spec"]), *net_tags(loop["ctrl_spec"])} & {"lit"})
    for kind, a, r, detail in found:
        path = save(out, f"loop{index:05d}_{kind}", {"what": "loop", **context, "detail": detail})
        report.violations.append(Violation(kind, where, a, r, "longdouble", tags, path))


def containment(res: ReachResult, states: np.ndarray, actions: np.ndarray, B: int, m: int) -> list:
    """The worst state and action outside its step's box (strict), if any."""
    found = []
    for kind, values, lo, hi, mask in (
        ("state", states, res.lower, res.upper, res.propagated),
        ("action", actions, res.action_lower, res.action_upper, res.propagated[1:]),
    ):
        if values.shape[0] == 0:
            continue
        v = values.reshape(values.shape[0], B, m, -1)
        lo_, hi_ = (LD.cast(to_numpy(t))[:, :, None] for t in (lo, hi))
        keep = to_numpy(mask.double()).astype(bool)[:, :, None, None]
        with np.errstate(invalid="ignore"):
            excess = np.maximum(v - hi_, lo_ - v)
        excess = np.where(keep & np.isfinite(excess), excess, -np.inf)
        if (excess > 0).any():
            t, b, i, j = np.unravel_index(int(np.argmax(excess)), excess.shape)
            a = float(excess[t, b, i, j])
            detail = {"kind": kind, "step": int(t), "box": int(b), "sample": int(i), "coord": int(j),
                      "value": float(v[t, b, i, j]), "box_lo": float(lo[t, b, j]),
                      "box_hi": float(hi[t, b, j])}  # fmt: skip
            found.append((kind, a, a / max(abs(float(v[t, b, i, j])), 1e-300), detail))
    return found


def piece_containment(res: ReachResult, states: np.ndarray, B: int, m: int) -> list:
    """With splitting: the worst sampled state outside every piece of its box's union (the
    excess is the smallest over the pieces of the largest coordinate excess), if any."""
    if res.pieces is None:
        return []
    v = states.reshape(states.shape[0], B, m, -1)
    for t, (p_lo, p_hi, owner) in enumerate(res.pieces):
        lo_, hi_, own = LD.cast(to_numpy(p_lo)), LD.cast(to_numpy(p_hi)), to_numpy(owner)
        for b in np.unique(own):
            mine = own == b
            x = v[t, int(b)][:, None, :]  # [m, 1, n] against the pieces [P, n]
            with np.errstate(invalid="ignore"):
                excess = np.maximum(x - hi_[mine][None], lo_[mine][None] - x).max(axis=2)
            outside = excess.min(axis=1)
            if np.isfinite(outside).any() and (np.nan_to_num(outside, nan=-np.inf) > 0).any():
                i = int(np.nanargmax(outside))
                a = float(outside[i])
                detail = {"kind": "piece", "step": t, "box": int(b), "sample": i,
                          "value": [float(c) for c in v[t, int(b), i]], "pieces": int(mine.sum())}  # fmt: skip
                return [("state", a, a / max(float(np.abs(v[t, int(b), i]).max()), 1e-300), detail)]
    return []


def first_unsafe(task: Task, states: np.ndarray) -> Tensor:
    """First unsafe step of each trajectory (states [K+1, N, n]), -1 when safe throughout."""
    safe = torch.stack([task.is_safe(torch.from_numpy(s.astype(np.float64))) for s in states])
    unsafe = ~safe
    first = torch.where(unsafe.any(0), unsafe.double().argmax(0), -1)
    return first.long()


def sampled_safety(task: Task, res: ReachResult, states: np.ndarray, B: int, m: int) -> list:
    """Sampled trajectories unsafe within the horizon their box was verified for."""
    first = first_unsafe(task, states).view(B, m)
    verified = res.verified_steps.view(B, 1)
    clash = (first >= 0) & (first <= verified)
    if not bool(clash.any()):
        return []
    b, i = (int(x) for x in clash.nonzero()[0])
    return [("safety", math.inf, math.inf, {"box": b, "sample": i, "unsafe_at": int(first[b, i]),
                                            "verified": int(res.verified_steps[b])})]  # fmt: skip


def falsified(
    task: Task, res: ReachResult, gen64: nn.Module, ctrl64: nn.Module, loop: dict, seed: int
) -> list:
    """The project's falsifier (PGD on latent sequences) from each box centre; each witness
    is replayed in extended precision before it counts against a verified box."""
    from spvt_rl.verify.falsify import FalsifySettings, falsify

    centre = ((loop["lo"].double() + loop["hi"].double()) / 2).clamp(
        loop["lo"].double(), loop["hi"].double()
    )
    fal = falsify(
        gen64, ctrl64, task, centre, loop["K"], FalsifySettings(samples=4, pgd_steps=4), seed=seed
    )
    clash = (fal.first_unsafe >= 0) & (fal.first_unsafe <= res.verified_steps)
    found = []
    for b in clash.nonzero(as_tuple=True)[0].tolist():
        zs = [LD.cast(to_numpy(fal.witnesses[t, b : b + 1])) for t in range(loop["K"])]
        states, _ = ld_rollout(task, gen64, ctrl64, LD.cast(to_numpy(centre[b : b + 1])), zs)
        u = int(first_unsafe(task, states)[0])
        if 0 <= u <= int(res.verified_steps[b]):
            found.append(("safety", math.inf, math.inf,
                          {"box": b, "falsifier": True, "unsafe_at": u,
                           "verified": int(res.verified_steps[b])}))  # fmt: skip
    return found


# ---- driver ----------------------------------------------------------------------------------
def fuzz(
    seed: int,
    networks: int,
    loops: int,
    samples: int,
    dtype: torch.dtype = torch.float64,
    out: Path | None = None,
    minutes: float | None = None,
    progress: bool = False,
    device: str = "cpu",
) -> Report:
    """Fuzz `networks` random networks then `loops` closed loops (fewer when `minutes` runs
    out: networks get the first three quarters of the time)."""
    torch.set_num_threads(1)
    report, start = Report(), time.monotonic()
    limit = math.inf if minutes is None else 60.0 * minutes
    net_limit = limit * (0.75 if loops else 1.0)
    bar = _bar(networks, "networks", progress)
    for i in range(networks):
        if time.monotonic() - start > net_limit:
            break
        fuzz_network(i, seed * 1_000_003 + i, samples, dtype, report, out, device)
        _tick(bar, report)
    bar = _bar(loops, "closed loops", progress)
    for i in range(loops):
        if time.monotonic() - start > limit:
            break
        fuzz_loop(i, seed * 1_000_003 + 500_000 + i, dtype, report, out, device=device)
        _tick(bar, report)
    return report


def _bar(total: int, desc: str, progress: bool) -> Any:
    if not progress or total == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, dynamic_ncols=True)


def _tick(bar: Any, report: Report) -> None:
    if bar is not None:
        bar.update(1)
        bar.set_postfix(samples=report.samples, violations=len(report.violations))


LOOP_KINDS = ("state", "action", "safety")


def finding_class(v: Violation) -> str:
    """A coarse class of a violation for the summary: what it is, how big, which features
    (literals in the forward, tanh/sigmoid on a box narrower than 1e-8, the dtype)."""
    dtype = "float32" if "float32" in v.tags else "float64"
    if v.kind in LOOP_KINDS:
        return f"closed-loop {v.kind} {' '.join(t for t in v.tags if t != dtype)} {dtype}"
    level = "rounding-level (rel <= 1e-13)" if v.relative <= 1e-13 else "gross (rel > 1e-13)"
    width = next((float(t.split("w=")[1]) for t in v.tags if "w=" in t), math.inf)
    feats = ["literals"] if "lit" in v.tags else []
    if {"tanh", "sigmoid"} & set(v.tags) and width < 1e-8:
        feats.append("tanh/sigmoid on a box < 1e-8 wide")
    return f"{v.kind} {level} {dtype} {' + '.join(feats) or 'no literal, no narrow s-shape'}"


def summary(report: Report, seconds: float) -> str:
    """The printed figures of a run."""
    lines = [
        f"networks {report.networks} ({report.bound_runs} bound runs), closed loops "
        f"{report.loops} ({report.reach_runs} reach runs), {seconds:.0f} s",
        f"attacked samples {report.samples:,}: {report.network_samples:,} network points + "
        f"{report.loop_trajectories:,} closed-loop trajectories ({report.loop_states:,} states)",
        f"suspects (extended precision) {report.suspects}, 256-bit checks {report.mp_checks}, "
        f"violations {len(report.violations)}, crashes {len(report.errors)}, "
        f"refused runs {sum(report.refused.values())}",
    ]
    worst, worst_abs = report.worst(), report.worst_absolute()
    if worst is None:
        lines.append("worst violation: none (absolute 0, relative 0)")
    else:
        lines.append(f"worst relative violation {worst.relative:.3g} (absolute {worst.absolute:.3g}):"
                     f" {worst.kind} {worst.where} {worst.tags} {worst.repro}")  # fmt: skip
        lines.append(f"worst absolute violation {worst_abs.absolute:.3g} (relative "
                     f"{worst_abs.relative:.3g}): {worst_abs.kind} {worst_abs.where} {worst_abs.repro}")  # fmt: skip
    groups: dict[str, list[Violation]] = {}
    for v in report.violations:
        groups.setdefault(finding_class(v), []).append(v)
    for key, vs in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        top = max(vs, key=lambda v: v.relative)
        methods = sorted({v.where.split(" ")[1 if v.kind in LOOP_KINDS else 0] for v in vs})
        lines.append(f"  {len(vs):5d} x {key}: worst rel {top.relative:.3g} abs {top.absolute:.3g}"
                     f" [{top.confirmed_by}] methods {','.join(methods)}; e.g. {top.repro}")  # fmt: skip
    for msg, n in report.refused.most_common(10):
        lines.append(f"  refused x{n}: {msg}")
    for kind, es in report.crash_kinds.items():
        lines.append(f"  {len(es):5d} x CRASH {kind}; e.g. {es[0]}")
    return "\n".join(lines)


def replay_loop(p: dict) -> None:
    """Rerun a closed-loop reproduction: reach, the extended-precision rollouts, the box."""
    from spvt_rl.verify.reach import reach

    dtype = getattr(torch, p["dtype"].replace("torch.", ""))
    task, loop, nets = make_task(p["task"]), p["loop"], []
    for key in ("gen", "ctrl"):
        net = build_model(loop[f"{key}_spec"]).to(dtype).eval()
        net.load_state_dict(p[f"{key}_state"])
        nets.append(net)
    res = reach(*nets, task, loop["lo"], loop["hi"], loop["K"], loop["method"],
                coupled=loop["coupled"], split_widths=loop["split_widths"],
                max_pieces=loop["max_pieces"], **loop["options"])  # fmt: skip
    exact = [as_dtype(n, dtype)[1] for n in nets]
    zs = [LD.cast(to_numpy(z)) for z in p["zs"]]
    states, actions = ld_rollout(task, *exact, LD.cast(to_numpy(p["s0"])), zs)
    d = p["detail"]
    print(f"{p['task']} {loop['method']} coupled={loop['coupled']} K={loop['K']}: {d}")
    if "coord" in d:
        m = states.shape[1] // loop["lo"].shape[0]
        values = states if d["kind"] == "state" else actions
        v = values[d["step"], d["box"] * m + d["sample"], d["coord"]]
        lo, hi = (
            (res.lower, res.upper) if values is states else (res.action_lower, res.action_upper)
        )
        print(f"value {v!r} box [{float(lo[d['step'], d['box'], d['coord']])!r}, "
              f"{float(hi[d['step'], d['box'], d['coord']])!r}] (verified {res.verified_steps})")  # fmt: skip


def replay(path: Path) -> None:
    """Rerun a reproduction: a network's bound against the 256-bit reference, or a loop."""
    p = torch.load(path, map_location="cpu", weights_only=False)
    if p["what"] != "network":
        replay_loop(p)
        return
    dtype = getattr(torch, p["dtype"].replace("torch.", ""))
    net = build_net(p["spec"]).to(dtype).eval()
    net.load_state_dict(p["state_dict"])
    lo = p["lower"][0] if len(p["lower"]) == 1 else tuple(p["lower"])
    hi = p["upper"][0] if len(p["upper"]) == 1 else tuple(p["upper"])
    res = compute_bounds(net, lo, hi, p["method"], input_rows=p["input_rows"], **p["options"])
    b, j, k = p["box"], p["output"], (0 if p["kind"] == "bound" else 2)
    bound = res[k + (1 if p["side"] == "upper" else 0)].detach().reshape(res[k].shape[0], -1)[b, j]
    exact = build_net(p["spec"])
    exact.load_state_dict(net.state_dict())
    with mpmath.workprec(MP_PREC):
        xs = [MP.cast(to_numpy(x[None])) for x in p["point"]]
        out = exact.ref(xs, MP)
        value = (
            out[0, j]
            if p["kind"] == "bound"
            else rows_reference(p["input_rows"], out, xs, MP)[0, j]
        )
        print(f"{p['method']} {p['options']} box {b} output {j} {p['side']} bound "
              f"{float(bound)!r}; reference {mpmath.nstr(value, 25)}; excess "
              f"{mpmath.nstr(abs(value - mpmath.mpf(float(bound))), 6)}")  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--networks", type=int, default=100)
    parser.add_argument("--loops", type=int, default=20)
    parser.add_argument("--samples", type=int, default=2000, help="attacked points per network")
    parser.add_argument("--out", type=Path, default=Path("outputs/fuzz_soundness"))
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--minutes", type=float, default=None, help="time limit")
    parser.add_argument("--device", default="cpu", help="where the bounds are computed")
    parser.add_argument("--replay", type=Path, default=None, help="rerun a reproduction")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.replay is not None:
        replay(args.replay)
        return 0
    start = time.monotonic()
    report = fuzz(args.seed, args.networks, args.loops, args.samples,
                  getattr(torch, args.dtype), args.out, args.minutes, progress=True,
                  device=args.device)  # fmt: skip
    print(summary(report, time.monotonic() - start))
    return 1 if report.violations or report.errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
