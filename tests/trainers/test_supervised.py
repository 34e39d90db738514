"""Supervised SPVT: training improves the safety loss; interrupted + resumed == uninterrupted."""

from __future__ import annotations

import pytest
import torch

from spvt_rl.trainers.curriculum import Curriculum
from spvt_rl.trainers.supervised import AdaptiveSettings, SupervisedSettings, SupervisedSPVT
from tests.objectives.tiny_task import TinyLaneTask, tiny_models


def _trainer(tmp_path, epochs=3, bounds="crown", lr=3e-3, name="ckpt.pt"):
    task = TinyLaneTask()
    gen, anchor = tiny_models(0)
    settings = SupervisedSettings(
        epochs=epochs, batch_size=12, batches_per_epoch=3, lr=lr, lr_final=lr / 10,
        bounds=bounds, progress=False,
    )  # fmt: skip
    adaptive = AdaptiveSettings(s0_size=48, capacity=12, warmup_epochs=1, hard_fraction=0.25)
    cur = Curriculum(total=epochs, k_start=3, k_end=5, ramp_fraction=1.0)
    return SupervisedSPVT(
        task, gen, anchor, settings, adaptive, cur, task.sample_initial_states,
        seed=0, checkpoint=tmp_path / name,
    )  # fmt: skip


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny matrices: one thread avoids oversubscription on the shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _params(module):
    return torch.cat([p.detach().flatten() for p in module.state_dict().values()])


def test_training_improves_the_safety_loss_on_fixed_states(tmp_path):
    trainer = _trainer(tmp_path, epochs=4, lr=1e-2)
    task = trainer.task
    states = task.sample_initial_states(64, torch.Generator().manual_seed(9))
    from tensordict import TensorDict

    def safety():
        trainer.safety.horizon = 5
        with torch.no_grad():
            return float(trainer.safety(TensorDict({"state": states}, [64]))["safety"])

    before = safety()
    trainer.fit()
    after = safety()
    assert after < 0.8 * before, (before, after)
    hist = trainer.history
    assert hist[0]["K"] == 3 and hist[-1]["K"] == 5  # the curriculum ran
    assert hist[-1]["hard_states"] > 0  # S_A filled during warm-up
    assert (tmp_path / "ckpt.pt").is_file()


def test_resume_after_interruption_gives_the_same_final_state(tmp_path):
    # the bound method does not matter for the bookkeeping: IBP keeps the test fast
    straight = _trainer(tmp_path, name="a.pt", bounds="ibp")
    straight.fit()
    interrupted = _trainer(tmp_path, name="b.pt", bounds="ibp")
    interrupted.fit(stop_after=2)  # "killed" after two epochs
    assert interrupted.epoch == 2
    resumed = _trainer(tmp_path, name="b.pt", bounds="ibp")
    assert resumed.resume_from(tmp_path / "b.pt")
    assert resumed.epoch == 2
    resumed.fit()
    assert torch.equal(_params(straight.controller), _params(resumed.controller))
    assert torch.equal(straight.data.s0, resumed.data.s0)
    assert torch.equal(straight.data.hard_states(), resumed.data.hard_states())
    assert straight.data.p == resumed.data.p
    assert [h["safety"] for h in straight.history] == [h["safety"] for h in resumed.history]


def test_resume_rejects_a_foreign_checkpoint(tmp_path):
    torch.save({"kind": "something-else"}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not a supervised SPVT checkpoint"):
        _trainer(tmp_path).resume_from(tmp_path / "x.pt")
