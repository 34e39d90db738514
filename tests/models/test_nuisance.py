"""Latent-invariant controllers: with an additive generator, a projected first layer makes the
action independent of z on generated images, and CROWN's bound over the latent box proves it."""

from __future__ import annotations

import pytest
import torch

from spvt_rl.bounds import compute_bounds
from spvt_rl.models.closed_loop import PerceptionController
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import AdditiveLatentGenerator, MLPGenerator
from spvt_rl.models.nuisance import LatentProjection, LatentWidthPenalty, first_linear
from spvt_rl.trainers.curriculum import Curriculum
from spvt_rl.trainers.imitation import ImitationSettings, ImitationTrainer
from spvt_rl.trainers.supervised import AdaptiveSettings, SupervisedSettings, SupervisedSPVT
from tests.objectives.tiny_task import TinyLaneTask


def _models(seed: int = 0):
    torch.manual_seed(seed)
    gen = AdditiveLatentGenerator(3, 2, (1, 4, 4), hidden=(16, 16), condition_scale=(2.0, 5.0))
    ctrl = MLPController((1, 4, 4), 1, hidden=(16, 8))
    return gen.eval(), ctrl.eval()


def _crown_over_latent_box(gen, ctrl, s):
    """CROWN's action box of ctrl(gen(z, s)) over z in [-1, 1]^3 at the point conditions s."""
    z_one = torch.ones(s.shape[0], 3, dtype=s.dtype)
    with torch.no_grad():
        return compute_bounds(
            PerceptionController(gen, ctrl), (-z_one, s), (z_one, s), method="crown"
        )


def test_additive_generator_is_affine_in_the_latent():
    gen, _ = _models()
    s = torch.randn(5, 2)
    z1, z2 = torch.rand(5, 3) * 2 - 1, torch.rand(5, 3) * 2 - 1
    with torch.no_grad():
        mid = gen((z1 + z2) / 2, s)
        both = (gen(z1, s) + gen(z2, s)) / 2
    assert torch.allclose(mid, both, atol=1e-6)


def test_projection_makes_the_action_latent_invariant_and_crown_proves_it():
    gen, ctrl = _models()
    projection = LatentProjection(gen)
    assert projection.leakage(ctrl) > 1e-2
    projection.project_(ctrl)
    assert projection.leakage(ctrl) < 1e-5
    s = torch.randn(6, 2, dtype=torch.float64)
    z = torch.rand(64, 6, 3, dtype=torch.float64) * 2 - 1
    g64, c64 = gen.double(), ctrl.double()
    with torch.no_grad():
        actions = torch.stack([c64(g64(z[i], s)) for i in range(64)])
    assert float((actions.max(0).values - actions.min(0).values).max()) < 1e-5
    lo, hi = _crown_over_latent_box(g64, c64, s)
    assert bool(((actions >= lo) & (actions <= hi)).all())  # containment
    assert float((hi - lo).max()) < 1e-4  # the bound sees the invariance


def test_unprojected_controller_gets_a_wide_bound():
    gen, ctrl = _models()
    s = torch.randn(6, 2, dtype=torch.float64)
    lo, hi = _crown_over_latent_box(gen.double(), ctrl.double(), s)
    assert float((hi - lo).max()) > 1e-2


def test_projection_refuses_a_generator_without_additive_latent():
    gen = MLPGenerator(3, 2, (1, 4, 4), hidden=(16,))
    with pytest.raises(ValueError, match="additive generator"):
        LatentProjection(gen)


def test_projection_refuses_a_controller_of_another_image_size():
    gen, _ = _models()
    other = MLPController((1, 2, 4), 1, hidden=(4,))
    with pytest.raises(ValueError, match="8 inputs"):
        LatentProjection(gen).project_(other)


def test_spvt_with_project_latent_keeps_the_controller_invariant(tmp_path):
    torch.set_num_threads(1)
    task = TinyLaneTask()
    gen, anchor = _models(1)
    settings = SupervisedSettings(
        epochs=2, batch_size=8, batches_per_epoch=2, lr=1e-2, lr_final=1e-3, bounds="crown",
        project_latent=True, progress=False,
    )  # fmt: skip
    adaptive = AdaptiveSettings(s0_size=32, capacity=8, warmup_epochs=1, hard_fraction=0.25)
    trainer = SupervisedSPVT(
        task, gen, anchor, settings, adaptive, Curriculum(total=2, k_start=2, k_end=3),
        task.sample_initial_states, seed=0, checkpoint=tmp_path / "ckpt.pt",
    )  # fmt: skip
    trained = trainer.fit()
    projection = LatentProjection(gen)
    assert projection.leakage(anchor) > 1e-2
    assert projection.leakage(trained) < 1e-5
    assert not torch.equal(trained.network[0].weight, anchor.network[0].weight)


def test_latent_width_is_the_exact_first_layer_range_over_the_latent_box():
    gen, ctrl = _models()
    penalty = LatentWidthPenalty(gen, latent_bound=1.0, weight=1.0)
    s = torch.randn(1, 2)
    corners = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0])] * 3)  # every vertex of the box
    with torch.no_grad():
        pre = first_linear(ctrl)(gen(corners, s.expand(8, 2)).flatten(1))
    sampled = (pre.max(0).values - pre.min(0).values).mean()
    assert float(penalty.width(ctrl).detach()) == pytest.approx(float(sampled), rel=1e-4)
    LatentProjection(gen).project_(ctrl)
    assert float(penalty.width(ctrl).detach()) < 1e-5


def test_imitation_with_the_width_penalty_trades_width_for_mse():
    gen, _ = _models()
    torch.manual_seed(1)
    images = torch.rand(256, 1, 4, 4) * 2 - 1
    targets = torch.tanh(images.flatten(1) @ torch.randn(16, 1))
    widths = []
    for weight in (0.0, 0.1):
        torch.manual_seed(2)
        ctrl = MLPController((1, 4, 4), 1, hidden=(16, 8))
        penalty = LatentWidthPenalty(gen, 1.0, weight) if weight else None
        trainer = ImitationTrainer(
            ctrl, ImitationSettings(epochs=30, batch_size=64, lr=3e-3, val_fraction=0.0),
            torch.Generator().manual_seed(0), penalty=penalty,
        )  # fmt: skip
        trainer.fit(images, targets, progress=False)
        widths.append(float(LatentWidthPenalty(gen, 1.0, 1.0).width(ctrl).detach()))
    assert widths[1] < 0.5 * widths[0]


def test_latent_width_penalty_refuses_a_negative_weight_and_a_plain_generator():
    gen, _ = _models()
    with pytest.raises(ValueError, match=">= 0"):
        LatentWidthPenalty(gen, 1.0, -1.0)
    with pytest.raises(ValueError, match="additive generator"):
        LatentWidthPenalty(MLPGenerator(3, 2, (1, 4, 4), hidden=(8,)), 1.0, 1.0)
