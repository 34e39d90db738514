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


def _dataset_trainer(tmp_path, perf_data, epochs=2, perf_target="expert"):
    task = TinyLaneTask()
    gen, anchor = tiny_models(0)
    settings = SupervisedSettings(
        epochs=epochs, batch_size=12, batches_per_epoch=2, lr=3e-3, lr_final=3e-4,
        bounds="crown", perf_images="dataset", perf_target=perf_target, progress=False,
    )  # fmt: skip
    adaptive = AdaptiveSettings(s0_size=48, capacity=12, warmup_epochs=1, hard_fraction=0.25)
    return SupervisedSPVT(
        task, gen, anchor, settings, adaptive, Curriculum(total=epochs, k_start=2, k_end=3),
        task.sample_initial_states, seed=0, checkpoint=tmp_path / "ckpt.pt", perf_data=perf_data,
    )  # fmt: skip


def _true_pairs(task, n=40):
    """Stand-in 'camera' images: any fixed images the generator would never draw."""
    states = task.sample_initial_states(n, torch.Generator().manual_seed(3))
    gen, _ = tiny_models(5)
    z = task.sample_latent(n, torch.Generator().manual_seed(4))
    with torch.no_grad():
        images = torch.tanh(3 * gen(z, task.condition(states)))
    return images, states


def test_perf_images_dataset_scores_the_controller_on_the_given_images(tmp_path):
    task = TinyLaneTask()
    images, states = _true_pairs(task)
    trainer = _dataset_trainer(tmp_path, (images, states))
    from tensordict import TensorDict

    td = trainer._perf_batch(TensorDict({"state": states[:12]}, [12]))
    assert td["image"].shape == (12, *images.shape[1:])
    rows = [int((images == im).flatten(1).all(1).nonzero()[0]) for im in td["image"]]
    assert torch.equal(td["state"], states[rows])  # each image keeps its own state
    with torch.no_grad():
        want = torch.mean((trainer.controller(td["image"]) - task.expert_output(td["state"])) ** 2)
        got = trainer.imitation(td)["perf_mse"]
    assert float(got) == pytest.approx(float(want), rel=1e-6)
    # the p-rule's threshold comes from the anchor on the same true pairs
    with torch.no_grad():
        anchor_mse = torch.mean(
            (trainer.imitation.anchor(images) - task.expert_output(states)) ** 2
        )
    assert trainer.anchor_perf_mse == pytest.approx(float(anchor_mse), rel=1e-5)
    trainer.fit()
    assert len(trainer.history) == 2


def test_the_default_perf_target_is_the_anchor_on_the_true_images(tmp_path):
    """The paper's L_perf keeps the anchor's behaviour: zero at the start, then the MSE to the
    anchor's output on the same true images."""
    assert SupervisedSettings().perf_target == "anchor"
    task = TinyLaneTask()
    images, states = _true_pairs(task)
    trainer = _dataset_trainer(tmp_path, (images, states), perf_target="anchor")
    from tensordict import TensorDict

    td = trainer._perf_batch(TensorDict({"state": states[:12]}, [12]))
    with torch.no_grad():
        assert float(trainer.imitation(td)["perf_mse"]) == pytest.approx(0.0, abs=1e-12)
        for p in trainer.controller.parameters():
            p.add_(0.05 * torch.randn_like(p))
        want = torch.mean(
            (trainer.controller(td["image"]) - trainer.imitation.anchor(td["image"])) ** 2
        )
        got = trainer.imitation(td)["perf_mse"]
    assert float(want) > 0
    assert float(got) == pytest.approx(float(want), rel=1e-6)


def test_perf_images_dataset_needs_the_pairs_and_checks_them(tmp_path):
    task = TinyLaneTask()
    images, states = _true_pairs(task)
    with pytest.raises(ValueError, match="needs the task's"):
        _dataset_trainer(tmp_path, None)
    with pytest.raises(ValueError, match="states"):
        _dataset_trainer(tmp_path, (images, states[:5]))
    bad = images.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        _dataset_trainer(tmp_path, (bad, states))
    with pytest.raises(ValueError, match="perf_images"):
        SupervisedSettings(perf_images="camera")
