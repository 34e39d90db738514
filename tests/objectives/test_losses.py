"""SafetyLoss and ImitationLoss: values, gradients, key remapping, TorchRL composition."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from spvt_rl.models.controller import MLPController
from spvt_rl.objectives import ImitationLoss, SafetyLoss
from spvt_rl.tasks.coupling import HeadingCoupledStep
from spvt_rl.verify.reach import reach
from tests.objectives.tiny_task import TinyLaneTask, tiny_models


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny matrices: one thread avoids oversubscription on the shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def setup():
    task = TinyLaneTask()
    gen, ctrl = tiny_models(0)
    states = task.sample_initial_states(12, torch.Generator().manual_seed(1))
    return task, gen, ctrl, states


@pytest.mark.parametrize("method", ["ibp", "crown-ibp", "crown"])
def test_safety_loss_matches_its_definition_and_reach(setup, method):
    task, gen, ctrl, states = setup
    loss = SafetyLoss(gen, ctrl, task, horizon=5, bounds=method)
    td = TensorDict({"state": states}, [12])
    out = loss(td)
    res = reach(gen, ctrl, task, states, states, 5, method)
    lo, hi = res.lower[-1], res.upper[-1]
    alive = res.propagated[-1]  # reach freezes unsafe samples; compare where it propagated
    sig_lo, sig_hi = out["sigma_lo"], out["sigma_hi"]
    assert torch.allclose(sig_lo[alive, 0], lo[alive, 0], atol=1e-5)
    assert torch.allclose(sig_hi[alive, 0], hi[alive, 0], atol=1e-5)
    per = (sig_hi.abs() + sig_lo.abs()).sum(-1) / 4
    assert out["loss_safety"].item() == pytest.approx(per.mean().item(), rel=1e-5)
    excess = torch.relu(sig_hi.abs() - 0.8) + torch.relu(sig_lo.abs() - 0.8)
    assert torch.allclose(out["eta"], per + excess.sum(-1), atol=1e-6)
    assert torch.equal(td["eta"], out["eta"])  # written back, like TorchRL's priority keys
    assert torch.equal(out["verified_steps"], res.verified_steps.clamp(min=0))


def test_safety_loss_bounds_contain_sampled_trajectories(setup):
    task, gen, ctrl, states = setup
    out = SafetyLoss(gen, ctrl, task, horizon=4, bounds="crown")(
        TensorDict({"state": states}, [12])
    )
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for _ in range(50):
            s = states
            for _ in range(4):
                z = task.sample_latent(12, g)
                s = task.step(s, ctrl(gen(z, task.condition(s))))
            assert (s[:, :1] >= out["sigma_lo"] - 1e-5).all()
            assert (s[:, :1] <= out["sigma_hi"] + 1e-5).all()


def test_safety_gradients_reach_the_controller_and_never_the_generator(setup):
    task, gen, ctrl, states = setup
    loss = SafetyLoss(gen, ctrl, task, horizon=4, bounds="crown")
    # the generator is not among the loss module's parameters at all
    loss_params = {id(p) for p in loss.parameters()}
    assert loss_params == {id(p) for p in ctrl.parameters()}
    loss(TensorDict({"state": states}, [12]))["loss_safety"].backward()
    grads = [p.grad for p in ctrl.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    assert all(p.grad is None for p in gen.parameters())
    assert all(not b.requires_grad for b in loss.generator.buffers())


def test_horizon_is_settable_and_validated(setup):
    task, gen, ctrl, states = setup
    loss = SafetyLoss(gen, ctrl, task, horizon=4, bounds="ibp")
    a = loss(TensorDict({"state": states}, [12]))["safety"]
    loss.horizon = 7
    b = loss(TensorDict({"state": states}, [12]))["safety"]
    assert loss.horizon == 7 and not torch.equal(a, b)
    with pytest.raises(ValueError, match="horizon"):
        loss.horizon = 1


def test_safety_loss_keys_are_remappable_and_inputs_checked(setup):
    task, gen, ctrl, states = setup
    loss = SafetyLoss(gen, ctrl, task, horizon=3, bounds="ibp")
    loss.set_keys(state=("initial", "s"), eta="hardness")
    td = TensorDict({("initial", "s"): states}, [12])
    out = loss(td)
    assert "hardness" in td.keys(include_nested=True) and out["loss_safety"].ndim == 0
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(nope="x")
    with pytest.raises(ValueError, match="shape"):
        loss(TensorDict({("initial", "s"): states[:, :1]}, [12]))
    with pytest.raises(KeyError, match="lacks"):
        SafetyLoss(gen, ctrl, task, horizon=3)(td)
    bn_ctrl = MLPController((1, 4, 4), 1, hidden=(8,), batchnorm=True).train()
    with pytest.raises(ValueError, match="eval mode"):
        SafetyLoss(gen, bn_ctrl, task, horizon=3)(TensorDict({"state": states}, [12]))


def test_imitation_loss_expert_and_anchor_targets(setup):
    task, gen, ctrl, states = setup
    td = TensorDict({"state": states}, [12])
    rng = torch.Generator().manual_seed(0)
    out = ImitationLoss(gen, ctrl, task, weight=0.25, generator_rng=rng)(td)
    z = task.sample_latent(12, torch.Generator().manual_seed(0))
    with torch.no_grad():
        mse = ((ctrl(gen(z, states)) - task.expert_output(states)) ** 2).mean()
    assert out["perf_mse"].item() == pytest.approx(mse.item(), rel=1e-5)
    assert out["loss_perf"].item() == pytest.approx(0.25 * mse.item(), rel=1e-5)
    # the anchor target: zero loss when training starts at the anchor itself
    same = ImitationLoss(gen, ctrl, task, target="anchor", anchor=ctrl)(td)
    assert same["perf_mse"].item() == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="anchor"):
        ImitationLoss(gen, ctrl, task, target="anchor")


def test_sum_of_losses_trains_the_controller(setup):
    """One Adam step on loss_perf + loss_safety; a few steps reduce the safety loss."""
    task, gen, ctrl, states = setup
    states = states * 0.1  # near the lane centre the loss is dominated by the box width
    safety = SafetyLoss(gen, ctrl, task, horizon=4, bounds="crown")
    perf = ImitationLoss(gen, ctrl, task, weight=0.25)
    opt = torch.optim.Adam(ctrl.parameters(), lr=1e-2)
    first = None
    for _ in range(15):
        td = TensorDict({"state": states}, [12])
        losses = safety(td).update(perf(td))
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()
        first = losses["safety"].item() if first is None else first
    final = safety(TensorDict({"state": states}, [12]))["safety"].item()
    assert final < 0.8 * first


def test_skip_saturated_keeps_the_loss_and_its_soundness(setup):
    """Saturated samples take the full action range: the same loss here, and still a bound."""
    task, gen, ctrl, states = setup
    with torch.no_grad():  # a controller with a huge gain saturates quickly on boxes
        ctrl.network[-2].weight.mul_(40.0)
    exact = SafetyLoss(gen, ctrl, task, horizon=6, bounds="crown")
    fast = SafetyLoss(gen, ctrl, task, horizon=6, bounds="crown", skip_saturated=True)
    a = exact(TensorDict({"state": states}, [12]))
    b = fast(TensorDict({"state": states}, [12]))
    assert (b["sigma_lo"] <= a["sigma_lo"] + 1e-6).all()  # never tighter than the pass
    assert (b["sigma_hi"] >= a["sigma_hi"] - 1e-6).all()
    assert b["safety"].item() == pytest.approx(a["safety"].item(), rel=1e-3)


class CoupledTinyLaneTask(HeadingCoupledStep, TinyLaneTask):
    """The tiny lane task with the bicycle tasks' coupled step."""


@pytest.mark.parametrize("skip_saturated", [False, True])
def test_coupled_safety_loss_matches_coupled_reach_and_trains(setup, skip_saturated):
    _, gen, ctrl, states = setup
    task = CoupledTinyLaneTask()
    # plain CROWN intermediates (the trainers' loss.bound_options): with intersected ones the
    # relaxation is not monotone in the bounds, and coupled <= plain below need not hold
    opts = {"intersect_intermediate": False}
    loss = SafetyLoss(gen, ctrl, task, horizon=5, bounds="crown", skip_saturated=skip_saturated,
                      bound_options=opts)  # fmt: skip
    plain = SafetyLoss(gen, ctrl, task, horizon=5, bounds="crown", coupled=False,
                       bound_options=opts)  # fmt: skip
    out = loss(TensorDict({"state": states}, [12]))
    res = reach(gen, ctrl, task, states, states, 5, "crown", **opts)
    alive = res.propagated[-1]
    assert alive.any()
    assert torch.allclose(out["sigma_lo"][alive, 0], res.lower[-1][alive, 0], atol=1e-5)
    assert torch.allclose(out["sigma_hi"][alive, 0], res.upper[-1][alive, 0], atol=1e-5)
    wide = plain(TensorDict({"state": states}, [12]))
    assert out["safety"].item() <= wide["safety"].item() + 1e-6
    g = torch.Generator().manual_seed(4)
    with torch.no_grad():  # sampled closed loops end inside the coupled step-K bounds
        for _ in range(30):
            s = states
            for _ in range(5):
                s = task.step(s, ctrl(gen(task.sample_latent(12, g), task.condition(s))))
            assert (s[:, :1] >= out["sigma_lo"] - 1e-5).all()
            assert (s[:, :1] <= out["sigma_hi"] + 1e-5).all()
    out["loss_safety"].backward()
    assert sum(float(p.grad.abs().sum()) for p in ctrl.parameters()) > 0
