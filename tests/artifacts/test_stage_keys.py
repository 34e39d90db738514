"""Stage keys are the cache's addresses: the same settings give the same key in every process
(so an existing cache keeps being reused), and a setting that changes what is built changes
the key of that stage and of the stages built from it, and of no others."""

from __future__ import annotations

import pytest
from torch import nn

from spvt_rl.artifacts import anchor as anchor_module
from spvt_rl.artifacts.anchor import anchor_stage
from spvt_rl.artifacts.dataset import dataset_stage
from spvt_rl.artifacts.generator import generator_stage
from spvt_rl.artifacts.training import checkpoint_path
from spvt_rl.config import compose
from spvt_rl.tasks import make_task

CASES = [
    ["task=lane"],
    ["task=lane", "generator=mlp"],
    ["task=minicity"],
    ["task=lane", "generator=additive", "pretrain.project_latent=true"],
    ["task=lane", "generator=additive", "pretrain.latent_width_weight=0.01"],
    ["task=drone"],
    ["task=drone", "pretrain.ppo.obs=generator"],
    ["task=taxi"],
]


def keys(overrides: list[str], home: str) -> dict[str, str]:
    """Every stage key of one composed config."""
    cfg = compose([*overrides, f"home={home}"])
    generator, anchor = generator_stage(cfg), anchor_stage(cfg)
    g, a = nn.Module(), nn.Module()
    g.artifact_dir, a.artifact_dir = generator.path, anchor.path
    return {
        "dataset": dataset_stage(cfg).key,
        "generator": generator.key,
        "generator latent 4": generator_stage(cfg, 4).key,
        "anchor": anchor.key,
        "spvt-train": checkpoint_path(cfg, make_task(cfg.task), g, a).parent.name,
    }


@pytest.mark.parametrize("overrides", CASES, ids=" ".join)
def test_keys_are_the_same_for_the_same_settings(overrides, tmp_path):
    assert keys(overrides, str(tmp_path)) == keys(overrides, str(tmp_path))


def changed(base: list[str], extra: str, home: str) -> set[str]:
    before, after = keys(base, home), keys([*base, extra], home)
    return {name for name in before if before[name] != after[name]}


def test_a_setting_changes_its_stage_and_the_stages_downstream(tmp_path):
    home, lane = str(tmp_path), ["task=lane"]
    everything = {"dataset", "generator", "generator latent 4", "anchor", "spvt-train"}
    assert changed(lane, "data.n=123", home) == everything
    generator = {"generator", "generator latent 4", "spvt-train"}  # training starts from g
    mlp = ["task=lane", "generator=mlp"]
    assert changed(mlp, "gan.l1_weight=5", home) == generator
    # the default anchor (additive generator) pays its latent width over g's latent box
    assert changed(lane, "gan.l1_weight=5", home) == generator | {"anchor"}
    assert changed(lane, "pretrain.epochs=3", home) == {"anchor", "spvt-train"}
    assert changed(lane, "loss.lambda_safety=0.5", home) == {"spvt-train"}
    latent = ["task=lane", "generator=additive", "pretrain.project_latent=true"]
    assert "anchor" in changed(latent, "gan.l1_weight=5", home)  # the anchor uses g


def test_display_settings_change_no_key(tmp_path):
    home, lane = str(tmp_path), ["task=lane"]
    for extra in ("gan.progress=false", "pretrain.progress=false", "train.resume=true"):
        assert changed(lane, extra, home) == set(), extra


def test_the_latent_width_weight_keys_the_anchor_and_the_projection_makes_it_moot(tmp_path):
    base = ["task=lane", "generator=additive", f"home={tmp_path}"]
    plain = anchor_stage(compose([*base, "pretrain.latent_width_weight=0"])).key
    soft = anchor_stage(compose([*base, "pretrain.latent_width_weight=0.01"])).key
    default = compose(base)
    assert default.pretrain.latent_width_weight == 0.03  # the additive generator's recipe
    assert len({plain, soft, anchor_stage(default).key}) == 3
    projected = compose([*base, "pretrain.project_latent=true", "pretrain.latent_width_weight=0"])
    both = compose([*base, "pretrain.latent_width_weight=0.01", "pretrain.project_latent=true"])
    assert anchor_module._latent_width_penalty(both, make_task(both.task)) is None
    assert anchor_stage(both).key == anchor_stage(projected).key
    negative = compose([*base, "pretrain.latent_width_weight=-1"])
    with pytest.raises(ValueError, match="latent_width_weight must be >= 0"):
        anchor_module._latent_width_penalty(negative, make_task(negative.task))


def test_the_mlp_generator_brings_no_latent_width_term(tmp_path):
    cfg = compose(["task=lane", "generator=mlp", f"home={tmp_path}"])
    assert cfg.pretrain.latent_width_weight == 0.0


def test_a_task_recipe_keys_the_stages_that_read_it_and_no_others(tmp_path):
    """taxi's `anchor` and `quick` entries configure pretrain, train and verify: the dataset and
    the generator keep their keys (so a cached generator is reused), the anchor and SPVT follow."""
    home, taxi = str(tmp_path), ["task=taxi"]
    anchor = {"anchor", "spvt-train"}
    assert changed(taxi, "task.anchor.latent_width_weight=0.2", home) == anchor
    assert changed(taxi, "task.quick.curriculum_k_end=20", home) == {"spvt-train"}
    assert changed(taxi, "task.quick.verify_k_max=50", home) == set()


def test_the_latent_range_weight_keys_the_generator_only_when_on(tmp_path):
    home, lane = str(tmp_path), ["task=lane"]
    assert changed(lane, "gan.latent_range_weight=0.0", home) == set()  # off: the old keys
    assert "generator" in changed(lane, "gan.latent_range_weight=1.0", home)
