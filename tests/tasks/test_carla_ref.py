"""The carla_ref task on the authors' released files (skips without ../shared)."""

from __future__ import annotations

import math

import pytest
import torch

from spvt_rl.config import compose
from spvt_rl.tasks import make_task
from spvt_rl.tasks.carla_ref import CarlaReferenceTask

pytestmark = pytest.mark.reference


@pytest.fixture(scope="module")
def task(carla_reference_dir):
    return make_task(compose(["task=carla_ref", f"task.reference_dir={carla_reference_dir}"]).task)


def test_config_builds_the_task_with_the_authors_conventions(task):
    assert isinstance(task, CarlaReferenceTask)
    assert (task.latent_dim, task.latent_bound, task.image_shape) == (10, 0.8, (1, 8, 16))
    dyn = task.dynamics
    assert (dyn.speed, dyn.wheelbase, dyn.dt) == (5.0, 2.5, 0.05)
    assert task.output_to_action(torch.tensor([[1.0]])).item() == pytest.approx(math.pi / 6)


def test_units_round_trip_and_states_match_the_file(task, carla_reference_dir):
    raw = torch.load(carla_reference_dir / "carla_states.pt", weights_only=True)
    si = task.from_user_units(raw)
    assert torch.allclose(si[:, 0], raw[:, 0] / 100.0)
    assert torch.allclose(si[:, 1], torch.deg2rad(raw[:, 1]))
    assert torch.allclose(task.to_user_units(si), raw, atol=1e-4)
    assert torch.allclose(task.reference_states, si)
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        task.from_user_units(torch.zeros(3))


def test_initial_states_are_drawn_from_the_file_reproducibly(task):
    a = task.sample_initial_states(300, torch.Generator().manual_seed(4))
    b = task.sample_initial_states(300, torch.Generator().manual_seed(4))
    assert torch.equal(a, b)
    pool = task.reference_states
    assert all(((pool - row).abs().sum(1) == 0).any() for row in a[:20])


def test_expert_safety_and_reward_by_hand(task):
    # d = 0.5 m, psi = 2 degrees: phi = -10 * 0.5 - 3 * 2 = -11 degrees -> a = -11/30
    s = torch.tensor([[0.5, math.radians(2.0)], [-3.0, 0.0]])
    expert = task.expert_output(s)
    assert expert[0].item() == pytest.approx(-11.0 / 30.0, rel=1e-5)
    assert expert[1].item() == pytest.approx(1.0)  # clipped at +30 degrees
    assert task.is_safe(s).tolist() == [True, False]
    assert task.box_is_safe(torch.tensor([[-0.79, 0.0]]), torch.tensor([[0.79, 0.0]])).item()
    assert not task.box_is_safe(torch.tensor([[-0.81, 0.0]]), torch.tensor([[0.0, 0.0]])).item()
    assert task.reward(s, expert, s).tolist() == pytest.approx([1 - 0.5 / 0.8, 0.0])


def test_authors_models_load_and_the_anchor_imitates_the_expert(task):
    gen, anchor = task.pretrained_generator(), task.pretrained_anchor()
    assert not gen.training and not anchor.training
    s = task.sample_initial_states(256, torch.Generator().manual_seed(0))
    z = task.sample_latent(256, torch.Generator().manual_seed(1))
    with torch.no_grad():
        img = gen(z, task.condition(s))
        a = anchor(img)
    assert img.shape == (256, 1, 8, 16) and img.abs().max() <= 1.0
    assert (a - task.expert_output(s)).abs().mean() < 0.05


def test_missing_reference_files_are_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"task.reference_dir"):
        make_task(compose(["task=carla_ref", f"task.reference_dir={tmp_path}"]).task)
