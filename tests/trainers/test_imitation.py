"""Imitation of the task's expert on true camera images (the path-following anchor)."""

from __future__ import annotations

import pytest
import torch

from spvt_rl.artifacts.dataset import ensure_dataset
from spvt_rl.config import compose
from spvt_rl.data.dataset import dataset_tensors
from spvt_rl.models.controller import MLPController
from spvt_rl.tasks import make_task
from spvt_rl.trainers.imitation import ImitationSettings, ImitationTrainer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def lane_pairs(tmp_path_factory):
    cfg = compose(["task=lane", "preset=smoke", f"home={tmp_path_factory.mktemp('home')}"])
    task = make_task(cfg.task)
    images, states = dataset_tensors(ensure_dataset(cfg))
    return images, task.expert_output(states)


def _trainer(epochs: int) -> ImitationTrainer:
    torch.manual_seed(0)
    ctrl = MLPController((1, 8, 16), 1, hidden=(128, 64, 32, 8))
    settings = ImitationSettings(epochs=epochs, batch_size=16, lr=5e-4)
    return ImitationTrainer(ctrl, settings, torch.Generator().manual_seed(0))


def test_imitation_drives_the_loss_down_on_a_smoke_dataset(lane_pairs):
    images, targets = lane_pairs
    trainer = _trainer(epochs=30)
    before = trainer.evaluate(images, targets)
    history = trainer.fit(images, targets, progress=False)
    assert history[-1]["train_mse"] < 0.3 * history[0]["train_mse"]
    assert trainer.evaluate(images, targets) < 0.3 * before
    assert not trainer.controller.training


def test_imitation_resumes_and_checks_inputs(lane_pairs, tmp_path):
    images, targets = lane_pairs
    ckpt = tmp_path / "state.pt"
    _trainer(epochs=2).fit(images, targets, checkpoint_path=ckpt, progress=False)
    resumed = _trainer(epochs=2)
    resumed.fit(images, targets, checkpoint_path=ckpt, progress=False)  # nothing left to do
    assert resumed.epoch == 2 and len(resumed.history) == 2
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        _trainer(1).fit(images, targets * 5, progress=False)
    with pytest.raises(ValueError, match="targets"):
        _trainer(1).fit(images, targets[:3], progress=False)
