"""The diffusion generator ablation: sound bounds through every denoising step, a fit that
learns, and a checkpoint that rebuilds the same module."""

from __future__ import annotations

import itertools

import pytest
import torch

from spvt_rl.bounds import compute_bounds
from spvt_rl.models.checkpoint import load_module, save_checkpoint
from spvt_rl.models.controller import MLPController
from spvt_rl.models.diffusion import DiffusionGenerator, cosine_alpha_bar
from spvt_rl.trainers.diffusion import DiffusionSettings, denoise_loss, fit_diffusion

F64 = torch.float64


class Loop(torch.nn.Module):
    def __init__(self, g, c):
        super().__init__()
        self.g, self.c = g, c

    def forward(self, z, cond):
        return self.c(self.g(z, cond))


def test_schedule_runs_from_clean_to_noise():
    abar = cosine_alpha_bar(4)
    assert abar[0] == 1.0 and abar[-1] == pytest.approx(1e-4)
    assert all(a > b for a, b in itertools.pairwise(abar))


@pytest.mark.parametrize("method", ["ibp", "crown"])
@pytest.mark.parametrize("radius", [0.02, 0.3])
def test_bounds_through_the_denoising_steps_contain_samples(method, radius):
    torch.manual_seed(0)
    g = DiffusionGenerator(5, 3, (1, 4, 6), hidden=(16, 16), steps=3).to(F64).eval()
    c = MLPController((1, 4, 6), 1, hidden=(16, 8)).to(F64).eval()
    loop = Loop(g, c)
    z_hi = torch.full((6, 5), radius, dtype=F64)
    cond = torch.rand(6, 3, dtype=F64)
    lo, hi = compute_bounds(loop, [-z_hi, cond], [z_hi, cond], method=method)
    img_lo, img_hi = compute_bounds(g, [-z_hi, cond], [z_hi, cond], method=method)
    m = 4000
    z = (2 * torch.rand(m, 6, 5, dtype=F64) - 1) * radius
    z[: m // 4] = z[: m // 4].sign() * radius  # box corners
    z, conds = z.reshape(-1, 5), cond.repeat(m, 1)
    with torch.no_grad():
        out, img = loop(z, conds), g(z, conds)
    assert ((out >= lo.repeat(m, 1)) & (out <= hi.repeat(m, 1))).all()
    assert ((img >= img_lo.repeat(m, 1, 1, 1)) & (img <= img_hi.repeat(m, 1, 1, 1))).all()


def test_fit_learns_and_the_checkpoint_rebuilds_it(tmp_path):
    torch.manual_seed(1)
    g = DiffusionGenerator(4, 2, (1, 3, 3), hidden=(32,), steps=3)
    cond = torch.rand(256, 2) * 2 - 1
    images = torch.tanh(cond[:, :1, None, None] * torch.linspace(-1, 1, 9).view(1, 1, 3, 3))
    rng = torch.Generator().manual_seed(0)
    before = float(denoise_loss(g, images, cond, 1.0, torch.Generator().manual_seed(5)))
    settings = DiffusionSettings(epochs=30, batch_size=64, lr=3e-3, lr_min=1e-4)
    history = fit_diffusion(
        g, images, cond, 1.0, settings, rng, val_images=images, val_conditions=cond,
        progress=False,
    )  # fmt: skip
    after = float(denoise_loss(g, images, cond, 1.0, torch.Generator().manual_seed(5)))
    assert len(history) == 30 and after < 0.2 * before
    with torch.no_grad():
        err = (g.eval()(torch.zeros(256, 4), cond) - images).abs().mean()
    assert err < 0.15  # the sampler turns psi(0) into the conditional image
    arch = {"kind": "diffusion_generator", "latent_dim": 4, "condition_dim": 2,
            "image_shape": [1, 3, 3], "hidden": [32], "steps": 3}  # fmt: skip
    save_checkpoint(tmp_path / "g.pt", g, arch)
    again = load_module(tmp_path / "g.pt")
    z = torch.rand(5, 4)
    torch.testing.assert_close(again(z, cond[:5]), g(z, cond[:5]))
