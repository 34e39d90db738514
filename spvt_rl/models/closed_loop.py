"""The perception-control composition that verification bounds in one pass.

`PerceptionController(g, c)` is controller(generator(z, condition)) as written. For the pair
`AdditiveLatentGenerator(scene_activation="none")` + `MLPController` (no BatchNorm) that graph
is a branch-and-add (scene MLP of the condition + W z), which the bound engine's fast
dense-chain pass cannot take. `FusedPerceptionController` is the same function written as a
pure chain  x = cat(z, condition * scale) -> [Linear ReLU]* -> Linear -> Tanh:

* the latent is carried through the scene's ReLU layers as u = z + C next to constant
  neurons v = C (one per latent) and e = 1, with C = 2 b rounded up to a power of two, so
  u >= C - b > 0 for z in [-b, b]^m: ReLU is the identity on u, v and e;
* the pixel layer computes r_i = S_i h + b_S,i + W_i u - W_i v + C_i e = p_i + C_i (p the
  generator's image) next to P constant neurons t_i = C_i, and takes a ReLU: the identity on
  r_i wherever p_i >= -C_i (the offsets C_i = `pixel_offset`, powers of two), and on t always;
* the controller's first layer takes [W1, -W1] on [r, t]: W1 r - W1 t + b1 = W1 p + b1.

Exactness: every fused weight and bias is a copy of an original one, its negation, a zero,
an identity entry or a power of two, and every compensation is a separate term (W u and
-W v, W1 r and -W1 t pair up entry by entry), so no construction step rounds and in real
arithmetic the fused chain equals controller(generator(z, condition)) exactly wherever both
ReLU preconditions hold: z >= -C and p_i >= -C_i over the box. The first holds on the task's
latent box by the choice of C; the second must be checked per box (`FusedPerceptionController
.holds` on a sound lower bound of the generator's image, e.g. IBP's; `spvt_rl.verify.fusion`
does it, and bounds failing rows with the plain composition). CROWN treats the stable carried
neurons exactly, so the fused bound is the generic-pass bound up to rounding, from the fast
pass. The offsets C_i are a buffer that `fit_pixel_offsets` sets per batch from that lower
bound (about twice the most negative pixel, at least 1/4): larger offsets only cost rounding
budget (the C_i |W1| terms; `spvt_rl.verify.fusion` runs float32 boxes in float64 for that
reason). The weights are assembled in `forward` from the live parameters with
differentiable ops, so the bound engine (which re-reads the traced module's values on every
call) sees training updates and gradients reach the controller's parameters.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import AdditiveLatentGenerator

#: default pixel offset C_i (before `fit_pixel_offsets`): equal where every pixel >= -C_i
DEFAULT_PIXEL_OFFSET = 64.0
#: `fit_pixel_offsets`: the smallest offset, and the largest (beyond it a box falls back)
MIN_PIXEL_OFFSET = 0.25
MAX_PIXEL_OFFSET = 2.0**64


class PerceptionController(nn.Module):
    """controller(generator(z, condition)): a two-input module for `compute_bounds`."""

    def __init__(self, generator: nn.Module, controller: nn.Module) -> None:
        super().__init__()
        self.generator = generator
        self.controller = controller

    def forward(self, z: Tensor, condition: Tensor) -> Tensor:
        return self.controller(self.generator(z, condition))


def power_of_two_at_least(x: float) -> float:
    """The smallest power of two >= x (x > 0), found without rounding (frexp)."""
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"expected a positive finite number, got {x}")
    mantissa, exponent = math.frexp(x)  # x = mantissa * 2**exponent, 0.5 <= mantissa < 1
    return math.ldexp(1.0, exponent - 1) if mantissa == 0.5 else math.ldexp(1.0, exponent)


def powers_of_two_at_least(x: Tensor) -> Tensor:
    """Elementwise smallest power of two >= x (x > 0 finite), without rounding (frexp)."""
    mantissa, exponent = torch.frexp(x)
    exponent = torch.where(mantissa == 0.5, exponent - 1, exponent)
    return torch.ldexp(torch.ones_like(x), exponent)


def _linear_relu_layers(seq: nn.Sequential, final: type[nn.Module] | None) -> list[int] | None:
    """Indices of the Linear layers of Linear (ReLU Linear)* [final], or None for another
    layout (exact types only: a subclass could compute something else)."""
    mods = list(seq)
    if final is not None:
        if not mods or type(mods[-1]) is not final:
            return None
        mods = mods[:-1]
    if len(mods) % 2 != 1:
        return None
    for k, m in enumerate(mods):
        if type(m) is not (nn.Linear if k % 2 == 0 else nn.ReLU):
            return None
    return list(range(0, len(mods), 2))


def fusion_refusal(generator: nn.Module, controller: nn.Module) -> str | None:
    """Why the pair cannot be fused (None when it can)."""
    if type(generator) is not AdditiveLatentGenerator:
        return f"the generator is a {type(generator).__name__}, not an AdditiveLatentGenerator"
    if generator.scene_activation != "none":
        return f"the generator's scene_activation is {generator.scene_activation!r}, not 'none'"
    if type(controller) is not MLPController:
        return f"the controller is a {type(controller).__name__}, not an MLPController"
    scene = _linear_relu_layers(generator.scene, None)
    if scene is None or len(scene) < 2:
        return "the generator's scene is not Linear (ReLU Linear)+ (one hidden layer at least)"
    if type(generator.latent) is not nn.Linear or generator.latent.bias is not None:
        return "the generator's latent map is not a bias-free nn.Linear"
    if _linear_relu_layers(controller.network, nn.Tanh) is None:
        return "the controller is not Linear (ReLU Linear)* Tanh (e.g. it has BatchNorm)"
    if tuple(controller.image_shape) != tuple(generator.image_shape):
        return "the controller's image shape differs from the generator's"
    tensors = list(generator.parameters()) + list(generator.buffers())
    tensors += list(controller.parameters())
    if len({(t.dtype, t.device) for t in tensors}) != 1:
        return "the generator and controller tensors do not share one dtype and device"
    return None


class FusedPerceptionController(nn.Module):
    """controller(generator(z, condition)) as one dense ReLU chain ending in Tanh; see the
    module docstring. Equal to `PerceptionController(generator, controller)` in real
    arithmetic where z >= -latent_offset and every pixel >= -pixel_offset (`holds`)."""

    def __init__(
        self,
        generator: AdditiveLatentGenerator,
        controller: MLPController,
        latent_bound: float,
        pixel_offset: float = DEFAULT_PIXEL_OFFSET,
    ) -> None:
        super().__init__()
        reason = fusion_refusal(generator, controller)
        if reason is not None:
            raise ValueError(f"cannot fuse this generator and controller: {reason}")
        if not (math.isfinite(latent_bound) and latent_bound >= 0):
            raise ValueError(f"latent_bound must be finite and >= 0, got {latent_bound}")
        if power_of_two_at_least(pixel_offset) != pixel_offset:
            raise ValueError(f"pixel_offset must be a power of two, got {pixel_offset}")
        self.generator = generator
        self.controller = controller
        self.latent_bound = float(latent_bound)
        # C: z + C >= C - b >= b > 0 on [-b, b]
        self.latent_offset = power_of_two_at_least(2.0 * latent_bound) if latent_bound else 1.0
        pixels = generator.latent.weight.shape[0]
        weight = generator.latent.weight
        self.register_buffer(
            "pixel_offset", weight.new_full((pixels,), float(pixel_offset)), persistent=False
        )
        self._scene = _linear_relu_layers(generator.scene, None)
        self._control = _linear_relu_layers(controller.network, nn.Tanh)
        # the plain composition, for boxes where the precondition fails (not a submodule:
        # the generator and controller are registered once)
        self._plain = (PerceptionController(generator, controller),)

    @property
    def plain(self) -> PerceptionController:
        """The unfused composition of the same generator and controller."""
        return self._plain[0]

    def holds(self, z_lower: Tensor, image_lower: Tensor) -> Tensor:
        """Bool [B]: the fused chain equals the original on boxes whose latent lower bound is
        `z_lower` [B, m] and whose generator image is >= `image_lower` [B, ...] (a sound
        lower bound over the box, e.g. IBP's). Non-finite bounds fail."""
        z_ok = (z_lower >= -self.latent_offset).all(dim=1)
        offset = self.pixel_offset.to(image_lower.device, image_lower.dtype)
        p_ok = (image_lower.flatten(1) >= -offset).all(dim=1)
        return z_ok & p_ok

    @torch.no_grad()
    def fit_pixel_offsets(self, image_lower: Tensor) -> None:
        """Set the offsets C_i to the smallest powers of two >= max(2 max_b(-l_bi), 1/4)
        over the rows b with finite bounds, capped at MAX_PIXEL_OFFSET (rows beyond the cap
        then fail `holds`): p_i + C_i >= |l_bi| > 0 keeps the pixel neurons visibly stable
        and the offsets small (tight rounding budgets)."""
        low = image_lower.detach().flatten(1).to(torch.float64)
        if low.shape[0] == 0:
            return
        low = torch.where(torch.isfinite(low), low, torch.zeros_like(low))
        need = (-2.0 * low).amax(dim=0).clamp(MIN_PIXEL_OFFSET, MAX_PIXEL_OFFSET)
        offset = powers_of_two_at_least(need)
        weight = self.generator.latent.weight  # follows the networks' current device and dtype
        self.pixel_offset = offset.to(weight.device, weight.dtype)

    def layers(self) -> list[tuple[Tensor, Tensor]]:
        """(weight, bias) of every fused dense layer, assembled from the live parameters."""
        g, c = self.generator, self.controller
        scene = [g.scene[k] for k in self._scene]
        control = [c.network[k] for k in self._control]
        W = g.latent.weight  # [P, m]; sizes from the modules (ints, not traced shapes)
        pixels, m = g.latent.out_features, g.latent.in_features
        C, Cp = self.latent_offset, self.pixel_offset.to(W)  # Cp: [P], powers of two

        def bias(lin: nn.Linear) -> Tensor:
            return lin.bias if lin.bias is not None else lin.weight.new_zeros(lin.out_features)

        def zeros(ref: Tensor, rows: int, cols: int) -> Tensor:
            return ref.new_zeros(rows, cols)

        eye = torch.diag(W.new_ones(m))
        carried_bias = torch.cat([W.new_zeros(m), W.new_full((m,), C), W.new_ones(1)])
        out: list[tuple[Tensor, Tensor]] = []
        # first scene layer on x = [z, condition * scale] -> [h, u = z + C, v = C, e = 1]
        s0 = scene[0]
        h0, d = s0.out_features, s0.in_features
        w = torch.cat(
            [
                torch.cat([zeros(W, h0, m), s0.weight], 1),
                torch.cat([eye, zeros(W, m, d)], 1),
                zeros(W, m + 1, m + d),
            ],
            0,
        )
        b = torch.cat([bias(s0), W.new_full((m,), C), W.new_full((m,), C), W.new_ones(1)])
        out.append((w, b))
        width = h0
        # hidden scene layers: block-diagonal, u passes unchanged, v and e are constants
        for s in scene[1:-1]:
            rows = s.out_features
            w = torch.cat(
                [
                    torch.cat([s.weight, zeros(W, rows, 2 * m + 1)], 1),
                    torch.cat([zeros(W, m, width), eye, zeros(W, m, m + 1)], 1),
                    zeros(W, m + 1, width + 2 * m + 1),
                ],
                0,
            )
            out.append((w, torch.cat([bias(s), carried_bias])))
            width = rows
        # pixel layer: r_i = S_i h + b_S,i + W_i u - W_i v + C_i e and t_i = C_i
        s = scene[-1]
        w = torch.cat(
            [
                torch.cat([s.weight, W, -W, Cp.unsqueeze(1)], 1),
                zeros(W, pixels, width + 2 * m + 1),
            ],
            0,
        )
        out.append((w, torch.cat([bias(s), Cp])))
        # controller: [W1, -W1] on [r, t], then its own layers
        first = control[0]
        out.append((torch.cat([first.weight, -first.weight], 1), bias(first)))
        out += [(lin.weight, bias(lin)) for lin in control[1:]]
        return out

    def forward(self, z: Tensor, condition: Tensor) -> Tensor:
        x = torch.cat([z, condition * self.generator.condition_scale], dim=1)
        layers = self.layers()
        for weight, b in layers[:-1]:
            x = torch.relu(F.linear(x, weight, b))
        weight, b = layers[-1]
        return torch.tanh(F.linear(x, weight, b))


def perception_module(
    generator: nn.Module,
    controller: nn.Module,
    latent_bound: float,
    pixel_offset: float = DEFAULT_PIXEL_OFFSET,
) -> nn.Module:
    """The composition to bound: a `FusedPerceptionController` when the pair can be fused
    (`fusion_refusal` is None), else `PerceptionController(generator, controller)`."""
    if fusion_refusal(generator, controller) is None:
        return FusedPerceptionController(generator, controller, latent_bound, pixel_offset)
    return PerceptionController(generator, controller)
