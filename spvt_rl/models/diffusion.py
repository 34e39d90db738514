"""A conditional diffusion image generator, g(s, z) = psi(z) denoised in T steps (the paper's
ablation: g(s, z) = psi(z) - phi(s, psi(z)), here with T deterministic DDIM steps).

psi is a fixed random linear map from the latent box to image space, scaled so that psi(z) for
z ~ U(box) has unit variance per pixel: the diffusion's starting noise lives in a latent_dim-
dimensional subspace, so z keeps its size (the paper uses an autoencoder's decoder for psi).
Training (`spvt_rl.trainers.diffusion`) fits one denoiser phi_t per step, parameterised by the
clean image it predicts (x0-prediction: with few steps the noise parameterisation divides by
sqrt(abar_T) ~ 0.01 and amplifies its errors 100-fold), and sampling runs the deterministic
DDIM update from x_T = psi(z):

    eps_t   = (x_t - sqrt(abar_t) phi_t(x_t, s)) / sqrt(1 - abar_t)
    x_{t-1} = sqrt(abar_{t-1}) phi_t(x_t, s) + sqrt(1 - abar_{t-1}) eps_t

down to x_0 = phi_1(x_1, s), the image. Every step is a ReLU MLP plus affine mixing, so the
bound engine bounds g step by step (as the paper says, the uncertainty compounds over steps).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from spvt_rl.models.generator import condition_scale_tensor, generator_io


def cosine_alpha_bar(steps: int) -> list[float]:
    """abar_t for t = 0..steps (abar_0 = 1), the cosine schedule of Nichol and Dhariwal."""
    f = [math.cos((t / steps + 0.008) / 1.008 * math.pi / 2) ** 2 for t in range(steps + 1)]
    return [min(1.0, max(1e-4, v / f[0])) for v in f[:-1]] + [1e-4]


class DiffusionGenerator(nn.Module):
    """`forward(z, condition) -> image [B, *image_shape]` (see the module docstring)."""

    def __init__(
        self,
        latent_dim: int,
        condition_dim: int,
        image_shape: Sequence[int],
        hidden: Sequence[int] = (256, 256),
        steps: int = 4,
        condition_scale: Sequence[float] | None = None,
        noise_seed: int = 0,
    ) -> None:
        super().__init__()
        if steps < 1:
            raise ValueError(f"a diffusion generator needs steps >= 1, got {steps}")
        self.latent_dim, self.condition_dim, self.image_shape = generator_io(
            latent_dim, condition_dim, image_shape
        )
        self.steps = int(steps)
        pixels = math.prod(self.image_shape)
        self.noise = nn.Linear(self.latent_dim, pixels, bias=False)
        g = torch.Generator().manual_seed(int(noise_seed))
        w = torch.randn(pixels, self.latent_dim, generator=g) * math.sqrt(3.0 / self.latent_dim)
        with torch.no_grad():
            self.noise.weight.copy_(w)
        self.noise.weight.requires_grad_(False)  # psi is fixed; phi_t learn
        self.denoisers = nn.ModuleList()
        for _ in range(self.steps):
            layers: list[nn.Module] = []
            width = pixels + self.condition_dim
            for h in hidden:
                layers += [nn.Linear(width, int(h)), nn.ReLU()]
                width = int(h)
            layers.append(nn.Linear(width, pixels))
            self.denoisers.append(nn.Sequential(*layers))
        self.register_buffer(
            "condition_scale", condition_scale_tensor(condition_scale, condition_dim)
        )
        self.alpha_bar = cosine_alpha_bar(self.steps)

    def denoise(self, t: int, x: Tensor, condition: Tensor) -> Tensor:
        """phi_t(x_t, condition): the clean image predicted at step t in 1..steps (flat
        images [B, pixels])."""
        return self.denoisers[t - 1](torch.cat([x, condition * self.condition_scale], dim=1))

    def forward(self, z: Tensor, condition: Tensor) -> Tensor:
        x = self.noise(z)
        for t in range(self.steps, 0, -1):
            x0 = self.denoise(t, x, condition)
            a_t, a_prev = self.alpha_bar[t], self.alpha_bar[t - 1]
            if t == 1:  # abar_0 = 1: the last step returns the prediction itself
                x = x0
                break
            keep = math.sqrt((1.0 - a_prev) / (1.0 - a_t))  # the x_t part of eps_t
            x = keep * x + (math.sqrt(a_prev) - keep * math.sqrt(a_t)) * x0
        return x.view(-1, *self.image_shape)
