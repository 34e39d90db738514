"""settings_from: typed trainer settings from config sections, by one rule."""

from __future__ import annotations

import pytest

from spvt_rl.config import compose, to_container
from spvt_rl.trainers.respo import RESPOSettings
from spvt_rl.trainers.sac_rcbf import SACRCBFSettings
from spvt_rl.trainers.settings import flatten, section_values, settings_from


def _values(trainer: str) -> dict:
    cfg = compose([f"trainer={trainer}", "preset=smoke"])
    sections = ("train", "loss", "trainer")
    return section_values({k: to_container(cfg[k]) for k in sections}, *sections)


def test_nested_sections_flatten_to_field_names_and_later_sections_win():
    assert flatten({"cbf": {"gamma": 1, "margin": {"m": 2}}, "lr": 3}) == {
        "cbf_gamma": 1, "cbf_margin_m": 2, "lr": 3,
    }  # fmt: skip
    merged = section_values({"train": {"batch_size": 256}, "trainer": {"batch_size": 64}},
                            "train", "trainer")  # fmt: skip
    assert merged == {"batch_size": 64}


def test_the_baselines_settings_come_from_their_config_files():
    sac = settings_from(SACRCBFSettings, _values("sac_rcbf"))
    cfg = compose(["trainer=sac_rcbf", "preset=smoke"])
    assert sac.batch_size == cfg.trainer.batch_size != cfg.train.batch_size
    assert sac.cbf_gamma == cfg.trainer.cbf.gamma and isinstance(sac.critic_hidden, tuple)
    assert sac.total_steps == cfg.train.total_steps and sac.batches >= 1
    respo = settings_from(RESPOSettings, _values("respo"))
    assert respo.lagrange_max == compose(["trainer=respo"]).trainer.lagrange.max


def test_missing_wrong_and_out_of_range_values_are_named():
    values = _values("respo")
    del values["reach_gamma"]
    with pytest.raises(ValueError, match="RESPOSettings needs a value for 'reach_gamma'"):
        settings_from(RESPOSettings, values)
    with pytest.raises(TypeError, match=r"RESPOSettings\.critic_hidden must be a list"):
        settings_from(RESPOSettings, {**_values("respo"), "critic_hidden": "64"})
    with pytest.raises(ValueError, match="reach_gamma must be in"):
        settings_from(RESPOSettings, {**_values("respo"), "reach_gamma": 1.5})
    with pytest.raises(ValueError, match=r"SAC-RCBF needs train\.frames_per_batch"):
        settings_from(SACRCBFSettings, {**_values("sac_rcbf"), "frames_per_batch": 0})
