"""Configs composed in code: sibling configs (transfer) and printed overrides.

A new user has no `SPVT_HOME`, so `home` is the literal `~/.cache/spvt-rl`, which Hydra's override
grammar cannot lex; values are therefore set on composed configs, never formatted into overrides.
"""

from __future__ import annotations

import pytest
from hydra.core.override_parser.overrides_parser import OverridesParser

from spvt_rl.artifacts.anchor import anchor_stage
from spvt_rl.artifacts.generator import generator_stage
from spvt_rl.config import compose, compose_with, override_arg, sibling_config


def test_minicity_stages_resolve_for_a_new_user(new_user):
    """minicity fine-tunes lane's generator and anchor: their stage keys need lane's config."""
    cfg = compose(["task=minicity", "preset=quick"])
    assert cfg.home == "~/.cache/spvt-rl"
    cache = new_user / ".cache" / "spvt-rl"
    generator = generator_stage(cfg)
    assert generator.path.parent == cache / "minicity"
    assert anchor_stage(cfg).path.parent == cache / "minicity"
    lane = sibling_config(cfg, "lane")
    assert generator_stage(lane).path.parent == cache / "lane"
    assert list(new_user.iterdir()) == []  # keys only: nothing built, nothing written


@pytest.mark.parametrize(
    ("overrides", "weights"),
    [
        (["task=minicity"], (1.0, 2.0)),  # minicity's own recipe (conf/task/minicity.yaml)
        (["task=lane"], (0.0, 0.03)),  # the additive generator's defaults
        (["task=minicity", "generator=mlp"], (0.0, 0.0)),  # the cGAN has no such terms
        (["task=minicity", "generator=diffusion"], (0.0, 0.0)),
        (["task=minicity", "gan.latent_range_weight=0", "pretrain.latent_width_weight=0"], (0, 0)),
    ],
)
def test_a_task_sets_the_additive_generators_recipe(overrides, weights):
    """(gan.latent_range_weight, pretrain.latent_width_weight) as the stages read them."""
    cfg = compose(overrides)
    assert (cfg.gan.latent_range_weight, cfg.pretrain.latent_width_weight) == weights


def test_a_task_recipe_keys_the_stages_as_its_overrides_do(tmp_path):
    """The recipe in minicity's task config and the same values given as overrides key the
    same generator and anchor (the cache is shared); switching it off gives other stages."""
    base = ["task=minicity", f"home={tmp_path}"]
    default = compose(base)
    spelled = compose([*base, "gan.latent_range_weight=1", "pretrain.latent_width_weight=2"])
    off = compose([*base, "gan.latent_range_weight=0", "pretrain.latent_width_weight=0"])
    for stage in (generator_stage, anchor_stage):
        assert stage(default).key == stage(spelled).key
        assert stage(default).key != stage(off).key


def test_sibling_config_carries_values_hydra_cannot_lex(new_user):
    cfg = compose(["task=minicity", "preset=smoke", "seed=3", "device=cpu"])
    odd = "~/my cache/it's=here,[1]"
    cfg.home = odd
    lane = sibling_config(cfg, "lane")
    assert (lane.task.name, lane.preset_name) == ("lane", "smoke")
    assert (lane.home, lane.seed, lane.device) == (odd, 3, "cpu")
    assert lane.verify.seed == 3  # interpolations of the values follow them


def test_compose_with_refuses_values_as_group_choices():
    with pytest.raises(ValueError, match="not the name of a conf/task/ option"):
        compose_with({"task": "lane preset=paper"}, {})


@pytest.mark.parametrize(
    "value",
    ["~/.cache/spvt-rl", "/abs/p.pt", "a b", "it's", "a\\b", "1e3", "true", "x=y,z",
     ["anchor", "spvt:/runs/a b/controller.pt"], 3, 0.25, False, None],
)  # fmt: skip
def test_printed_overrides_parse_back_to_their_values(value):
    parsed = OverridesParser.create().parse_override(override_arg("verify.generator", value))
    assert parsed.key_or_group == "verify.generator"
    assert parsed.value() == value


def test_a_task_sets_its_anchor_recipe_and_quick_horizons():
    """taxi's slow dynamics: latent-width weight 0.1 (lane keeps the generator's 0.03), and at
    preset=quick SPVT trains to K = 40 and verifies to K = 70; a command-line value still wins."""
    taxi, lane = compose(["task=taxi"]), compose(["task=lane"])
    assert taxi.pretrain.latent_width_weight == 0.1 and lane.pretrain.latent_width_weight == 0.03
    assert (taxi.curriculum.k_end, taxi.verify.k_max) == (40, 70)
    assert (lane.curriculum.k_end, lane.verify.k_max) == (10, 10)
    assert compose(["task=taxi", "curriculum.k_end=20"]).curriculum.k_end == 20
    assert compose(["task=taxi", "generator=mlp"]).pretrain.latent_width_weight == 0.0
    assert compose(["task=taxi", "preset=smoke"]).curriculum.k_end == 10
