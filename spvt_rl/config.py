"""Locating, composing and running the Hydra configuration shipped with spvt-rl.

The configs live in the repository's top-level `conf/`; the wheel carries the same files as
`spvt_rl/conf/`. Every command is `python -m spvt_rl.<verb>` with one primary config.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

_PACKAGE_DIR = Path(__file__).resolve().parent


def config_dir() -> Path:
    """Directory holding `config.yaml`: inside the installed wheel, else the source tree's."""
    for candidate in (_PACKAGE_DIR / "conf", _PACKAGE_DIR.parent / "conf"):
        if (candidate / "config.yaml").is_file():
            return candidate
    raise FileNotFoundError(
        f"spvt-rl's Hydra configs were not found next to {_PACKAGE_DIR}; reinstall the package"
    )


def compose(overrides: Sequence[str] = ()) -> DictConfig:
    """Compose the primary config with command-line style overrides (for tests and notebooks)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return hydra_compose(config_name="config", overrides=list(overrides))


def hydra_command(run: Callable[[DictConfig, Path], Any]) -> Callable[[], Any]:
    """Turn `run(cfg, out_dir)` into a Hydra entry point writing into Hydra's run directory."""
    import hydra
    from hydra.core.hydra_config import HydraConfig

    @hydra.main(config_path=str(config_dir()), config_name="config", version_base="1.3")
    @functools.wraps(run)
    def _main(cfg: DictConfig) -> Any:
        out_dir = Path(HydraConfig.get().runtime.output_dir)
        return run(cfg, out_dir)

    return _main


def to_container(cfg: Any) -> Any:
    """Plain, resolved Python containers from an OmegaConf node (pass-through otherwise)."""
    if OmegaConf.is_config(cfg):
        return OmegaConf.to_container(cfg, resolve=True)
    return cfg
