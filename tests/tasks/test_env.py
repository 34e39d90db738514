"""SPVTEnv: TorchRL specs, collectors, per-env resets, termination and truncation."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from spvt_rl.models.generator import MLPGenerator
from spvt_rl.tasks import make_task
from spvt_rl.tasks.env import SPVTEnv, make_task_env
from spvt_rl.tasks.generator_obs import GeneratorObservation

NAMES = ("taxi", "lane", "minicity", "drone")


def _generator(task, hidden=(16,)):
    torch.manual_seed(0)
    return MLPGenerator(task.latent_dim, task.condition_dim, task.image_shape, hidden=hidden)


@pytest.mark.parametrize("name", NAMES)
def test_camera_env_specs_and_collector(name):
    task = make_task({"name": name})
    env = SPVTEnv(task, obs="camera", batch_size=[2], seed=0)
    check_env_specs(env, seed=1)
    collector = Collector(env, None, frames_per_batch=8, total_frames=16)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[-1]
    assert batch["next", "image"].shape == (2, 4, *task.image_shape)
    assert batch["next", "state"].shape == (2, 4, task.state_dim)
    assert batch["action"].abs().max() <= 1
    assert torch.isfinite(batch["next", "reward"]).all()
    env.close()


@pytest.mark.parametrize("name", ("lane", "drone"))
def test_generator_env_specs_and_fresh_latent_per_step(name):
    task = make_task({"name": name})
    g = _generator(task)
    env = make_task_env(task, 3, obs="generator", generator=g, seed=0)
    assert isinstance(env.transform, GeneratorObservation)
    check_env_specs(env, seed=2)
    td = env.reset()
    # the image is g(z, condition(state)) for some z in the latent box: at z = 0 it is not
    with torch.no_grad():
        at_zero = g(torch.zeros(3, task.latent_dim), task.condition(td["state"]))
    assert not torch.allclose(td["image"], at_zero)
    # holding the state (zero steering on a 0-heading car) the next image uses a fresh z
    if name == "lane":
        state = td["state"].clone()
        state[:, 1] = 0.0
        td = env.reset(TensorDict({"state": state}, batch_size=[3]), set_state=True)
        nxt = env.step(td.set("action", torch.zeros(3, 1)))["next"]
        assert torch.allclose(nxt["state"], state, atol=1e-6)
        assert not torch.allclose(nxt["image"], td["image"])


def test_generator_checks():
    task = make_task({"name": "taxi"})
    with pytest.raises(ValueError, match="needs a generator"):
        make_task_env(task, 1, obs="generator")
    with pytest.raises(ValueError, match="only used with"):
        make_task_env(task, 1, obs="camera", generator=_generator(task))
    with pytest.raises(ValueError, match="obs must be"):
        SPVTEnv(task, obs="pixels")
    with pytest.raises(ValueError, match="make_task_env"):
        SPVTEnv(task, obs="generator")
    wrong = MLPGenerator(task.latent_dim, task.condition_dim, (1, 4, 4), hidden=(8,))
    with pytest.raises(ValueError, match="makes images"):
        make_task_env(task, 1, obs="generator", generator=wrong)
    with pytest.raises(ValueError, match="does not accept"):
        make_task_env(
            task, 1, obs="generator", generator=MLPGenerator(3, 2, task.image_shape, (8,))
        )
    with pytest.raises(TypeError, match="generator module"):
        GeneratorObservation(_generator(task), task)


def test_truncation_at_episode_length_and_seeded_rollouts():
    task = make_task({"name": "taxi"})
    env = make_task_env(task, 2, obs="generator", generator=_generator(task), seed=5, max_steps=3)
    rollout = env.rollout(3, break_when_any_done=False)
    assert rollout["next", "truncated"][:, :2].sum() == 0
    assert rollout["next", "truncated"][:, 2].all() and rollout["next", "done"][:, 2].all()
    assert not rollout["next", "terminated"].any()
    again = make_task_env(
        task, 2, obs="generator", generator=_generator(task), seed=5, max_steps=3
    ).rollout(3, break_when_any_done=False)
    assert torch.equal(rollout["next", "image"], again["next", "image"])
    assert torch.equal(rollout["next", "state"], again["next", "state"])


def test_termination_on_leaving_the_lane_and_reward():
    task = make_task({"name": "lane"})
    env = SPVTEnv(task, obs="camera", batch_size=[2], seed=0)
    state = torch.tensor([[0.97, 0.15, 1, 0, 0, 0], [0.0, 0.0, 0, 0, 1, 0]])
    td = env.reset(TensorDict({"state": state}, batch_size=[2]), set_state=True)
    assert torch.equal(td["state"], state)
    out = env.step(td.set("action", torch.tensor([[1.0], [0.0]])))["next"]
    assert out["terminated"].flatten().tolist() == [True, False]
    assert out["done"].flatten().tolist() == [True, False]
    expected = task.reward(state, torch.tensor([[1.0], [0.0]]), task.step(state, td["action"]))
    assert torch.allclose(out["reward"].flatten(), expected)
    with pytest.raises(ValueError, match="NaN"):
        env.step(td.set("action", torch.full((2, 1), float("nan"))))
    # actions outside [-1, 1] act like full steering
    td = env.reset(TensorDict({"state": state}, batch_size=[2]), set_state=True)
    big = env.step(td.clone().set("action", torch.full((2, 1), 5.0)))["next", "state"]
    td = env.reset(TensorDict({"state": state}, batch_size=[2]), set_state=True)
    one = env.step(td.clone().set("action", torch.ones(2, 1)))["next", "state"]
    assert torch.allclose(big, one)
    env.close()


def test_partial_resets_restart_only_the_finished_envs():
    task = make_task({"name": "drone"})
    env = make_task_env(task, 6, obs="generator", generator=_generator(task, (8,)), seed=3)

    class Tumble(nn.Module):  # full roll torque: every drone exceeds the roll limit quickly
        def forward(self, td):
            a = torch.zeros(td.batch_size[0], 4)
            a[:, 0] = -0.2
            a[:, 1] = torch.linspace(0.2, 1.0, td.batch_size[0])
            return td.set("action", a)

    rollout = env.rollout(80, Tumble(), break_when_any_done=False)
    terminated = rollout["next", "terminated"].squeeze(-1)  # [6, 80]
    assert terminated.any(1).all(), "every drone should have tumbled at least once"
    lo = task._centre() - task.initial_half_width
    hi = task._centre() + task.initial_half_width
    for env_i, t in terminated.nonzero().tolist():
        if t + 1 < terminated.shape[1]:
            fresh = rollout["state"][env_i, t + 1]  # the state after the reset
            assert ((fresh >= lo - 1e-6) & (fresh <= hi + 1e-6)).all()
    # the envs that did not finish at a step keep going from where they were
    env_i, t = (~terminated[:, :-1]).nonzero()[0].tolist()
    assert torch.equal(rollout["state"][env_i, t + 1], rollout["next", "state"][env_i, t])


def test_generator_transform_writes_g_of_the_next_state_with_the_envs_latent_stream():
    task = make_task({"name": "lane"})
    g = _generator(task)
    env = make_task_env(task, 4, obs="generator", generator=g, seed=11)
    td = env.reset()
    before = env.base_env.rng.get_state()
    nxt = env.step(td.set("action", torch.full((4, 1), 0.3)))["next"]
    replay = torch.Generator()
    replay.set_state(before)
    z = task.sample_latent(4, generator=replay)
    with torch.no_grad():
        expected = g(z, task.condition(nxt["state"])).clamp(-1, 1)
    assert torch.equal(nxt["image"], expected)
    # set_seed on the transformed env reseeds the one stream: the same episode again

    def steer(td):
        return td.set("action", torch.full((4, 1), 0.3))

    env.set_seed(11)
    first = env.rollout(5, steer, break_when_any_done=False)
    env.set_seed(11)
    again = env.rollout(5, steer, break_when_any_done=False)
    assert torch.equal(first["next", "image"], again["next", "image"])
    assert torch.equal(first["state"], again["state"])
