"""Latent inversion: the empirical check of Assumption 1, sup_{s,omega} inf_z ||h(s,omega) - g(s,z)||.

For each real image o of state s, projected Adam searches the latent box for the z that
minimises the MSE ||o - g(s, z)||^2 / pixels, from several starts (uniform draws in the box plus,
optionally, a warm start such as the cGAN encoder's E(o, s)); the best iterate of the best start
is kept. Since the search may miss the global minimum, the residuals are pessimistic: the true
inf over z is at most what is reported. Their L-inf norms over held-out images estimate the
epsilon the verifier widens generated images by.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

QUANTILES = (0.5, 0.9, 0.95, 0.99, 1.0)


@dataclass(frozen=True)
class InversionSettings:
    """The search of `invert_latents` (`conf/config.yaml: invert` sets the CLI's): `restarts`
    starts per image (uniform in the latent box, or a warm start first), `steps` Adam steps at
    learning rate `lr` (cosine-annealed to 5% of it), `chunk` (image, start) pairs at once."""

    restarts: int = 8
    steps: int = 300
    lr: float = 0.05
    chunk: int = 4096


@dataclass
class InversionResult:
    """Per image: the best latent found, its MSE and the residual o - g(s, z*)."""

    z: Tensor  # [N, latent_dim]
    mse: Tensor  # [N]
    residual: Tensor  # [N, C, H, W]

    @property
    def linf(self) -> Tensor:
        return self.residual.flatten(1).abs().max(dim=1).values

    @property
    def l2(self) -> Tensor:
        return self.residual.flatten(1).norm(dim=1)

    def summary(self) -> dict[str, float]:
        """Mean/max MSE and quantiles of the residual's L-inf and L2 norms (pixels in [-1, 1]).

        `epsilon_linf` is the largest L-inf residual seen: the estimate of Assumption 1's
        epsilon in the L-inf norm that `verify.image_eps=auto` uses.
        """
        out: dict[str, float] = {
            "n_images": float(self.mse.numel()),
            "mse_mean": float(self.mse.mean()),
            "mse_median": float(self.mse.median()),
            "mse_max": float(self.mse.max()),
        }
        linf, l2 = self.linf.double(), self.l2.double()
        for q in QUANTILES:
            tag = "max" if q == 1.0 else f"q{round(q * 100):02d}"
            out[f"linf_{tag}"] = float(torch.quantile(linf, q))
            out[f"l2_{tag}"] = float(torch.quantile(l2, q))
        out["epsilon_linf"] = out["linf_max"]
        out["epsilon_l2"] = out["l2_max"]
        return out


def invert_latents(
    generator: nn.Module,
    images: Tensor,
    conditions: Tensor,
    latent_dim: int,
    latent_bound: float,
    settings: InversionSettings | None = None,
    *,
    init: Tensor | None = None,
    rng: torch.Generator | None = None,
    progress: bool = True,
) -> InversionResult:
    """Projected Adam over z in [-latent_bound, latent_bound]^latent_dim for every image, as
    `settings` (None: `InversionSettings()`) asks.

    With `init` [N, latent_dim], the first start of each image is `init` clipped into the box.
    The generator is used in eval mode and is not modified.
    """
    if images.ndim != 4 or conditions.ndim != 2 or images.shape[0] != conditions.shape[0]:
        raise ValueError(
            f"need images [N, C, H, W] and conditions [N, c]; got {tuple(images.shape)} and "
            f"{tuple(conditions.shape)}"
        )
    opts = settings or InversionSettings()
    restarts, steps = int(opts.restarts), int(opts.steps)
    if restarts < 1 or steps < 0:
        raise ValueError("restarts must be >= 1 and steps >= 0")
    if init is not None and init.shape != (images.shape[0], latent_dim):
        raise ValueError(f"init must be [N, {latent_dim}], got {tuple(init.shape)}")
    was_training = generator.training
    generator.eval()
    n = images.shape[0]
    per_chunk = max(1, int(opts.chunk) // restarts)
    zs, mses, residuals = [], [], []
    bar = tqdm(total=n, desc="latent inversion", disable=not progress, dynamic_ncols=True)
    for i in range(0, n, per_chunk):
        o, c = images[i : i + per_chunk], conditions[i : i + per_chunk]
        start = None if init is None else init[i : i + per_chunk]
        z, mse = _invert_chunk(
            generator, o, c, latent_dim, latent_bound, restarts, steps, float(opts.lr), start, rng
        )
        with torch.no_grad():
            residuals.append(o - generator(z, c))
        zs.append(z)
        mses.append(mse)
        bar.update(o.shape[0])
    bar.close()
    generator.train(was_training)
    return InversionResult(torch.cat(zs), torch.cat(mses), torch.cat(residuals))


def _invert_chunk(
    generator: nn.Module,
    images: Tensor,
    conditions: Tensor,
    latent_dim: int,
    bound: float,
    restarts: int,
    steps: int,
    lr: float,
    init: Tensor | None,
    rng: torch.Generator | None,
) -> tuple[Tensor, Tensor]:
    n = images.shape[0]
    device, dtype = images.device, images.dtype
    u = torch.rand(restarts, n, latent_dim, generator=rng, dtype=dtype)
    z0 = ((2.0 * u - 1.0) * bound).to(device)
    if init is not None:
        z0[0] = init.to(device=device, dtype=dtype).clamp(-bound, bound)
    z = z0.reshape(restarts * n, latent_dim).clone().requires_grad_(True)
    target = images.repeat(restarts, 1, 1, 1)
    cond = conditions.repeat(restarts, 1)
    opt = torch.optim.Adam([z], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps), eta_min=lr * 0.05)
    best_z = z.detach().clone()
    best = torch.full((restarts * n,), float("inf"), device=device, dtype=dtype)
    for step in range(steps + 1):
        err = (generator(z, cond) - target).pow(2).flatten(1).mean(dim=1)
        with torch.no_grad():
            better = err < best
            best = torch.where(better, err, best)
            best_z[better] = z[better]
        if step == steps:
            break
        (grad,) = torch.autograd.grad(err.sum(), z)
        z.grad = grad
        opt.step()
        sched.step()
        with torch.no_grad():
            z.clamp_(-bound, bound)  # projection onto the latent box
    best = best.reshape(restarts, n)
    pick = best.argmin(dim=0)
    cols = torch.arange(n, device=device)
    z_best = best_z.reshape(restarts, n, latent_dim)[pick, cols]
    return z_best.detach(), best[pick, cols].detach()
