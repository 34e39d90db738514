"""Experiment loggers: thin configuration over TorchRL's loggers (CSV, wandb, TensorBoard).

`make_logger(cfg.logger, out_dir, exp_name)` returns a `torchrl.record.loggers.Logger` writing
under `out_dir` (or None for `backend: none`):

* `csv` (default): `<out_dir>/logs/<exp_name>/scalars/<name>.csv`, no dependency;
* `wandb`: offline (files under `<out_dir>/wandb`, sync later with `wandb sync`) unless
  `offline: false`, or `offline: auto` and a `WANDB_API_KEY` is set in the environment;
* `tensorboard`: event files under `<out_dir>/tb`; needs the `tensorboard` package.

W&B and TensorBoard runs are named `<exp_name>_<overrides>` inside a Hydra job (`run_name`), so
the runs of a sweep read `spvt_adaptive.p=0.3,loss.lambda_safety=2`; `hparams` (the job's config)
is logged with `log_hparams`, flattened to dotted keys.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger, WandbLogger

from spvt_rl.config import to_container

BACKENDS = ("csv", "wandb", "tensorboard", "none")


def _wandb_offline(setting: Any) -> bool:
    if setting in (True, False):
        return bool(setting)
    if setting != "auto":
        raise ValueError(f"logger.offline must be true, false or auto, got {setting!r}")
    if os.environ.get("WANDB_MODE", "").lower() in ("offline", "dryrun", "disabled"):
        return True
    return not os.environ.get("WANDB_API_KEY")


def run_name(exp_name: str) -> str:
    """`exp_name`, then the Hydra job's overrides (`hydra.job.override_dirname`) when it has any:
    the runs of a sweep are told apart by what they change."""
    if HydraConfig.initialized():
        overrides = HydraConfig.get().job.get("override_dirname")
        if overrides:
            return f"{exp_name}_{overrides}"  # a folder name too (TensorBoard)
    return exp_name


def flat_hparams(cfg: Mapping[str, Any] | Any) -> dict[str, Any]:
    """A config as {dotted key: number, bool or string} (what every backend's hparams take)."""
    out: dict[str, Any] = {}

    def walk(prefix: str, node: Any) -> None:
        if isinstance(node, Mapping) and node:
            for key, value in node.items():
                walk(f"{prefix}{key}.", value)
        elif isinstance(node, bool | int | float | str):
            out[prefix[:-1]] = node
        else:
            out[prefix[:-1]] = str(node)

    walk("", to_container(cfg) or {})
    return out


def make_logger(
    cfg: Mapping[str, Any] | Any,
    out_dir: str | Path,
    exp_name: str,
    hparams: Mapping[str, Any] | Any = None,
) -> Logger | None:
    """The TorchRL logger the `logger` config group selects, writing under `out_dir`, with
    `hparams` (e.g. the job's whole config) logged once."""
    logger = _make_logger(to_container(cfg) or {}, Path(out_dir), exp_name)
    if logger is not None and hparams is not None:
        logger.log_hparams(flat_hparams(hparams))
    return logger


def _make_logger(cfg: Mapping[str, Any], out_dir: Path, exp_name: str) -> Logger | None:
    backend = cfg.get("backend", "csv")
    if backend not in BACKENDS:
        raise ValueError(f"unknown logger backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "none":
        return None
    if backend == "csv":
        return CSVLogger(exp_name, log_dir=str(out_dir / "logs"))
    if backend == "tensorboard":
        if importlib.util.find_spec("tensorboard") is None:
            raise ImportError(
                "logger=tensorboard needs the tensorboard package (pip install tensorboard)"
            )
        return TensorboardLogger(run_name(exp_name), log_dir=str(out_dir / "tb"))
    offline = _wandb_offline(cfg.get("offline", "auto"))
    if importlib.util.find_spec("wandb") is None:
        raise ImportError("logger=wandb needs the wandb package (pip install 'spvt-rl[wandb]')")
    if offline:
        os.environ.setdefault("WANDB_MODE", "offline")
    return WandbLogger(
        run_name(exp_name),
        offline=offline,
        save_dir=str(out_dir),
        project=cfg.get("project", "spvt-rl"),
        log_env_packages=False,
    )


def log_scalars(
    logger: Logger | None, values: Mapping[str, float], step: int, prefix: str = ""
) -> None:
    """Log every finite number in `values` as `<prefix><key>` at `step` (no-op without a logger)."""
    if logger is None:
        return
    for key, value in values.items():
        if isinstance(value, int | float):
            logger.log_scalar(f"{prefix}{key}", float(value), step=step)


def close_logger(logger: Logger | None) -> None:
    """Flush/finish loggers that hold resources (wandb runs, TensorBoard writers)."""
    if logger is None:
        return
    experiment = getattr(logger, "experiment", None)
    for name in ("finish", "close"):
        fn = getattr(experiment, name, None)
        if callable(fn):
            fn()
            return
