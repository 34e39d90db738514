"""Latent inversion (Assumption 1 check) on images a generator made itself."""

from __future__ import annotations

import pytest
import torch

from spvt_rl.models.discriminator import init_orthogonal_
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.trainers.inversion import InversionSettings, invert_latents

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _generator(latent_dim: int = 4) -> MLPGenerator:
    torch.manual_seed(0)
    return init_orthogonal_(MLPGenerator(latent_dim, 2, (1, 8, 16), hidden=(64, 64))).eval()


def test_inversion_recovers_latents_of_generated_images():
    g = _generator()
    rng = torch.Generator().manual_seed(1)
    z_true = (torch.rand(40, 4, generator=rng) * 2 - 1) * 0.8
    cond = torch.randn(40, 2, generator=rng)
    with torch.no_grad():
        images = g(z_true, cond)
    result = invert_latents(
        g, images, cond, 4, 0.8, InversionSettings(restarts=4, steps=200), rng=rng, progress=False
    )
    summary = result.summary()
    assert summary["mse_max"] < 1e-6
    assert summary["epsilon_linf"] < 5e-3
    assert result.z.abs().max() <= 0.8 + 1e-6  # projected onto the box
    assert torch.allclose(result.residual, images - g(result.z, cond), atol=1e-6)


def test_inversion_residual_is_positive_for_images_outside_the_range():
    g = _generator()
    rng = torch.Generator().manual_seed(2)
    cond = torch.randn(8, 2, generator=rng)
    images = torch.rand(8, 1, 8, 16, generator=rng) * 2 - 1  # noise: not generated
    result = invert_latents(
        g, images, cond, 4, 1.0, InversionSettings(restarts=2, steps=50), rng=rng, progress=False
    )
    s = result.summary()
    assert s["mse_mean"] > 0.05
    assert s["linf_q50"] <= s["linf_q90"] <= s["linf_max"] == s["epsilon_linf"]


def test_inversion_warm_start_and_input_errors():
    g = _generator()
    rng = torch.Generator().manual_seed(3)
    z_true = torch.rand(6, 4, generator=rng) * 2 - 1
    cond = torch.randn(6, 2, generator=rng)
    with torch.no_grad():
        images = g(z_true, cond)
    exact = invert_latents(
        g, images, cond, 4, 1.0, InversionSettings(restarts=1, steps=0), init=z_true, progress=False
    )
    assert exact.summary()["mse_max"] < 1e-12
    with pytest.raises(ValueError, match="init"):
        invert_latents(g, images, cond, 4, 1.0, init=z_true[:2], progress=False)
    with pytest.raises(ValueError, match="images"):
        invert_latents(g, images[:, 0], cond, 4, 1.0, progress=False)
