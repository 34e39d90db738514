"""The generator stage: build once, reuse, outputs, CNN for the drone, minicity transfer."""

from __future__ import annotations

import json

import pytest
import torch

import spvt_rl.artifacts.generator as fg
from spvt_rl import fit_generator, pretrain
from spvt_rl.artifacts.anchor import ensure_anchor
from spvt_rl.config import compose
from spvt_rl.models.cnn_generator import CNNGenerator
from spvt_rl.models.generator import AdditiveLatentGenerator, MLPGenerator

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(home, *overrides: str):
    return compose(["preset=smoke", f"home={home}", *overrides])


def test_lane_generator_stage_builds_once_and_is_reused(home, tmp_path, monkeypatch, spvt_log):
    cfg = _cfg(home, "task=lane")
    path = fit_generator.run(cfg, tmp_path / "run1")
    for name in (fg.GENERATOR_FILE, fg.ENCODER_FILE, fg.HELDOUT_FILE, fg.PREVIEW_FILE):
        assert (path / name).is_file(), name
    metrics = json.loads((path / fg.METRICS_FILE).read_text())
    assert metrics["n_train"] + metrics["n_heldout"] == cfg.data.n
    assert metrics["recon_mse"] > 0 and metrics["mean_image_mse"] > 0
    assert (tmp_path / "run1" / fg.PREVIEW_FILE).is_file()

    def no_training(*args, **kwargs):
        raise AssertionError("a cached generator was trained again")

    monkeypatch.setattr(fg, "_build_generator", no_training)
    assert fit_generator.run(cfg, tmp_path / "run2") == path
    assert "reusing" in spvt_log.text

    g = fg.ensure_generator(cfg)
    assert isinstance(g, AdditiveLatentGenerator) and not g.training  # the default
    assert g.artifact_dir == path
    task_cond = torch.zeros(3, g.condition_dim)
    task_cond[:, 2] = 1.0  # town 1
    out = g(torch.zeros(3, g.latent_dim), task_cond)
    assert out.shape == (3, 1, 8, 16)
    # a different GAN setting is a different artifact
    for setting in ("gan.l1_weight=5", "gan.reconstruction=random_z"):
        assert (
            fg.generator_stage(_cfg(home, "task=lane", setting)).key != fg.generator_stage(cfg).key
        )


def test_drone_gets_the_cnn_generator(home, tmp_path):
    cfg = _cfg(home, "task=drone", "data.n=40", "gan.epochs=1")
    fit_generator.run(cfg, tmp_path)
    g = fg.ensure_generator(cfg)
    assert isinstance(g, CNNGenerator)
    assert g(torch.zeros(2, 10), torch.zeros(2, 7)).shape == (2, 1, 64, 64)


def test_minicity_fine_tunes_the_lane_generator(home, tmp_path, spvt_log):
    lane = fg.generator_artifact(_cfg(home, "task=lane"))  # built by the first test
    spvt_log.clear()
    cfg = _cfg(home, "task=minicity", "data.n=40")
    path = fit_generator.run(cfg, tmp_path)
    out = spvt_log.text
    assert "fine-tuning from lane" in out
    metrics = json.loads((path / fg.METRICS_FILE).read_text())
    assert metrics["finetuned_from"] == "lane"
    assert f"fine-tuning from lane ({lane})" in out
    assert lane != path


def test_tasks_that_ship_models_are_not_trained(tmp_path, carla_reference_dir, spvt_log):
    cfg = compose(["task=carla_ref", f"task.reference_dir={carla_reference_dir}"])
    fit_generator.run(cfg, tmp_path)
    assert pretrain.run(cfg, tmp_path) is None
    assert spvt_log.text.count("ships its own") == 2
    assert isinstance(fg.ensure_generator(cfg), MLPGenerator)
    assert ensure_anchor(cfg)(torch.zeros(2, 1, 8, 16)).shape == (2, 1)
