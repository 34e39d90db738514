"""SafetyLoss beside TorchRL's ClipPPOLoss: one optimiser step on the sum of their losses."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from spvt_rl.objectives import SafetyLoss
from spvt_rl.trainers.ppo_common import loss_total, make_ppo_modules
from spvt_rl.trainers.ppo_safety import PPOSafetySettings
from spvt_rl.trainers.settings import settings_from
from tests.objectives.tiny_task import TinyLaneTask, tiny_models


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _ppo_minibatch(task, gen, modules, n=16, seed=0):
    """A minibatch as the collector + GAE would hand it to ClipPPOLoss (images from g)."""
    g = torch.Generator().manual_seed(seed)
    states = task.sample_initial_states(n, g)
    with torch.no_grad():
        image = gen(task.sample_latent(n, g), task.condition(states))
        td = TensorDict({"image": image, "state": states}, [n])
        modules.actor(td)  # samples "action" and writes "action_log_prob"
    td.set("advantage", torch.randn(n, 1, generator=g))
    td.set("value_target", torch.randn(n, 1, generator=g))
    return td


def _grads(module):
    return [p.grad.detach().clone() if p.grad is not None else None for p in module.parameters()]


def test_safety_loss_and_clip_ppo_loss_step_together():
    task = TinyLaneTask()
    gen, ctrl = tiny_models(0)
    modules = make_ppo_modules(ctrl, task.action_dim, task.state_dim, critic_hidden=(8,))
    safety = SafetyLoss(gen, ctrl, task, horizon=4, bounds="crown", weight=0.5)
    optimizer = torch.optim.Adam(modules.loss.parameters(), lr=1e-3)
    mb = _ppo_minibatch(task, gen, modules)
    states = TensorDict({"state": task.sample_initial_states(8, torch.Generator())}, [8])

    # the controller's parameters are the very tensors ClipPPOLoss optimises
    ppo_ids = {id(p) for p in modules.loss.parameters()}
    assert all(id(p) in ppo_ids for p in ctrl.parameters())

    optimizer.zero_grad()
    loss_total(modules.loss(mb)).backward()
    g_ppo = _grads(ctrl)
    optimizer.zero_grad()
    safety(states.clone())["loss_safety"].backward()
    g_safe = _grads(ctrl)

    optimizer.zero_grad()
    losses = modules.loss(mb).update(safety(states.clone()))
    assert {"loss_objective", "loss_critic", "loss_safety"} <= set(losses.keys())
    before = [p.detach().clone() for p in ctrl.parameters()]
    loss_total(losses).backward()
    for a, b, total in zip(g_ppo, g_safe, _grads(ctrl)):
        assert torch.allclose(total, a + b, atol=1e-6)  # both losses reach the controller
    assert any(float(b.abs().sum()) > 0 for b in g_safe)
    optimizer.step()
    assert any(not torch.equal(b, p) for b, p in zip(before, ctrl.parameters()))
    assert all(p.grad is None for p in gen.parameters())


def test_ppo_settings_validate_and_count_updates():
    s = PPOSafetySettings(total_steps=100_000, frames_per_batch=1000)
    assert s.updates == 100 and s.ppo_epochs == 20 and s.safety_batch_size == 32
    with pytest.raises(ValueError, match="frames_per_batch"):
        PPOSafetySettings(total_steps=10, frames_per_batch=100)
    with pytest.raises(ValueError, match="obs"):
        PPOSafetySettings(obs="lidar")
    # from config values: lists become the tuples the fields want, a wrong type is named
    s = settings_from(PPOSafetySettings, {"critic_hidden": [8, 8], "lr": 1, "foo": 3})
    assert s.critic_hidden == (8, 8) and s.lr == 1.0 and isinstance(s.lr, float)
    with pytest.raises(TypeError, match=r"PPOSafetySettings\.ppo_epochs must be int"):
        settings_from(PPOSafetySettings, {"ppo_epochs": "20"})


def _ppo_trainer(tmp_path, **overrides):
    from spvt_rl.trainers.curriculum import Curriculum
    from spvt_rl.trainers.ppo_safety import PPOSafetySPVT
    from spvt_rl.trainers.supervised import AdaptiveSettings

    task = TinyLaneTask()
    gen, anchor = tiny_models(0)
    values = {
        "total_steps": 96, "frames_per_batch": 32, "ppo_epochs": 2, "minibatch_size": 16,
        "safety_batch_size": 4, "num_envs": 4, "obs": "generator", "bounds": "crown",
        "critic_hidden": (8,), "progress": False, **overrides,
    }  # fmt: skip
    settings = settings_from(PPOSafetySettings, values)
    adaptive = AdaptiveSettings(s0_size=32, capacity=8, warmup_epochs=1, hard_fraction=0.25)
    cur = Curriculum(total=settings.updates, k_start=2, k_end=4, ramp_fraction=1.0)
    return PPOSafetySPVT(
        task, gen, anchor, settings, adaptive, cur, task.sample_initial_states, seed=0,
        checkpoint=tmp_path / "ppo.pt",
    )  # fmt: skip


def test_ppo_safety_smoke_run_updates_checkpoints_and_resumes(tmp_path):
    trainer = _ppo_trainer(tmp_path)
    anchor_params = [p.detach().clone() for p in trainer.controller.parameters()]
    trainer.fit(stop_after=2)
    assert trainer.batches_done == 2 and trainer.frames == 64
    assert [h["K"] for h in trainer.history] == [2, 3]
    assert all(h["safety"] > 0 for h in trainer.history)
    assert trainer.data.hard_size > 0  # safety minibatches fed S_A
    assert any(
        not torch.equal(a, p) for a, p in zip(anchor_params, trainer.controller.parameters())
    )
    resumed = _ppo_trainer(tmp_path)
    assert resumed.resume_from(tmp_path / "ppo.pt") and resumed.batches_done == 2
    for a, b in zip(trainer.controller.parameters(), resumed.controller.parameters()):
        assert torch.equal(a, b)
    resumed.fit()
    assert resumed.finished and resumed.history[-1]["K"] == 4
