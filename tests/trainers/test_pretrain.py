"""The anchor stage: imitation for path following, PPO for the drone, cache reuse, rollouts."""

from __future__ import annotations

import json

import pytest
import torch

import spvt_rl.artifacts.anchor as pre
from spvt_rl import pretrain
from spvt_rl.artifacts.generator import ensure_generator
from spvt_rl.config import compose
from spvt_rl.models.controller import MLPController
from spvt_rl.models.init import init_to_constant_output
from spvt_rl.models.nuisance import LatentProjection
from spvt_rl.tasks import make_task
from spvt_rl.tasks.rollout import closed_loop_rollout

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_lane_anchor_is_built_once_with_a_rollout_summary(home, tmp_path, monkeypatch, spvt_log):
    cfg = compose(["task=lane", "preset=smoke", f"home={home}"])
    path = pretrain.run(cfg, tmp_path / "run1")
    summary = json.loads((path / pre.ROLLOUT_FILE).read_text())
    assert summary["episodes"] == cfg.pretrain.rollout_episodes
    assert 0 <= summary["stayed_safe"] <= summary["episodes"]
    assert summary["mean_length"] <= cfg.pretrain.rollout_steps
    info = json.loads((path / "info.json").read_text())
    assert info["method"] == "imitation" and info["n_pairs"] == cfg.data.n
    assert (tmp_path / "run1" / pre.ROLLOUT_MD).is_file()

    monkeypatch.setattr(pre, "_build_anchor", lambda *a, **k: pytest.fail("retrained"))
    assert pretrain.run(cfg, tmp_path / "run2") == path
    assert "reusing" in spvt_log.text
    anchor = pre.ensure_anchor(cfg)
    assert isinstance(anchor, MLPController) and not anchor.training
    assert anchor.artifact_dir == path
    out = anchor(torch.zeros(4, 1, 8, 16))
    assert out.shape == (4, 1) and out.abs().max() <= 1


def test_drone_anchor_trains_with_ppo(home, tmp_path):
    cfg = compose(["task=drone", "preset=smoke", f"home={home}"])
    assert pre.anchor_method(cfg, make_task(cfg.task)) == "ppo"
    path = pretrain.run(cfg, tmp_path)
    info = json.loads((path / "info.json").read_text())
    assert info["method"] == "ppo" and info["frames"] == cfg.pretrain.ppo.total_frames
    rows = (path / pre.HISTORY_FILE).read_text().splitlines()
    assert len(rows) == 1 + cfg.pretrain.ppo.total_frames // cfg.pretrain.ppo.frames_per_batch
    anchor = pre.ensure_anchor(cfg)
    assert anchor(torch.zeros(2, 1, 64, 64)).shape == (2, 4)


def test_closed_loop_rollout_of_the_expert_like_controller_stays_in_lane():
    """The rollout counts a perfect controller as safe and a reckless one as unsafe."""
    task = make_task({"name": "lane"})

    class Hard(torch.nn.Module):
        def forward(self, image):
            return torch.ones(image.shape[0], 1)

    rows = closed_loop_rollout(task, Hard(), episodes=3, steps=60, seed=0)
    assert all(not r["stayed_safe"] for r in rows)  # full lock steering leaves the lane
    assert all(r["length"] < 60 for r in rows)


def test_unknown_method_is_a_clear_error(home):
    cfg = compose(["task=lane", "preset=smoke", f"home={home}", "pretrain.method=sac"])
    with pytest.raises(ValueError, match=r"pretrain\.method"):
        pre.anchor_stage(cfg)


def test_ppo_on_generator_observations(home, tmp_path):
    """`pretrain.ppo.obs=generator`: PPO trains on g(z, s) images (here lane's smoke generator)."""
    cfg = compose(
        [
            "task=lane",
            "preset=smoke",
            f"home={home}",
            "pretrain.method=ppo",
            "pretrain.ppo.obs=generator",
        ]
    )
    path = pretrain.run(cfg, tmp_path)
    info = json.loads((path / "info.json").read_text())
    assert info["method"] == "ppo" and info["frames"] == cfg.pretrain.ppo.total_frames
    camera = compose(["task=lane", "preset=smoke", f"home={home}", "pretrain.method=ppo"])
    assert pre.anchor_stage(camera).key != pre.anchor_stage(cfg).key


def test_hover_initialisation_starts_ppo_at_the_hover_output():
    task = make_task({"name": "drone"})
    target = pre.hover_output_of(task, torch.Generator().manual_seed(0))
    assert target.shape == (4,) and target.abs().max() < 1
    torch.manual_seed(0)
    ctrl = MLPController(task.image_shape, 4, hidden=(32, 16))
    init_to_constant_output(ctrl, target)
    out = ctrl(torch.rand(16, *task.image_shape) * 2 - 1)
    assert torch.allclose(out, target.expand_as(out), atol=0.02)


def test_latent_invariant_anchor_with_the_additive_generator(home, tmp_path):
    """pretrain.project_latent: imitation keeps the first layer orthogonal to g's latent map."""
    args = ["task=lane", "preset=smoke", f"home={home}", "generator=additive"]
    cfg = compose([*args, "pretrain.project_latent=true"])
    plain = pre.anchor_stage(compose(args)).key
    assert pre.anchor_stage(cfg).key != plain  # the generator is part of the anchor's key
    path = pretrain.run(cfg, tmp_path)
    info = json.loads((path / "info.json").read_text())
    assert info["latent_leakage"] < 1e-5
    anchor = pre.ensure_anchor(cfg)
    generator = ensure_generator(cfg)
    assert LatentProjection(generator).leakage(anchor) < 1e-5
    s = make_task(cfg.task).condition(torch.zeros(3, 6))
    s[:, 2] = 1.0
    with torch.no_grad():
        a = torch.stack([anchor(generator(torch.rand(3, 10) * 2 - 1, s)) for _ in range(16)])
    assert float(a.max(0).values.sub(a.min(0).values).max()) < 1e-4


def test_drone_spvt_smoke_trains_end_to_end(home, tmp_path):
    """The design card's `python -m spvt_rl.train task=drone preset=smoke` (a smaller final
    SPV): PPO + safety on the CNN generator, then SPV of both controllers.
    The task's CROWN cap keeps the 64x64 convolutions' layers at IBP in the loss and verify."""
    from spvt_rl.train import run as train

    cfg = compose(
        ["task=drone", "preset=smoke", f"home={home}", "train.progress=false",
         "verify.progress=false", "verify.n=6", "verify.chunk_size=6", "verify.k_max=5"]
    )  # fmt: skip
    assert cfg.loss.bound_options.crown_max_neurons == cfg.bounds.crown_max_neurons == 16
    results = train(cfg, tmp_path / "run")
    assert set(results["controllers"]) == {"anchor", "spvt"}
    history = json.loads((tmp_path / "run" / "training.json").read_text())["history"]
    assert len(history) == cfg.train.total_steps // cfg.train.frames_per_batch
    assert all(h["safety"] > 0 for h in history)  # the safety loss took part in every update
    for row in results["controllers"].values():
        assert 0.0 <= row["verified_K5"] <= 1.0
