"""Initial weights of freshly built networks (generators before the cGAN, anchors before PPO)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from spvt_rl.models.discriminator import init_orthogonal_


def init_generator_(module: nn.Module, init: str) -> nn.Module:
    """`generator.init`: orthogonal, Xavier-uniform (zero biases) or PyTorch's default weights."""
    if init == "orthogonal":
        return init_orthogonal_(module)
    if init == "xavier_uniform":
        for sub in module.modules():
            if isinstance(sub, nn.Linear | nn.Conv2d | nn.ConvTranspose2d):
                nn.init.xavier_uniform_(sub.weight)
                if sub.bias is not None:
                    nn.init.zeros_(sub.bias)
        return module
    if init == "default":
        return module
    raise ValueError(f"generator.init must be orthogonal, xavier_uniform or default, got {init!r}")


@torch.no_grad()
def init_to_constant_output(controller: nn.Module, output: Tensor, gain: float = 0.01) -> None:
    """Start an MLP controller (ending Linear -> Tanh) near the constant `output` in (-1, 1).

    The last Linear's bias becomes atanh(output) and its weights are scaled by `gain`, so the
    first policy holds e.g. the hover thrust instead of a random one, and PPO learns the
    image feedback from there (the usual small-last-layer initialisation of RL policies).
    """
    last = [m for m in controller.modules() if isinstance(m, nn.Linear)][-1]
    target = output.to(last.bias).clamp(-0.99, 0.99)
    if target.shape != last.bias.shape:
        raise ValueError(f"output {tuple(target.shape)} != action {tuple(last.bias.shape)}")
    last.weight.mul_(gain)
    last.bias.copy_(torch.atanh(target))
