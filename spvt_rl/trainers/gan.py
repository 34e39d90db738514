"""Conditional GAN training of a perception generator g(z, condition) (the paper's cGAN recipe).

Losses (paper appendix table): adversarial weight 1.0 (non-saturating logistic or hinge) against
a spectrally normalised projection discriminator, L1 reconstruction weight 10, orthogonal
regularisation 1e-4 on the generator's weights; Adam with a cosine learning rate
7e-4 -> 5e-5, batch 128.

How z enters the reconstruction term: an L1 loss between g(s, z) and the real image o of state
s is only meaningful for a z that *should* produce o. With a random z it trains g towards the
conditional median and teaches it to ignore z (pix2pix's well-known collapse). Here a latent
encoder E(o, s) (tanh-scaled into the latent box) supplies that z, as in BicycleGAN's cVAE-GAN
branch: L1(g(s, E(o, s)), o) makes every real image reachable from some z in the box, which is
exactly what Assumption 1 (sup over s, omega of inf over z of ||h(s, omega) - g(s, z)||) asks.
The adversarial term uses z ~ U(box), so every latent in the box yields a realistic image. Two
latent terms tie the encoder's codes to that same box: a sliced-Wasserstein prior term between
a batch of codes E(o, s) and fresh uniform draws (as in a Wasserstein auto-encoder), so that
random latents look like encoded real images instead of landing outside the codes' region, and
an optional latent-regression term |E(g(s, z), s) - z| (BicycleGAN's cLR-GAN branch) that keeps
g using z.

`reconstruction="random_z"` is the SPVT authors' recipe instead: the L1 term compares g(s, z) for
a *random* z with o. g then learns to nearly ignore z (the released CARLA generator's images move
by about 0.01 over its whole latent box), which makes the closed loop far easier to bound at
the price of a larger Assumption-1 epsilon. The encoder still learns to invert g (latent
regression on detached fakes, so g is not pushed to use z), and the held-out metrics keep
their meaning.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm.auto import tqdm

from spvt_rl import atomic

log = logging.getLogger(__name__)


@dataclass
class GANSettings:
    """Hyperparameters of one cGAN run (defaults: the paper's table)."""

    epochs: int = 100
    min_steps: int = 0  # small data sets (few-shot fine-tuning): at least this many updates
    batch_size: int = 128
    lr: float = 7e-4
    lr_min: float = 5e-5
    beta1: float = 0.5
    beta2: float = 0.999
    l1_weight: float = 10.0
    adv_weight: float = 1.0
    ortho_weight: float = 1e-4
    latent_reg_weight: float = 1.0
    prior_weight: float = 5.0
    prior_projections: int = 16
    loss: str = "bce"  # bce (non-saturating logistic) | hinge
    reconstruction: str = "encoder"  # encoder: L1 on g(s, E(o, s)) | random_z: L1 on g(s, z~U)
    latent_range_weight: float = 0.0  # additive generators: x the mean pixel range of W z

    def __post_init__(self) -> None:
        if self.loss not in ("bce", "hinge"):
            raise ValueError(f"gan.loss must be 'bce' or 'hinge', got {self.loss!r}")
        if self.reconstruction not in ("encoder", "random_z"):
            raise ValueError(
                f"gan.reconstruction must be 'encoder' or 'random_z', got {self.reconstruction!r}"
            )
        if self.epochs < 0 or self.batch_size < 1 or self.min_steps < 0:
            raise ValueError("gan.epochs, gan.min_steps must be >= 0 and gan.batch_size >= 1")


def latent_pixel_range(generator: nn.Module, latent_bound: float) -> Tensor:
    """Mean over pixels of the exact range of W z over the latent box (additive generators,
    whose latent enters through one linear map `latent`): 2 * bound * sum_j |W_pj|. The part of
    the image that the latent can move, which a verifier must carry through the controller."""
    latent = getattr(generator, "latent", None)
    if not isinstance(latent, nn.Linear):
        raise ValueError(
            "gan.latent_range_weight needs an additive generator (generator=additive): "
            f"{type(generator).__name__} has no linear latent map"
        )
    return 2.0 * float(latent_bound) * latent.weight.abs().sum(1).mean()


def orthogonal_regularization(module: nn.Module) -> Tensor:
    """BigGAN's orthogonality penalty: sum_W ||Gram(W) * (1 - I)||_F^2 over Linear/Conv weights.

    W is flattened to [out, in * k * k]; the Gram matrix is taken on the smaller side (W W^T or
    W^T W) so a wide projection layer does not create a huge matrix.
    """
    total = None
    for sub in module.modules():
        if isinstance(sub, nn.Linear | nn.Conv2d | nn.ConvTranspose2d):
            w = sub.weight.flatten(1)
            gram = w @ w.t() if w.shape[0] <= w.shape[1] else w.t() @ w
            off = gram * (1.0 - torch.eye(gram.shape[0], device=gram.device, dtype=gram.dtype))
            term = off.pow(2).sum()
            total = term if total is None else total + term
    if total is None:
        return torch.zeros((), device=next(module.parameters()).device)
    return total


def sliced_wasserstein(
    codes: Tensor, prior: Tensor, n_projections: int, rng: torch.Generator | None = None
) -> Tensor:
    """Squared sliced 2-Wasserstein distance between two equal-size point sets [n, d].

    Directions: the d coordinate axes plus `n_projections` random unit vectors.
    """
    d = codes.shape[1]
    dirs = [torch.eye(d, dtype=codes.dtype)]
    if n_projections > 0:
        v = torch.randn(d, n_projections, generator=rng, dtype=codes.dtype)
        dirs.append(v / v.norm(dim=0, keepdim=True))
    proj = torch.cat(dirs, dim=1).to(codes.device)
    a = torch.sort(codes @ proj, dim=0).values
    b = torch.sort(prior @ proj, dim=0).values
    return (a - b).pow(2).mean()


def _adv_d_loss(real_logits: Tensor, fake_logits: Tensor, kind: str) -> Tensor:
    if kind == "hinge":
        return F.relu(1.0 - real_logits).mean() + F.relu(1.0 + fake_logits).mean()
    return F.softplus(-real_logits).mean() + F.softplus(fake_logits).mean()


def _adv_g_loss(fake_logits: Tensor, kind: str) -> Tensor:
    if kind == "hinge":
        return -fake_logits.mean()
    return F.softplus(-fake_logits).mean()


def _uniform(n: int, dim: int, bound: float, rng: torch.Generator, like: Tensor) -> Tensor:
    u = torch.rand(n, dim, generator=rng)
    return ((2.0 * u - 1.0) * bound).to(device=like.device, dtype=like.dtype)


class CGANTrainer:
    """Trains generator + encoder against the discriminator; checkpoints every epoch."""

    def __init__(
        self,
        generator: nn.Module,
        discriminator: nn.Module,
        encoder: nn.Module,
        latent_dim: int,
        latent_bound: float,
        settings: GANSettings,
        rng: torch.Generator,
        logger: Any | None = None,
    ) -> None:
        self.generator = generator
        self.discriminator = discriminator
        self.encoder = encoder
        self.latent_dim = int(latent_dim)
        self.latent_bound = float(latent_bound)
        self.settings = settings
        self.rng = rng
        self.logger = logger
        betas = (settings.beta1, settings.beta2)
        self.opt_g = torch.optim.Adam(
            [*generator.parameters(), *encoder.parameters()], lr=settings.lr, betas=betas
        )
        self.opt_d = torch.optim.Adam(discriminator.parameters(), lr=settings.lr, betas=betas)
        self.epoch = 0
        self.step = 0
        self.history: list[dict[str, float]] = []
        self._sched: list[torch.optim.lr_scheduler.LRScheduler] | None = None

    # ---- schedule ----------------------------------------------------------------------------
    def epochs_for(self, steps_per_epoch: int) -> int:
        """`epochs`, raised so that the run makes at least `min_steps` updates."""
        s = self.settings
        return max(s.epochs, math.ceil(s.min_steps / max(1, steps_per_epoch)))

    def _make_schedulers(self, steps_per_epoch: int) -> None:
        total = max(1, self.epochs_for(steps_per_epoch) * steps_per_epoch)
        self._sched = [
            torch.optim.lr_scheduler.CosineAnnealingLR(
                opt, T_max=total, eta_min=self.settings.lr_min
            )
            for opt in (self.opt_g, self.opt_d)
        ]

    # ---- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "generator": self.generator.state_dict(),
            "discriminator": self.discriminator.state_dict(),
            "encoder": self.encoder.state_dict(),
            "opt_g": self.opt_g.state_dict(),
            "opt_d": self.opt_d.state_dict(),
            "sched": [s.state_dict() for s in self._sched] if self._sched else None,
            "epoch": self.epoch,
            "step": self.step,
            "rng": self.rng.get_state(),
            "history": self.history,
            "settings": asdict(self.settings),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("settings") != asdict(self.settings):
            raise ValueError(
                "training checkpoint was written with other GAN settings "
                f"({state.get('settings')}); delete it or use the same settings"
            )
        self.generator.load_state_dict(state["generator"])
        self.discriminator.load_state_dict(state["discriminator"])
        self.encoder.load_state_dict(state["encoder"])
        self.opt_g.load_state_dict(state["opt_g"])
        self.opt_d.load_state_dict(state["opt_d"])
        if state["sched"] is not None and self._sched is not None:
            for sched, sd in zip(self._sched, state["sched"]):
                sched.load_state_dict(sd)
        self.epoch = int(state["epoch"])
        self.step = int(state["step"])
        self.rng.set_state(state["rng"])
        self.history = list(state["history"])

    def _save(self, path: Path) -> None:
        atomic.torch_save(self.state_dict(), path)

    # ---- one step ----------------------------------------------------------------------------
    def train_step(self, real: Tensor, cond: Tensor) -> dict[str, float]:
        """One discriminator and one generator/encoder update on a batch of real pairs."""
        s = self.settings
        n = real.shape[0]
        z_rand = _uniform(n, self.latent_dim, self.latent_bound, self.rng, real)

        # generator forward on [encoded z | random z] in one batch (shared BatchNorm statistics)
        z_enc = self.encoder(real, cond)
        fake_all = self.generator(torch.cat([z_enc, z_rand]), torch.cat([cond, cond]))
        recon, fake = fake_all[:n], fake_all[n:]

        # discriminator: real vs random-z fakes and reconstructions
        self.opt_d.zero_grad(set_to_none=True)
        d_real = self.discriminator(real, cond)
        d_fake = self.discriminator(fake_all.detach(), torch.cat([cond, cond]))
        loss_d = _adv_d_loss(d_real, d_fake, s.loss)
        loss_d.backward()
        self.opt_d.step()

        # generator + encoder
        self.opt_g.zero_grad(set_to_none=True)
        loss_adv = _adv_g_loss(self.discriminator(fake_all, torch.cat([cond, cond])), s.loss)
        loss_l1 = ((recon if s.reconstruction == "encoder" else fake) - real).abs().mean()
        loss = s.adv_weight * loss_adv + s.l1_weight * loss_l1
        loss_ortho = orthogonal_regularization(self.generator)
        loss = loss + s.ortho_weight * loss_ortho
        loss_prior = torch.zeros((), device=real.device)
        if s.prior_weight > 0:
            prior = _uniform(n, self.latent_dim, self.latent_bound, self.rng, real)
            loss_prior = sliced_wasserstein(z_enc, prior, s.prior_projections, self.rng)
            loss = loss + s.prior_weight * loss_prior
        loss_lr = torch.zeros((), device=real.device)
        if s.latent_reg_weight > 0:
            # random_z: only the encoder learns to invert g; g is not pushed to use z
            fake_in = fake if s.reconstruction == "encoder" else fake.detach()
            loss_lr = (self.encoder(fake_in, cond) - z_rand).abs().mean()
            loss = loss + s.latent_reg_weight * loss_lr
        loss_range = torch.zeros((), device=real.device)
        if s.latent_range_weight > 0:
            loss_range = latent_pixel_range(self.generator, self.latent_bound)
            loss = loss + s.latent_range_weight * loss_range
        loss.backward()
        self.opt_g.step()
        if self._sched is not None:
            for sched in self._sched:
                sched.step()
        self.step += 1
        return {
            "loss_d": float(loss_d.detach()),
            "loss_adv": float(loss_adv.detach()),
            "loss_l1": float(loss_l1.detach()),
            "loss_ortho": float(loss_ortho.detach()),
            "loss_latent": float(loss_lr.detach()),
            "latent_range": float(loss_range.detach()),
            "loss_prior": float(loss_prior.detach()),
        }

    # ---- the loop ----------------------------------------------------------------------------
    def fit(
        self,
        images: Tensor,
        conditions: Tensor,
        *,
        val_images: Tensor | None = None,
        val_conditions: Tensor | None = None,
        checkpoint_path: str | Path | None = None,
        progress: bool = True,
    ) -> list[dict[str, float]]:
        """Train for `settings.epochs` epochs (at least `min_steps` updates), resuming from
        `checkpoint_path` when it exists."""
        _check_pairs(images, conditions, "training")
        s = self.settings
        n = images.shape[0]
        steps_per_epoch = max(1, n // s.batch_size) if n >= s.batch_size else 1
        self._make_schedulers(steps_per_epoch)
        epochs = self.epochs_for(steps_per_epoch)
        ckpt = Path(checkpoint_path) if checkpoint_path is not None else None
        if ckpt is not None and ckpt.is_file():
            self.load_state_dict(torch.load(ckpt, map_location="cpu", weights_only=True))
            log.info(f"generator: resuming GAN training at epoch {self.epoch} from {ckpt}")
        bar = tqdm(
            total=epochs,
            initial=self.epoch,
            desc="cGAN epochs",
            disable=not progress,
            dynamic_ncols=True,
        )
        while self.epoch < epochs:
            self.generator.train()
            self.encoder.train()
            self.discriminator.train()
            order = torch.randperm(n, generator=self.rng).to(images.device)
            sums: dict[str, float] = {}
            batches = tqdm(
                range(steps_per_epoch),
                desc=f"epoch {self.epoch + 1} batches",
                leave=False,
                disable=not progress,
                dynamic_ncols=True,
            )
            for b in batches:
                idx = order[b * s.batch_size : (b + 1) * s.batch_size]
                stats = self.train_step(images[idx], conditions[idx])
                for k, v in stats.items():
                    sums[k] = sums.get(k, 0.0) + v
            record = {k: v / steps_per_epoch for k, v in sums.items()}
            record["lr"] = self.opt_g.param_groups[0]["lr"]
            if val_images is not None and val_conditions is not None:
                record["val_recon_mse"] = encoder_reconstruction_mse(
                    self.generator, self.encoder, val_images, val_conditions
                )
            self.epoch += 1
            record["epoch"] = self.epoch
            self.history.append(record)
            if self.logger is not None:
                for k, v in record.items():
                    if k != "epoch":
                        self.logger.log_scalar(f"gan/{k}", v, step=self.epoch)
            if not all(math.isfinite(v) for v in record.values()):
                raise FloatingPointError(f"GAN training diverged at epoch {self.epoch}: {record}")
            if ckpt is not None:
                self._save(ckpt)
            bar.set_postfix(
                l1=f"{record['loss_l1']:.4f}", d=f"{record['loss_d']:.3f}", refresh=False
            )
            bar.update(1)
        bar.close()
        self.generator.eval()
        self.encoder.eval()
        self.discriminator.eval()
        return self.history


def _check_pairs(images: Tensor, conditions: Tensor, what: str) -> None:
    if images.ndim != 4:
        raise ValueError(f"{what} images must be [N, C, H, W], got shape {tuple(images.shape)}")
    if conditions.ndim != 2 or conditions.shape[0] != images.shape[0]:
        raise ValueError(
            f"{what} conditions must be [N, condition_dim] with N = {images.shape[0]}, "
            f"got shape {tuple(conditions.shape)}"
        )
    if not torch.isfinite(images).all() or not torch.isfinite(conditions).all():
        raise ValueError(f"{what} images or conditions contain NaN or infinite values")


@torch.no_grad()
def encoder_reconstruction_mse(
    generator: nn.Module, encoder: nn.Module, images: Tensor, conditions: Tensor, chunk: int = 1024
) -> float:
    """Mean squared error of g(s, E(o, s)) against o (eval mode), averaged over pixels and images."""
    was = generator.training, encoder.training
    generator.eval()
    encoder.eval()
    total = 0.0
    for i in range(0, images.shape[0], chunk):
        o, c = images[i : i + chunk], conditions[i : i + chunk]
        total += float((generator(encoder(o, c), c) - o).pow(2).mean(dim=(1, 2, 3)).sum())
    generator.train(was[0])
    encoder.train(was[1])
    return total / max(1, images.shape[0])


@torch.no_grad()
def heldout_metrics(
    generator: nn.Module,
    encoder: nn.Module,
    images: Tensor,
    conditions: Tensor,
    train_mean_image: Tensor,
    latent_dim: int,
    latent_bound: float,
    rng: torch.Generator,
    n_samples: int = 16,
) -> dict[str, float]:
    """Held-out reconstruction metrics (all MSE per pixel, images in [-1, 1]).

    - `recon_mse`: g(s, E(o, s)) vs o (one encoder pass per image);
    - `best_of_k_mse`: the best of `n_samples` random z ~ U(box) per image;
    - `random_z_mse`: a single random z per image (how far a typical sample is);
    - `mean_image_mse`: baseline, the training set's mean image for every state;
    - `sample_std`: mean per-pixel standard deviation over z at fixed s (latent usage).
    """
    generator.eval()
    encoder.eval()
    n = images.shape[0]
    recon = encoder_reconstruction_mse(generator, encoder, images, conditions)
    errs = []
    samples = []
    for _ in range(n_samples):
        z = _uniform(n, latent_dim, latent_bound, rng, images)
        out = generator(z, conditions)
        samples.append(out)
        errs.append((out - images).pow(2).mean(dim=(1, 2, 3)))
    err = torch.stack(errs)  # [k, n]
    stack = torch.stack(samples)  # [k, n, C, H, W]
    return {
        "recon_mse": recon,
        "best_of_k_mse": float(err.min(dim=0).values.mean()),
        "random_z_mse": float(err[0].mean()),
        "mean_image_mse": float((images - train_mean_image).pow(2).mean()),
        "sample_std": float(stack.std(dim=0).mean()),
        "n_images": float(n),
        "k": float(n_samples),
    }
