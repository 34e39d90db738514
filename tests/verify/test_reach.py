"""Reachability soundness: sampled concrete closed loops stay inside the per-step boxes."""

from __future__ import annotations

import math

import pytest
import torch

from spvt_rl.verify.falsify import FalsifySettings, check_disjoint, falsify
from spvt_rl.verify.reach import action_bounds, reach

F64 = torch.float64
METHODS = ("ibp", "crown-ibp", "crown")


def _initial_boxes(task, n, seed, radius):
    g = torch.Generator().manual_seed(seed)
    centre = task.sample_initial_states(n, g).to(F64)
    r = torch.tensor(radius, dtype=F64)
    return centre - r, centre + r


def _sample_trajectories(gen, ctrl, task, lo, hi, K, m, seed, image_eps=0.0):
    """m concrete closed loops per initial box: random s0 in the box (corners included), one
    random z per step (half of them latent-box corners), images perturbed within image_eps.
    Returns states [K+1, m, B, n] and controller outputs [K, m, B, action_dim]."""
    g = torch.Generator().manual_seed(seed)
    B, n = lo.shape
    t = torch.rand(m, B, n, generator=g, dtype=F64)
    t[: m // 4] = t[: m // 4].round()  # corners of the initial box
    s = (lo + t * (hi - lo)).reshape(m * B, n)
    states, outputs = [s], []
    for _ in range(K):
        z = task.sample_latent(m * B, g, dtype=F64)
        z[: m * B // 2] = torch.sign(z[: m * B // 2]) * task.latent_bound
        with torch.no_grad():
            img = gen(z, task.condition(s))
        if image_eps:
            # a quarter each pushed along +-sign(d a / d image) (the worst case of a locally
            # linear controller), the rest random corners of the eps-box; clipped to [-1, 1]
            img = img.requires_grad_(True)
            (grad,) = torch.autograd.grad(ctrl(img).sum(), img)
            noise = torch.sign(torch.rand(img.shape, generator=g, dtype=F64) - 0.5)
            q = m * B // 4
            noise[:q], noise[q : 2 * q] = torch.sign(grad[:q]), -torch.sign(grad[q : 2 * q])
            img = (img.detach() + image_eps * noise).clamp(-1, 1)
        with torch.no_grad():
            a = ctrl(img)
            s = task.step(s, a)
        states.append(s)
        outputs.append(a)
    return (
        torch.stack(states).view(K + 1, m, B, n),
        torch.stack(outputs).view(K, m, B, -1),
    )


def _assert_inside(result, states, outputs):
    K = result.horizon
    for t in range(K + 1):
        mask = result.propagated[t]
        lo, hi = result.lower[t][mask], result.upper[t][mask]
        x = states[t][:, mask]
        assert ((x >= lo) & (x <= hi)).all(), f"step {t}: a sampled state left its box"
    for t in range(K):
        mask = result.propagated[t + 1]
        a = outputs[t][:, mask]
        alo, ahi = result.action_lower[t][mask], result.action_upper[t][mask]
        assert ((a >= alo) & (a <= ahi)).all(), f"step {t}: a sampled action left its box"


@pytest.mark.parametrize("method", METHODS)
def test_sampled_closed_loops_stay_inside_reach_boxes(toy_task, toy_models, method):
    gen, ctrl = toy_models
    lo, hi = _initial_boxes(toy_task, 24, seed=1, radius=[0.02, 0.005])
    mid = (lo[:8] + hi[:8]) / 2
    lo[:8], hi[:8] = mid, mid  # some point states too
    K = 8
    res = reach(gen, ctrl, toy_task, lo, hi, K, method)
    assert res.lower.shape == (K + 1, 24, 2) and res.verified_steps.shape == (24,)
    assert res.propagated[1:].any(), "nothing was propagated: the test would be vacuous"
    states, outputs = _sample_trajectories(gen, ctrl, toy_task, lo, hi, K, m=64, seed=2)
    _assert_inside(res, states, outputs)


def test_image_eps_boxes_contain_perturbed_closed_loops(toy_task, toy_models):
    gen, ctrl = toy_models
    lo, hi = _initial_boxes(toy_task, 16, seed=3, radius=[0.0, 0.0])
    K, eps = 6, 0.2
    res = reach(gen, ctrl, toy_task, lo, hi, K, "crown", image_eps=eps)
    plain = reach(gen, ctrl, toy_task, lo, hi, K, "crown")
    states, outputs = _sample_trajectories(gen, ctrl, toy_task, lo, hi, K, 64, 4, image_eps=eps)
    _assert_inside(res, states, outputs)
    both = res.propagated[1] & plain.propagated[1]
    widths = (res.action_upper[0] - res.action_lower[0])[both]
    assert (widths >= (plain.action_upper[0] - plain.action_lower[0])[both] - 1e-12).all()


def test_tighter_methods_verify_at_least_as_much(toy_task, toy_models):
    gen, ctrl = toy_models
    lo, hi = _initial_boxes(toy_task, 64, seed=5, radius=[0.0, 0.0])
    steps = {m: reach(gen, ctrl, toy_task, lo, hi, 10, m).verified_steps for m in METHODS}
    # CROWN output bounds are intersected with IBP's, so crown-ibp is never looser than ibp
    assert (steps["crown-ibp"] >= steps["ibp"]).all()
    assert steps["crown"].float().mean() >= steps["ibp"].float().mean()


def test_unsafe_samples_stop_and_their_boxes_freeze(toy_task, toy_models):
    gen, ctrl = toy_models
    s0 = torch.tensor([[0.0, 0.0], [0.79, 0.1], [0.95, 0.0]], dtype=F64)
    res = reach(gen, ctrl, toy_task, s0, s0, 5, "crown")
    assert res.verified_steps[1].item() == 0 and res.verified_steps[2].item() == -1
    assert res.propagated[:, 1].tolist() == [True, True, False, False, False, False]
    assert not res.propagated[1:, 2].any()
    for t in range(2, 6):  # frozen at the last computed (unsafe) box
        assert torch.equal(res.lower[t, 1], res.lower[1, 1])
    assert torch.isnan(res.action_lower[1:, 1]).all()


def test_reach_is_differentiable_when_asked(toy_task, toy_models):
    gen, ctrl = toy_models
    ctrl.requires_grad_(True)
    s0 = torch.tensor([[0.1, 0.02], [-0.2, 0.0]], dtype=F64)
    res = reach(gen, ctrl, toy_task, s0, s0, 4, "crown", keep_graph=True)
    (res.upper[-1, :, 0] - res.lower[-1, :, 0]).sum().backward()
    grads = [p.grad for p in ctrl.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)
    quiet = reach(gen, ctrl, toy_task, s0, s0, 4, "crown")
    assert not quiet.upper.requires_grad


def test_bad_inputs_are_clear_errors(toy_task, toy_models):
    gen, ctrl = toy_models
    s0 = torch.zeros(2, 2, dtype=F64)
    with pytest.raises(ValueError, match="unknown bound method"):
        reach(gen, ctrl, toy_task, s0, s0, 3, "zonotope")
    with pytest.raises(ValueError, match=r"\[B, 2\]"):
        reach(gen, ctrl, toy_task, s0[:, :1], s0[:, :1], 3)
    with pytest.raises(ValueError, match="lower > upper"):
        reach(gen, ctrl, toy_task, s0 + 1, s0, 3)
    ctrl.train()
    with pytest.raises(ValueError, match="eval mode"):
        reach(gen, ctrl, toy_task, s0, s0, 3)


def test_no_verified_state_is_falsified(toy_task, toy_models):
    """Verification and an aggressive falsifier on the same states never contradict."""
    gen, ctrl = toy_models
    lo, _ = _initial_boxes(toy_task, 32, seed=7, radius=[0.0, 0.0])
    lo[:8, 0] = lo[:8, 0].sign() * 0.7  # some states near the lane edge
    K = 8
    res = reach(gen, ctrl, toy_task, lo, lo, K, "crown")
    fal = falsify(gen, ctrl, toy_task, lo, K, FalsifySettings(samples=8, pgd_steps=8), seed=1)
    check_disjoint(res.verified_steps, fal.first_unsafe)
    assert (res.verified_steps == K).any() and (fal.first_unsafe >= 0).any()  # both non-trivial


@pytest.mark.reference
def test_authors_models_reach_boxes_contain_sampled_closed_loops(carla_reference_dir):
    from spvt_rl.tasks.carla_ref import CarlaReferenceTask

    task = CarlaReferenceTask(carla_reference_dir)
    gen = task.pretrained_generator().to(F64)
    ctrl = task.pretrained_anchor().to(F64)
    s0 = task.sample_initial_states(8, torch.Generator().manual_seed(0)).to(F64)
    K = 4
    res = reach(gen, ctrl, task, s0, s0, K, "crown")
    states, outputs = _sample_trajectories(gen, ctrl, task, s0, s0, K, m=128, seed=9)
    _assert_inside(res, states, outputs)


def test_image_eps_widening_is_exact_on_a_monotone_chain(toy_task, steered_models):
    """Steering a = tanh(3/16 sum(img)), every pixel tanh(sum z): the bound engine is exact
    here, so the eps-widened action bound must equal tanh(3 (tanh(-1.5) - eps)) exactly (a
    widening missing on either side, or a missing clip to [-1, 1], changes the number)."""
    gen, ctrl = steered_models
    s = torch.zeros(1, 2, dtype=F64)
    for eps, clipped in ((0.05, False), (0.2, True)):
        lo, hi = action_bounds(gen, ctrl, toy_task, s, s, "crown", image_eps=eps)
        pix = min(1.0, math.tanh(1.5) + eps)
        assert (pix == 1.0) == clipped
        assert lo.item() == pytest.approx(-math.tanh(3 * pix), abs=1e-9)
        assert hi.item() == pytest.approx(math.tanh(3 * pix), abs=1e-9)
