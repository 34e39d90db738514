"""Each trainer settings dataclass defaults to what `conf/` says, so a library user who builds
one in code gets the configuration a command-line user gets (no second set of defaults)."""

from __future__ import annotations

import inspect
from dataclasses import MISSING, fields
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from spvt_rl.objectives import SafetyLoss
from spvt_rl.trainers.gan import GANSettings
from spvt_rl.trainers.imitation import ImitationSettings
from spvt_rl.trainers.ppo_anchor import PPOSettings
from spvt_rl.trainers.ppo_safety import PPOSafetySettings
from spvt_rl.trainers.supervised import AdaptiveSettings, SupervisedSettings

CONF = Path(__file__).resolve().parents[1] / "conf"


def _section(path: str, *keys: str) -> dict:
    node = OmegaConf.load(CONF / path)
    for key in keys:
        node = node[key]
    return OmegaConf.to_container(node, resolve=False)


def _yaml_values(*sections: tuple[str, ...]) -> dict:
    values: dict = {}
    for path, *keys in sections:
        values.update(_section(path, *keys))
    return values


CASES = {
    "SupervisedSettings": (
        SupervisedSettings,
        [("trainer/supervised.yaml",), ("config.yaml", "train"), ("config.yaml", "loss")],
    ),
    "PPOSafetySettings": (
        PPOSafetySettings,
        [("trainer/ppo.yaml",), ("config.yaml", "train"), ("config.yaml", "loss")],
    ),
    "AdaptiveSettings": (AdaptiveSettings, [("config.yaml", "adaptive")]),
    "GANSettings": (GANSettings, [("config.yaml", "gan")]),
    "ImitationSettings": (ImitationSettings, [("config.yaml", "pretrain")]),
    "PPOSettings": (PPOSettings, [("config.yaml", "pretrain", "ppo")]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_dataclass_defaults_equal_the_yaml(name):
    cls, sections = CASES[name]
    yaml = _yaml_values(*sections)
    compared, differ = 0, []
    for f in fields(cls):
        if f.name not in yaml or (f.default is MISSING and f.default_factory is MISSING):
            continue
        value = yaml[f.name]
        if isinstance(value, str) and value.startswith("${"):
            continue  # an interpolation: resolved at composition
        default = f.default if f.default is not MISSING else f.default_factory()
        if isinstance(default, tuple):
            value = tuple(value)
        if isinstance(default, str) and isinstance(value, str):
            value, default = value.replace("_", "-"), default.replace("_", "-")
        compared += 1
        if value != default:
            differ.append(f"{f.name}: dataclass {default!r}, conf {yaml[f.name]!r}")
    assert compared >= 3, f"{name}: too few fields found in conf to compare"
    assert not differ, f"{name} defaults disagree with conf/: " + "; ".join(differ)


def test_safety_loss_defaults_equal_the_loss_section():
    loss = _section("config.yaml", "loss")
    params = inspect.signature(SafetyLoss.__init__).parameters
    assert params["bounds"].default == loss["bounds"]
    assert params["skip_saturated"].default == loss["skip_saturated"]
    assert params["coupled"].default == loss["coupled_step"]
