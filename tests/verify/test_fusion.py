"""The fused perception chain (`FusedPerceptionController`): equal to the plain composition,
a dense chain for the fast pass, sound bounds (Monte Carlo), the generic-pass bound up to
rounding, a fallback where its precondition fails, and gradients to the controller."""

from __future__ import annotations

import copy
import importlib

import pytest
import torch
from torch import nn

from spvt_rl.bounds import compute_bounds
from spvt_rl.bounds.chain import find_chain
from spvt_rl.bounds.graph import build_graph
from spvt_rl.models.closed_loop import (
    FusedPerceptionController,
    PerceptionController,
    fusion_refusal,
    perception_module,
    power_of_two_at_least,
    powers_of_two_at_least,
)
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import AdditiveLatentGenerator, MLPGenerator
from spvt_rl.objectives.safety import SafetyLoss
from spvt_rl.tasks.coupling import HeadingCoupledStep
from spvt_rl.verify.fusion import bound_composition, fusion_holds
from spvt_rl.verify.reach import reach
from tests.verify.conftest import ToyLaneTask

F64 = torch.float64


class CoupledToyLaneTask(HeadingCoupledStep, ToyLaneTask):
    """The toy lane task with the bicycle tasks' coupled step (input rows on the condition)."""


def additive_pair(
    seed: int = 0,
    scene: tuple[int, ...] = (16, 16),
    control: tuple[int, ...] = (16, 8),
    dtype: torch.dtype = F64,
) -> tuple[AdditiveLatentGenerator, MLPController]:
    torch.manual_seed(seed)
    gen = AdditiveLatentGenerator(
        3, 2, (1, 4, 4), hidden=scene, condition_scale=(2.0, 5.0), scene_activation="none"
    )
    ctrl = MLPController((1, 4, 4), 1, hidden=control)
    return gen.to(dtype).eval(), ctrl.to(dtype).eval()


def _boxes(n: int, bound: float, width: float, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    s = (torch.rand(n, 2, generator=g, dtype=F64) * 2 - 1) * torch.tensor([0.6, 0.12], dtype=F64)
    half = torch.full_like(s, width / 2)
    z = torch.full((n, 3), bound, dtype=F64)
    return (-z, s - half), (z, s + half)


def _samples(lower, upper, k: int, seed: int = 2):
    """k points of every box [k, B, ...] (corners included: z at +-b on half of them)."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for lo, hi in zip(lower, upper):
        u = torch.rand(k, *lo.shape, generator=g, dtype=lo.dtype)
        u[: k // 2] = u[: k // 2].round()
        out.append(lo + u * (hi - lo))
    return out


@pytest.mark.parametrize(
    "scene,control,bound",
    [((16, 16), (16, 8), 1.0), ((8,), (), 0.3), ((8, 8, 8), (8,), 0.8), ((16, 16), (16, 8), 3.0)],
)
def test_fused_equals_the_composition_and_is_a_dense_chain(scene, control, bound):
    gen, ctrl = additive_pair(scene=scene, control=control)
    fused = perception_module(gen, ctrl, bound)
    assert isinstance(fused, FusedPerceptionController)
    assert fused.latent_offset >= 2 * bound
    g = torch.Generator().manual_seed(0)
    z = (torch.rand(4000, 3, generator=g, dtype=F64) * 2 - 1) * bound
    z[:1000] = z[:1000].sign() * bound  # corners
    s = torch.randn(4000, 2, generator=g, dtype=F64)
    with torch.no_grad():
        assert torch.allclose(fused(z, s), fused.plain(z, s), rtol=0, atol=1e-12)
    probe = (z[:1], s[:1])
    assert find_chain(build_graph(fused, probe, F64, False)) is not None
    assert find_chain(build_graph(fused.plain, probe, F64, False)) is None


def test_offsets_are_powers_of_two_and_refusals_fall_back():
    assert [power_of_two_at_least(x) for x in (0.3, 0.5, 1.0, 1.6, 2.0, 3.0)] == [
        0.5, 0.5, 1.0, 2.0, 2.0, 4.0,
    ]  # fmt: skip
    gen, ctrl = additive_pair()
    assert fusion_refusal(gen, ctrl) is None
    tanh_gen = AdditiveLatentGenerator(3, 2, (1, 4, 4), hidden=(8,), scene_activation="tanh")
    bn_ctrl = MLPController((1, 4, 4), 1, hidden=(8,), batchnorm=True).eval()
    shallow = AdditiveLatentGenerator(3, 2, (1, 4, 4), hidden=(), scene_activation="none")
    for g, c in ((tanh_gen, ctrl.float()), (gen.float(), bn_ctrl), (shallow, ctrl.float())):
        assert fusion_refusal(g, c) is not None
        assert type(perception_module(g, c, 1.0)) is PerceptionController
    mlp = MLPGenerator(3, 2, (1, 4, 4), hidden=(8,))
    assert type(perception_module(mlp, ctrl.float(), 1.0)) is PerceptionController
    with pytest.raises(ValueError, match="power of two"):
        FusedPerceptionController(gen.float(), ctrl.float(), 1.0, pixel_offset=50.0)


@pytest.mark.parametrize("method", ["ibp", "crown-ibp", "crown", "alpha-crown"])
@pytest.mark.parametrize("width", [0.0, 0.02])
def test_fused_bounds_contain_sampled_outputs(method, width):
    gen, ctrl = additive_pair(seed=3)
    fused = perception_module(gen, ctrl, 1.0)
    lower, upper = _boxes(24, 1.0, width)
    assert bool(fusion_holds(fused, lower, upper).all())
    with torch.no_grad():
        lo, hi, _, _ = bound_composition(fused, lower, upper, method)
        z, s = _samples(lower, upper, 300)
        out = fused.plain(z.flatten(0, 1), s.flatten(0, 1)).view(300, 24, 1)
    assert ((out >= lo) & (out <= hi)).all()


@pytest.mark.parametrize("method", ["crown-ibp", "crown"])
@pytest.mark.parametrize("width", [0.0, 0.05])
@pytest.mark.parametrize("intersect", [False, True])
def test_fused_bound_is_the_generic_bound_up_to_rounding(method, width, intersect):
    gen, ctrl = additive_pair(seed=4, scene=(32, 32), control=(32, 16, 8))
    fused = perception_module(gen, ctrl, 1.0)
    lower, upper = _boxes(16, 1.0, width)
    opts = {"intersect_intermediate": intersect}
    with torch.no_grad():
        lo, hi, _, _ = bound_composition(fused, lower, upper, method, **opts)
        g_lo, g_hi = compute_bounds(fused.plain, lower, upper, method=method, **opts)
    assert (lo - g_lo).abs().max() <= 1e-9
    assert (hi - g_hi).abs().max() <= 1e-9


def _deep_pixel_pair():
    """Pixel 0 = -100 relu(d) + W_0 z: near -70 for d = 0.7, small for d <= 0; the controller
    leans on it, so a wrong pixel shows in the output."""
    gen, ctrl = additive_pair(seed=5, scene=(16,))
    with torch.no_grad():
        first, last = gen.scene[0], gen.scene[-1]
        first.weight[0] = torch.tensor([1.0, 0.0], dtype=F64)  # relu(2 d) (scale 2)
        first.bias[0] = 0.0
        last.weight[0].zero_()
        last.bias[0] = 0.0
        last.weight[0, 0] = -50.0
        ctrl.network[0].weight[:, 0] = -0.05
    return gen, ctrl


def test_pixel_offsets_fit_the_image_bound_and_too_small_ones_fail_the_check():
    gen, ctrl = _deep_pixel_pair()
    fused = perception_module(gen, ctrl, 1.0, pixel_offset=64.0)
    lower, upper = _boxes(12, 1.0, 0.01)
    lower[1][:6, 0], upper[1][:6, 0] = 0.70, 0.71
    z, s = _samples(lower, upper, 200)
    z, s = z.flatten(0, 1), s.flatten(0, 1)
    with torch.no_grad():
        image_lo, _ = compute_bounds(gen, lower, upper, method="ibp")
        truth = fused.plain(z, s).view(200, 12, 1)
        # offsets 64 < 70: the fused chain is another function there, and the check says so
        assert fused.holds(lower[0], image_lo).tolist() == [False] * 6 + [True] * 6
        assert (fused(z, s).view(200, 12, 1)[:, :6] - truth[:, :6]).abs().max() > 1e-3
        fused.fit_pixel_offsets(image_lo)
        offset = fused.pixel_offset
        assert torch.equal(offset, powers_of_two_at_least(offset))  # exact powers of two
        assert (offset >= -image_lo.flatten(1).amin(0)).all() and offset[0] >= 128
        assert bool(fused.holds(lower[0], image_lo).all())
        assert torch.allclose(fused(z, s), fused.plain(z, s), rtol=0, atol=1e-12)
        lo, hi, _, _ = bound_composition(fused, lower, upper, "crown")
        assert ((truth >= lo) & (truth <= hi)).all()
        g_lo, g_hi = compute_bounds(fused.plain, lower, upper, method="crown")
        assert (lo - g_lo).abs().max() <= 1e-9 and (hi - g_hi).abs().max() <= 1e-9


def test_a_box_that_breaks_the_precondition_is_bounded_without_fusion():
    """A fused chain built for the latent box [-0.5, 0.5] (C = 1) is another function where
    z < -1: those boxes take the plain pass, the others the fused one."""
    gen, ctrl = additive_pair(seed=5)
    fused = perception_module(gen, ctrl, 0.5)
    assert fused.latent_offset == 1.0
    lower, upper = _boxes(12, 0.5, 0.01)
    lower[0][:6], upper[0][:6] = -1.5, 1.5
    assert fusion_holds(fused, lower, upper).tolist() == [False] * 6 + [True] * 6
    z, s = _samples(lower, upper, 200)
    z, s = z.flatten(0, 1), s.flatten(0, 1)
    with torch.no_grad():
        truth = fused.plain(z, s).view(200, 12, 1)
        assert (fused(z, s).view(200, 12, 1)[:, :6] - truth[:, :6]).abs().max() > 1e-3
        for method in ("crown", "alpha-crown"):
            lo, hi, _, _ = bound_composition(fused, lower, upper, method)
            assert ((truth >= lo) & (truth <= hi)).all()
            g_lo, g_hi = compute_bounds(fused.plain, lower, upper, method=method)
            assert torch.equal(lo[:6], g_lo[:6]) and torch.equal(hi[:6], g_hi[:6])
            if method == "crown":
                assert (lo[6:] - g_lo[6:]).abs().max() <= 1e-9
                assert (hi[6:] - g_hi[6:]).abs().max() <= 1e-9


def test_reach_with_the_fused_chain_matches_the_plain_composition(monkeypatch):
    task = CoupledToyLaneTask()
    task.latent_bound = 1.0
    gen, ctrl = additive_pair(seed=6)
    with torch.no_grad():  # a steering that leans on d and psi, so some states verify
        ctrl.network[-2].weight.mul_(0.3)
    g = torch.Generator().manual_seed(0)
    s0 = (torch.rand(16, 2, generator=g, dtype=F64) * 2 - 1) * torch.tensor([0.79, 0.2])
    assert isinstance(perception_module(gen, ctrl, task.latent_bound), FusedPerceptionController)
    fused = reach(gen, ctrl, task, s0, s0, 12, "crown")
    reach_module = importlib.import_module("spvt_rl.verify.reach")
    monkeypatch.setattr(
        reach_module, "perception_module", lambda g, c, b: PerceptionController(g, c)
    )
    plain = reach(gen, ctrl, task, s0, s0, 12, "crown")
    assert torch.equal(fused.verified_steps, plain.verified_steps)
    assert 0 < int(fused.verified_steps.sum()) < 12 * 16  # some steps verify, not all
    mask = fused.propagated
    assert torch.equal(mask, plain.propagated)
    assert (fused.lower - plain.lower)[mask].abs().max() <= 1e-9
    assert (fused.upper - plain.upper)[mask].abs().max() <= 1e-9


def test_safety_loss_trains_the_controller_through_the_fused_chain():
    task = CoupledToyLaneTask()
    gen, ctrl = additive_pair(seed=7)
    loss = SafetyLoss(gen, ctrl, task, horizon=3, bounds="crown")
    assert isinstance(loss.reach._composed[0], FusedPerceptionController)
    states = (torch.rand(8, 2, dtype=F64) * 2 - 1) * torch.tensor([0.5, 0.1], dtype=F64)
    from tensordict import TensorDict

    td = TensorDict({"state": states}, batch_size=[8])
    loss(td)["loss_safety"].backward()
    fused_grads = [p.grad.clone() for p in ctrl.parameters()]
    assert all(torch.isfinite(gr).all() for gr in fused_grads)
    assert any(gr.abs().sum() > 0 for gr in fused_grads)
    ctrl.zero_grad()
    loss.reach._composed = (PerceptionController(loss.generator, ctrl),)
    loss(td.clone())["loss_safety"].backward()
    for a, p in zip(fused_grads, ctrl.parameters()):
        assert torch.allclose(a, p.grad, rtol=1e-6, atol=1e-9)
    assert not any(isinstance(m, nn.Parameter) for m in loss.generator.parameters())


def test_float32_boxes_take_the_fused_pass_in_float64_rounded_outward():
    """float32 boxes: the fused pass runs in float64 (its larger terms would widen float32
    rounding budgets) and comes back rounded outward: inside the float32 generic bound, and
    around the float64 one."""
    gen, ctrl = additive_pair(seed=8, scene=(32, 32), control=(32, 16, 8), dtype=torch.float32)
    fused = perception_module(gen, ctrl, 1.0)
    lower, upper = _boxes(16, 1.0, 0.02)
    lo32 = tuple(t.float() for t in lower)
    hi32 = tuple(t.float() for t in upper)
    with torch.no_grad():
        lo, hi, _, _ = bound_composition(fused, lo32, hi32, "crown")
        assert lo.dtype == hi.dtype == torch.float32
        g_lo, g_hi = compute_bounds(fused.plain, lo32, hi32, method="crown")
        assert (lo >= g_lo).all() and (hi <= g_hi).all()
        w_lo, w_hi, _, _ = bound_composition(
            fused, tuple(t.double() for t in lo32), tuple(t.double() for t in hi32), "crown"
        )
        assert (lo.double() <= w_lo).all() and (hi.double() >= w_hi).all()
        z, s = _samples(lo32, hi32, 300)
        real = PerceptionController(copy.deepcopy(gen).double(), copy.deepcopy(ctrl).double())
        out = real(z.flatten(0, 1).double(), s.flatten(0, 1).double()).view(300, 16, 1)
    assert ((out >= lo) & (out <= hi)).all()  # the float32 weights, evaluated in float64
