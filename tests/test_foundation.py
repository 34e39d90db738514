"""The package skeleton: configs compose, tasks override groups, stages cache."""

from __future__ import annotations

import pytest
from hydra.errors import ConfigCompositionException

from spvt_rl.config import compose, config_dir
from spvt_rl.stages import make_stage, stage_key


def test_config_dir_has_primary_config():
    assert (config_dir() / "config.yaml").is_file()


def test_drone_task_selects_cnn_generator_and_ppo_trainer():
    cfg = compose(["task=drone"])
    assert cfg.generator.kind == "cnn"
    assert cfg.trainer.kind == "ppo"
    assert compose(["task=drone", "generator=mlp"]).generator.kind == "mlp"


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ConfigCompositionException, match="task"):
        compose(["task=does_not_exist"])


def test_stage_key_is_stable_and_sensitive():
    assert stage_key({"a": 1, "b": [1, 2]}) == stage_key({"b": [1, 2], "a": 1})
    assert stage_key({"a": 1}) != stage_key({"a": 2})


def test_stage_builds_once_then_reuses(tmp_path):
    calls = []

    def builder(path):
        calls.append(path)
        (path / "artifact.txt").write_text("x")

    stage = make_stage(tmp_path, "lane", "dataset", {"n": 3})
    first = stage.build(builder)
    second = stage.build(builder)
    assert first == second == stage.path
    assert len(calls) == 1
    assert (stage.path / "artifact.txt").read_text() == "x"


def test_failed_build_leaves_no_complete_artifact(tmp_path):
    stage = make_stage(tmp_path, "lane", "dataset", {"n": 4})

    def broken(path):
        (path / "partial").write_text("x")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        stage.build(broken)
    assert not stage.is_complete()
    assert not stage.path.exists()
