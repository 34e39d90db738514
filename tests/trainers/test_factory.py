"""`loss.perf_images` picks the images of SPVT's performance loss: `auto` takes the true
(image, state) pairs wherever the task has a camera, and generated images where it has none."""

from __future__ import annotations

from spvt_rl.artifacts.trainer import perf_pairs
from spvt_rl.config import compose
from spvt_rl.tasks import make_task
from spvt_rl.trainers.supervised import SupervisedSettings


def _pairs(overrides, home):
    cfg = compose([*overrides, f"home={home}", "data.progress=false"])
    settings = SupervisedSettings(perf_images=str(cfg.loss.perf_images))
    return perf_pairs(cfg, make_task(cfg.task), settings)


def test_auto_uses_the_true_pairs_of_a_task_with_a_camera(tmp_path):
    images, states = _pairs(["task=minicity"], tmp_path)  # 400 rendered pairs
    assert images.shape[0] == states.shape[0] == 400
    assert images.isfinite().all() and states.isfinite().all()


def test_generator_images_need_no_dataset(tmp_path):
    assert _pairs(["task=minicity", "loss.perf_images=generator"], tmp_path) is None
    assert not any(tmp_path.iterdir())  # nothing was rendered
