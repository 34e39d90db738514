"""Fitting a `DiffusionGenerator` (the generator ablation): one noise predictor per step.

For an image x_0 with condition c, a step t ~ U{1..T} and a latent z ~ U(box), the noisy image
is x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) psi(z), and phi_t(x_t, c) regresses x_0 (mean
squared error; the x0-prediction form of the denoising objective, with the generator's own
noise). Adam
with a cosine learning rate over the `gan:` section's epochs, batch size and rates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from tqdm.auto import tqdm

from spvt_rl.models.diffusion import DiffusionGenerator


@dataclass(frozen=True)
class DiffusionSettings:
    """Sizes and rates (from the `gan:` section, shared with the cGAN)."""

    epochs: int
    batch_size: int
    lr: float
    lr_min: float
    min_steps: int = 0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError(f"diffusion training needs epochs, batch_size, lr > 0, got {self}")


def denoise_loss(
    generator: DiffusionGenerator, images: Tensor, conditions: Tensor, latent_bound: float,
    rng: torch.Generator,
) -> Tensor:  # fmt: skip
    """The denoising loss on one batch (images [B, C, H, W])."""
    x0 = images.flatten(1)
    n = x0.shape[0]
    t = torch.randint(1, generator.steps + 1, (n,), generator=rng)
    z = (2 * torch.rand(n, generator.latent_dim, generator=rng) - 1) * latent_bound
    with torch.no_grad():
        eps = generator.noise(z.to(x0))
    abar = torch.tensor(generator.alpha_bar, dtype=x0.dtype)[t].unsqueeze(1).to(x0.device)
    xt = abar.sqrt() * x0 + (1 - abar).sqrt() * eps
    total = x0.new_zeros(())
    for step in range(1, generator.steps + 1):
        rows = (t == step).nonzero().flatten().to(x0.device)
        if rows.numel():
            pred = generator.denoise(step, xt[rows], conditions[rows])
            total = total + (pred - x0[rows]).pow(2).sum()
    return total / (n * x0.shape[1])


def fit_diffusion(
    generator: DiffusionGenerator, images: Tensor, conditions: Tensor, latent_bound: float,
    settings: DiffusionSettings, rng: torch.Generator, *, val_images: Tensor,
    val_conditions: Tensor, progress: bool = True,
) -> list[dict[str, float]]:  # fmt: skip
    """Train in place; returns one history row per epoch (train and held-out loss)."""
    params = [p for p in generator.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=settings.lr)
    per_epoch = max(1, math.ceil(images.shape[0] / settings.batch_size))
    epochs = max(settings.epochs, math.ceil(settings.min_steps / per_epoch))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=epochs * per_epoch, eta_min=settings.lr_min
    )
    history = []
    bar = tqdm(range(epochs), desc="diffusion epochs", disable=not progress)
    for epoch in bar:
        generator.train()
        order = torch.randperm(images.shape[0], generator=rng)
        total = 0.0
        for i in range(per_epoch):
            rows = order[i * settings.batch_size : (i + 1) * settings.batch_size]
            loss = denoise_loss(generator, images[rows], conditions[rows], latent_bound, rng)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach())
        generator.eval()
        with torch.no_grad():
            val = float(denoise_loss(generator, val_images, val_conditions, latent_bound, rng))
        row = {"epoch": epoch + 1, "denoise_mse": total / per_epoch, "heldout_denoise_mse": val}
        if not all(math.isfinite(v) for v in row.values()):
            raise FloatingPointError(f"diffusion training diverged at epoch {epoch + 1}")
        history.append(row)
        bar.set_postfix(mse=f"{row['denoise_mse']:.4f}", val=f"{val:.4f}")
    return history


def heldout_sample_metrics(
    generator: DiffusionGenerator, images: Tensor, conditions: Tensor, latent_bound: float,
    rng: torch.Generator, samples: int = 8,
) -> dict[str, float]:  # fmt: skip
    """Held-out L1 of g(s, z) for random z (mean over draws, and the best draw per image) and
    the mean sampled pixel range over z (how much the latent moves the image)."""
    with torch.no_grad():
        outs = []
        for _ in range(samples):
            z = 2 * torch.rand(images.shape[0], generator.latent_dim, generator=rng) - 1
            outs.append(generator(z.to(images) * latent_bound, conditions))
        stack = torch.stack(outs)
        l1 = (stack - images.unsqueeze(0)).abs().flatten(2).mean(2)
    return {
        "heldout_l1_random_z": float(l1.mean()),
        "heldout_l1_best_of_samples": float(l1.min(0).values.mean()),
        "pixel_range_over_z": float((stack.max(0).values - stack.min(0).values).mean()),
    }
