"""cGAN training: the orthogonality penalty, learning on a known generator's images, resume."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from spvt_rl.models.discriminator import ConditionalDiscriminator, LatentEncoder, init_orthogonal_
from spvt_rl.models.generator import AdditiveLatentGenerator, MLPGenerator
from spvt_rl.trainers.gan import (
    CGANTrainer,
    GANSettings,
    encoder_reconstruction_mse,
    latent_pixel_range,
    orthogonal_regularization,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


SHAPE = (1, 8, 16)


def _teacher_data(n: int, seed: int = 0):
    """Images of one fixed random generator (a stand-in camera); `seed` picks the samples."""
    torch.manual_seed(1234)
    teacher = init_orthogonal_(MLPGenerator(3, 2, SHAPE, hidden=(64, 64))).eval()
    with torch.no_grad():  # larger output layer: images that span most of [-1, 1]
        teacher.model[-2].weight.mul_(6.0)
    rng = torch.Generator().manual_seed(seed)
    cond = torch.rand(n, 2, generator=rng) * 2 - 1
    z = torch.rand(n, 3, generator=rng) * 2 - 1
    with torch.no_grad():
        return teacher(z, cond), cond


def _trainer(epochs: int, seed: int = 0, reconstruction: str = "encoder") -> CGANTrainer:
    torch.manual_seed(seed)
    g = init_orthogonal_(MLPGenerator(3, 2, SHAPE, hidden=(64, 64)))
    d = init_orthogonal_(ConditionalDiscriminator(SHAPE, 2, channels=8, hidden=64))
    e = init_orthogonal_(LatentEncoder(SHAPE, 2, 3, 1.0, channels=8, hidden=64))
    settings = GANSettings(epochs=epochs, batch_size=64, reconstruction=reconstruction)
    return CGANTrainer(g, d, e, 3, 1.0, settings, torch.Generator().manual_seed(seed))


def test_orthogonal_regularization_vanishes_on_orthogonal_weights():
    layer = nn.Linear(16, 8, bias=False)
    nn.init.orthogonal_(layer.weight)
    assert orthogonal_regularization(layer) < 1e-8
    with torch.no_grad():
        layer.weight.fill_(0.5)
    assert orthogonal_regularization(layer) > 1.0


def test_spectral_norm_on_every_discriminator_layer():
    d = ConditionalDiscriminator((1, 64, 64), 7)
    layers = [m for m in d.modules() if isinstance(m, nn.Linear | nn.Conv2d)]
    assert len(layers) >= 5
    assert all(hasattr(m, "parametrizations") and "weight" in m.parametrizations for m in layers)


def test_cgan_learns_a_known_generator():
    images, cond = _teacher_data(1024)
    val_images, val_cond = _teacher_data(128, seed=1)
    trainer = _trainer(epochs=8)
    before = encoder_reconstruction_mse(trainer.generator, trainer.encoder, val_images, val_cond)
    history = trainer.fit(
        images, cond, val_images=val_images, val_conditions=val_cond, progress=False
    )
    after = history[-1]["val_recon_mse"]
    mean_image_mse = float((val_images - images.mean(0)).pow(2).mean())
    assert len(history) == 8
    assert after < 0.75 * min(before, mean_image_mse)  # beats the untrained net and the mean image
    assert history[-1]["lr"] < history[0]["lr"]  # cosine schedule moves


def _latent_spread(generator: nn.Module, cond: torch.Tensor) -> float:
    """Mean per-pixel range of g(s, z) over 64 random z at each fixed condition."""
    rng = torch.Generator().manual_seed(7)
    z = torch.rand(64, cond.shape[0], 3, generator=rng) * 2 - 1
    with torch.no_grad():
        images = torch.stack([generator.eval()(z_i, cond) for z_i in z])
    return float((images.amax(0) - images.amin(0)).mean())


def test_random_z_reconstruction_makes_the_generator_ignore_z():
    """The authors' recipe (L1 on random-z fakes) trains g towards z-insensitive images; the
    encoder recipe keeps the teacher's z-variation."""
    images, cond = _teacher_data(1024)
    spreads = {}
    for mode in ("encoder", "random_z"):
        trainer = _trainer(epochs=6, reconstruction=mode)
        trainer.fit(images, cond, progress=False)
        spreads[mode] = _latent_spread(trainer.generator, cond[:32])
    assert spreads["random_z"] < 0.6 * spreads["encoder"], spreads
    with pytest.raises(ValueError, match="reconstruction"):
        GANSettings(reconstruction="median")


def test_cgan_rejects_bad_data():
    trainer = _trainer(epochs=1)
    images, cond = _teacher_data(64)
    with pytest.raises(ValueError, match="conditions"):
        trainer.fit(images, cond[:10], progress=False)
    images[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        trainer.fit(images, cond, progress=False)


def test_interrupted_training_resumes_to_the_same_weights(tmp_path, monkeypatch):
    images, cond = _teacher_data(256)
    straight = _trainer(epochs=3)
    straight.fit(images, cond, progress=False)

    ckpt = tmp_path / "train_state.pt"
    interrupted = _trainer(epochs=3)
    calls = {"n": 0}
    real_step = CGANTrainer.train_step

    def dying_step(self, real, c):
        calls["n"] += 1
        if calls["n"] > 5:  # dies during the second epoch (4 steps per epoch)
            raise KeyboardInterrupt
        return real_step(self, real, c)

    monkeypatch.setattr(CGANTrainer, "train_step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        interrupted.fit(images, cond, checkpoint_path=ckpt, progress=False)
    monkeypatch.setattr(CGANTrainer, "train_step", real_step)
    assert ckpt.is_file()

    resumed = _trainer(epochs=3)
    resumed.fit(images, cond, checkpoint_path=ckpt, progress=False)
    assert resumed.epoch == 3
    for (name, a), b in zip(
        straight.generator.state_dict().items(), resumed.generator.state_dict().values()
    ):
        assert torch.equal(a, b), name

    other = _trainer(epochs=5)
    with pytest.raises(ValueError, match="other GAN settings"):
        other.fit(images, cond, checkpoint_path=ckpt, progress=False)


def test_min_steps_raises_the_epochs_of_small_data_sets():
    images, cond = _teacher_data(64)
    trainer = _trainer(epochs=1)
    trainer.settings.min_steps = 7  # 64 images / batch 64 = 1 step per epoch
    trainer.settings.batch_size = 64
    history = trainer.fit(images, cond, progress=False)
    assert len(history) == 7 and trainer.step == 7


def test_latent_pixel_range_is_the_exact_range_of_the_latent_over_its_box():
    torch.manual_seed(0)
    g = AdditiveLatentGenerator(3, 2, SHAPE, hidden=(8,), scene_activation="none").eval()
    corners = torch.cartesian_prod(*[torch.tensor([-0.5, 0.5])] * 3)  # every box corner
    with torch.no_grad():
        images = g(corners, torch.zeros(len(corners), 2)).flatten(1)
    exact = float((images.amax(0) - images.amin(0)).mean())
    assert float(latent_pixel_range(g, 0.5)) == pytest.approx(exact, rel=1e-5)
    with pytest.raises(ValueError, match="additive generator"):
        latent_pixel_range(MLPGenerator(3, 2, SHAPE, hidden=(8,)), 1.0)


def test_latent_range_weight_shrinks_what_the_latent_moves():
    """The bound-width term in the cGAN loss: the same training with the weight on leaves the
    latent less of the image (a tighter bound through g), with the reconstruction still learnt."""
    images, cond = _teacher_data(512)
    ranges, recon = {}, {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        g = AdditiveLatentGenerator(3, 2, SHAPE, hidden=(64, 64), scene_activation="none")
        d = init_orthogonal_(ConditionalDiscriminator(SHAPE, 2, channels=8, hidden=64))
        e = init_orthogonal_(LatentEncoder(SHAPE, 2, 3, 1.0, channels=8, hidden=64))
        settings = GANSettings(epochs=6, batch_size=64, lr=5e-3, latent_range_weight=weight)
        trainer = CGANTrainer(g, d, e, 3, 1.0, settings, torch.Generator().manual_seed(0))
        history = trainer.fit(images, cond, progress=False)
        ranges[weight] = float(latent_pixel_range(g, 1.0))
        recon[weight] = encoder_reconstruction_mse(g, e, images[:128], cond[:128])
        assert (history[-1]["latent_range"] > 0) == (weight > 0)
    assert ranges[1.0] < 0.85 * ranges[0.0], ranges  # 1.51 -> 1.16 here
    mean_image_mse = float((images - images.mean(0)).pow(2).mean())
    assert recon[1.0] < mean_image_mse, recon
