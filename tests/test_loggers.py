"""TorchRL loggers selected by the `logger` config group."""

from __future__ import annotations

import importlib.util

import pytest
from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from spvt_rl.config import compose, config_dir
from spvt_rl.loggers import close_logger, flat_hparams, log_scalars, make_logger, run_name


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


@pytest.fixture
def sweep_job():
    """HydraConfig as it is inside one job of `-m loss.lambda_safety=2 adaptive.p=0.3`."""
    overrides = ["loss.lambda_safety=2", "adaptive.p=0.3", "logger=tensorboard"]
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = hydra_compose(config_name="config", overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    yield cfg
    HydraConfig.instance().cfg = None


def test_runs_are_named_from_the_overrides(sweep_job):
    # logger choices are in the name too: Hydra's override_dirname keeps every override
    assert run_name("spvt") == "spvt_adaptive.p=0.3,logger=tensorboard,loss.lambda_safety=2"
    HydraConfig.instance().cfg = None
    assert run_name("spvt") == "spvt"  # outside a Hydra job


def test_config_is_logged_flat(tmp_path):
    cfg = compose(["loss.lambda_safety=2"])
    flat = flat_hparams(cfg)
    assert flat["loss.lambda_safety"] == 2 and flat["adaptive.p"] == 0.5
    assert all(isinstance(v, bool | int | float | str) for v in flat.values())
    logger = make_logger(cfg.logger, tmp_path, "spvt", hparams=cfg)
    close_logger(logger)
    (text,) = (tmp_path / "logs").rglob("hparams*")
    assert "loss.lambda_safety: 2" in text.read_text()


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None, reason="no tensorboard")
def test_tensorboard_run_of_a_sweep_job(tmp_path, sweep_job):
    cfg = OmegaConf.masked_copy(sweep_job, [k for k in sweep_job if k != "hydra"])
    logger = make_logger(cfg.logger, tmp_path, "spvt", hparams=cfg)
    close_logger(logger)
    (run,) = (tmp_path / "tb").iterdir()
    assert run.name == "spvt_adaptive.p=0.3,logger=tensorboard,loss.lambda_safety=2"
    assert list(run.rglob("events.out.tfevents.*"))
