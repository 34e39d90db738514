"""TorchRL loggers selected by the `logger` config group."""

from __future__ import annotations

import importlib.util

import pytest

from spvt_rl.config import compose
from spvt_rl.loggers import close_logger, log_scalars, make_logger


def test_csv_logger_writes_scalars(tmp_path):
    logger = make_logger(compose([]).logger, tmp_path, "generator")
    log_scalars(logger, {"loss": 0.5, "name": "ignored"}, step=3, prefix="gan/")
    close_logger(logger)
    files = list((tmp_path / "logs").rglob("*.csv"))
    assert len(files) == 1
    assert "0.5" in files[0].read_text()


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None, reason="no tensorboard")
def test_tensorboard_logger_writes_events(tmp_path):
    logger = make_logger(compose(["logger=tensorboard"]).logger, tmp_path, "anchor")
    logger.log_scalar("x", 1.0, step=0)
    close_logger(logger)
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))


def test_none_and_unknown_backends(tmp_path):
    assert make_logger(compose(["logger=none"]).logger, tmp_path, "x") is None
    log_scalars(None, {"a": 1.0}, step=0)  # no-op
    with pytest.raises(ValueError, match="unknown logger backend"):
        make_logger({"backend": "nope"}, tmp_path, "x")
    with pytest.raises(ValueError, match="offline"):
        make_logger({"backend": "wandb", "offline": "sometimes"}, tmp_path, "x")


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None, reason="no wandb")
def test_wandb_logger_runs_offline(tmp_path, monkeypatch):
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.delenv("WANDB_MODE", raising=False)
    logger = make_logger(compose(["logger=wandb"]).logger, tmp_path, "spvt")
    log_scalars(logger, {"loss": 0.25}, step=1, prefix="train/")
    close_logger(logger)
    assert list((tmp_path / "wandb").rglob("*.wandb"))  # offline run files, for `wandb sync`
