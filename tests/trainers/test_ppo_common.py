"""PPO building blocks: the actor's mode is the verified controller; one update on the real env."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from spvt_rl.models.controller import MLPController
from spvt_rl.tasks import make_task
from spvt_rl.tasks.env import SPVTEnv
from spvt_rl.trainers.ppo_common import make_collector, make_ppo_modules, ppo_update

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _modules(task):
    torch.manual_seed(0)
    ctrl = MLPController(task.image_shape, task.action_dim, hidden=(32, 16))
    return make_ppo_modules(ctrl, task.action_dim, task.state_dim, critic_hidden=(32,))


def test_actor_mode_is_the_controller_output_and_samples_stay_in_the_box():
    task = make_task({"name": "lane"})
    modules = _modules(task)
    image = torch.rand(64, *task.image_shape) * 2 - 1
    td = TensorDict({"image": image}, batch_size=[64])
    with set_interaction_type(InteractionType.MODE):
        mode = modules.actor(td.clone())["action"]
    expected = modules.controller(image)
    assert torch.allclose(mode, expected, atol=1e-6)
    with set_interaction_type(InteractionType.RANDOM):
        sampled = modules.actor(td.clone())
    assert sampled["action"].abs().max() <= 1.0
    assert not torch.allclose(sampled["action"], expected)  # exploration around the mode
    assert torch.isfinite(sampled["action_log_prob"]).all()


def test_one_ppo_update_on_the_lane_env_with_an_extra_loss():
    task = make_task({"name": "lane"})
    modules = _modules(task)
    env = SPVTEnv(task, batch_size=2, seed=0)
    collector = make_collector(env, modules.actor, frames_per_batch=16, total_frames=16)
    optimizer = torch.optim.Adam(modules.loss.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in modules.controller.parameters()]
    calls = []

    def extra(mb):
        calls.append(mb.numel())
        return modules.controller(mb["image"]).pow(2).mean() * 0.0 + 0.5

    for batch in collector:
        assert batch.numel() == 16 and "state" in batch
        losses = ppo_update(batch, modules, optimizer, epochs=2, minibatch_size=8, extra_loss=extra)
    collector.shutdown()
    env.close()
    assert {"loss_objective", "loss_critic", "loss_extra"} <= set(losses)
    assert calls == [8, 8, 8, 8]  # 2 epochs x 2 minibatches
    after = list(modules.controller.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))
