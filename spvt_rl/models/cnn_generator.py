"""Convolutional conditional generator for larger images (the drone's 64x64 camera).

The paper's CNN cGAN (appendix table): condition embedding of 128, base of 24 channels, two
residual blocks, BatchNorm2d, ConvTranspose2d upsampling, Xavier-uniform initialisation.
Every op in `forward` is one the bound engine handles (Linear, Conv2d, ConvTranspose2d,
BatchNorm in eval mode, ReLU, Tanh, cat, view, residual addition, multiplication by a
constant), so `spvt_rl.bounds.compute_bounds` can bound g over a latent and condition box.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from spvt_rl.models.generator import condition_scale_tensor, generator_io


class ResidualBlock(nn.Module):
    """x + Conv(ReLU(BN(Conv(ReLU(BN(x)))))): a pre-activation block at constant width."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.BatchNorm2d(channels),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.BatchNorm2d(channels),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


class CNNGenerator(nn.Module):
    """g(z, condition): embed condition, project to a small feature map, upsample to the image.

    Layout for a 64x64 image with the defaults: condition -> Linear(c, 128) ReLU; cat(z, emb) ->
    Linear -> [96, 8, 8]; 2 residual blocks at 8x8; BatchNorm2d + ReLU; ConvTranspose2d (k4, s2)
    upsamplings 96 -> 48 -> 24 channels (16, 32 pixels), each with BatchNorm2d + ReLU; a last
    ConvTranspose2d 24 -> 1 to 64x64 and Tanh. `base_channels` (24) is the width of the last
    hidden map and doubles towards the start, so the full-resolution layer stays cheap on a CPU.
    Height and width must be multiples of 2**n_upsample. `condition_scale` multiplies the
    condition by constants (unit conversion or normalisation) exactly as in `MLPGenerator`.
    """

    def __init__(
        self,
        latent_dim: int,
        condition_dim: int,
        image_shape: Sequence[int] = (1, 64, 64),
        embed_dim: int = 128,
        base_channels: int = 24,
        n_res_blocks: int = 2,
        n_upsample: int = 3,
        condition_scale: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        self.latent_dim, self.condition_dim, self.image_shape = generator_io(
            latent_dim, condition_dim, image_shape
        )
        if len(self.image_shape) != 3:
            raise ValueError(f"image_shape must be (C, H, W), got {self.image_shape}")
        channels_out, height, width = self.image_shape
        if n_upsample < 1:
            raise ValueError(f"n_upsample must be at least 1, got {n_upsample}")
        factor = 2**n_upsample
        if height % factor or width % factor:
            raise ValueError(
                f"image size {height}x{width} must be a multiple of 2**n_upsample = {factor}"
            )
        c0 = base_channels * 2 ** (n_upsample - 1)
        self.start_shape = (c0, height // factor, width // factor)
        _, h0, w0 = self.start_shape

        self.embed = nn.Sequential(nn.Linear(self.condition_dim, embed_dim), nn.ReLU())
        self.project = nn.Sequential(nn.Linear(self.latent_dim + embed_dim, c0 * h0 * w0))
        self.blocks = nn.Sequential(*[ResidualBlock(c0) for _ in range(n_res_blocks)])
        layers: list[nn.Module] = [nn.BatchNorm2d(c0), nn.ReLU()]
        channels = c0
        for _ in range(n_upsample - 1):
            layers += [
                nn.ConvTranspose2d(channels, channels // 2, 4, stride=2, padding=1),
                nn.BatchNorm2d(channels // 2),
                nn.ReLU(),
            ]
            channels //= 2
        layers += [nn.ConvTranspose2d(channels, channels_out, 4, stride=2, padding=1), nn.Tanh()]
        self.upsample = nn.Sequential(*layers)

        self.register_buffer(
            "condition_scale", condition_scale_tensor(condition_scale, condition_dim)
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier-uniform weights and zero biases (the paper's setting for this generator)."""
        for module in self.modules():
            if isinstance(module, nn.Linear | nn.Conv2d | nn.ConvTranspose2d):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def forward(self, z: Tensor, condition: Tensor) -> Tensor:
        emb = self.embed(condition * self.condition_scale)
        x = self.project(torch.cat([z, emb], dim=1))
        x = x.view(-1, *self.start_shape)
        x = self.blocks(x)
        return self.upsample(x)
