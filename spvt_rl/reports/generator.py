"""The generator artifact's figure: held-out real images beside generated ones."""

from __future__ import annotations

from pathlib import Path

import torch
from matplotlib.figure import Figure  # no pyplot: the caller's backend stays
from torch import Tensor, nn

from spvt_rl.runtime import make_generator


@torch.no_grad()
def save_preview(
    path: Path,
    generator: nn.Module,
    encoder: nn.Module | None,
    images: Tensor,
    conditions: Tensor,
    latent_bound: float,
    *,
    n_states: int = 8,
    n_samples: int = 6,
    seed: int = 0,
    title: str = "",
) -> Path:
    """PNG grid: per held-out state, the real image, its encoder reconstruction, random samples
    (z uniform in [-latent_bound, latent_bound]^generator.latent_dim)."""
    generator.eval()
    rng = make_generator(seed)
    n = min(n_states, images.shape[0])
    pick = torch.randperm(images.shape[0], generator=rng)[:n].to(images.device)
    real, cond = images[pick], conditions[pick]
    columns = [("real", real)]
    if encoder is not None:
        encoder.eval()
        columns.append(("g(s, E(o,s))", generator(encoder(real, cond), cond)))
    for j in range(n_samples):
        z = torch.rand(n, int(generator.latent_dim), generator=rng) * 2 - 1
        z = (z * latent_bound).to(real)
        columns.append((f"z{j + 1}", generator(z, cond)))
    _, h, w = real.shape[1:]
    cell = 1.1 if w <= 32 else 1.0
    fig = Figure(figsize=(cell * len(columns) * max(1.0, w / h), cell * n + 0.5))
    axes = fig.subplots(n, len(columns), squeeze=False)
    for r in range(n):
        for c, (name, batch) in enumerate(columns):
            ax = axes[r, c]
            ax.imshow(
                batch[r, 0].cpu().numpy(), cmap="gray", vmin=-1, vmax=1, interpolation="nearest"
            )
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(name, fontsize=7)
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path
