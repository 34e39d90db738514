"""Locating, composing and running the Hydra configuration shipped with spvt-rl.

The configs live in the repository's top-level `conf/`; the wheel carries the same files as
`spvt_rl/conf/`. Every command is `python -m spvt_rl.<verb>` with one primary config.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import hydra
from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf

from spvt_rl.schema import register_schema, validate

_PACKAGE_DIR = Path(__file__).resolve().parent
register_schema()  # conf/config.yaml starts from the structured schema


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
    cfg = _compose_unchecked(overrides)
    validate(cfg)
    return cfg


def _compose_unchecked(overrides: Sequence[str]) -> DictConfig:
    """The composed config before the entry point's schema check (inside a Hydra run its
    GlobalHydra composes, outside one a fresh initialisation)."""
    if GlobalHydra.instance().is_initialized():
        return hydra_compose(config_name="config", overrides=list(overrides))
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return hydra_compose(config_name="config", overrides=list(overrides))


#: config-group option names (file names under conf/<group>/): safe inside an override string
_OPTION_NAME = re.compile(r"[A-Za-z0-9_]+")

_OVERRIDES = OverridesParser.create()

#: top-level values a sibling config takes from the run that composes it (the generator too:
#: a transfer source must have the architecture the fine-tuned model keeps)
SIBLING_KEYS = ("seed", "home", "device", "generator")


def compose_with(
    choices: Mapping[str, str], values: Mapping[str, Any], overrides: Sequence[str] = ()
) -> DictConfig:
    """Compose the primary config with group `choices` ({"task": "lane"}) and a person's typed
    `overrides`, then set `values` ({"verify.n": 20}; they win over `overrides`).

    Values are set on the composed config with `OmegaConf.update`, never formatted into override
    strings (Hydra's override grammar cannot lex every value, e.g. `~/.cache`). Works inside a
    Hydra run (its GlobalHydra composes) and outside one.
    """
    for group, option in choices.items():
        if not _OPTION_NAME.fullmatch(str(option)):
            raise ValueError(f"{group}={option!r} is not the name of a conf/{group}/ option")
    overrides = [*(f"{group}={option}" for group, option in choices.items()), *overrides]
    cfg = _compose_unchecked(overrides)
    for key, value in values.items():
        OmegaConf.update(cfg, key, value, merge=False)
    validate(cfg)
    return cfg


def with_values(cfg: DictConfig, values: Mapping[str, Any]) -> DictConfig:
    """A copy of `cfg` with dotted keys set to `values` ({"verify.n": 20}): how a workflow
    runs a stage with its own settings, without composing override strings."""
    out = cfg.copy()
    for key, value in values.items():
        OmegaConf.update(out, key, value, merge=False)
    return out


def sibling_config(cfg: DictConfig, task_name: str) -> DictConfig:
    """The config another task's pipeline would use with this run's preset, seed, home, device.

    Used for transfer (minicity starts from lane's generator and anchor): the source stages are
    exactly those `python -m spvt_rl.<verb> task=<task_name> preset=...` builds and caches.
    """
    return compose_with(
        {"task": task_name, "preset": str(cfg.get("preset_name", "quick"))},
        {key: cfg[key] for key in SIBLING_KEYS},
    )


def override_arg(key: str, value: Any) -> str:
    """`key=value` as a command-line override that Hydra parses back to `value` (strings that
    would not lex as themselves are quoted in Hydra's grammar), for commands printed for people.

    Code composes configs with `compose_with` instead; this is for text only.
    """
    return f"{key}={_override_text(value)}"


def _override_text(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ",".join(_override_text(v) for v in value) + "]"
    if not isinstance(value, str):
        return str(value)
    try:
        if _OVERRIDES.parse_override(f"k={value}").value() == value:
            return value
    except HydraException:  # lexer and parser errors alike
        pass
    escaped = value.replace("\\", "\\\\").replace("'", "\\'")
    return f"'{escaped}'"


def hydra_command(
    run: Callable[[DictConfig, Path], Any], job_name: str | None = None
) -> Callable[[], Any]:
    """Turn `run(cfg, out_dir)` into a Hydra entry point writing into Hydra's run directory.

    Hydra names the job (`outputs/<job>/`, `multirun/<job>/`) after the module that defines
    `run`; `job_name` names it instead (verify's `run` lives in `spvt_rl.verify.command`).
    """

    @functools.wraps(run)
    def _main(cfg: DictConfig) -> Any:
        validate(cfg)
        out_dir = Path(HydraConfig.get().runtime.output_dir)
        return run(cfg, out_dir)

    if job_name is not None:  # Hydra reads the module of the innermost wrapped function
        del _main.__wrapped__
        _main.__module__ = f"spvt_rl.{job_name}"
    return hydra.main(config_path=str(config_dir()), config_name="config", version_base="1.3")(
        _main
    )


def to_container(cfg: Any) -> Any:
    """Plain, resolved Python containers from an OmegaConf node (pass-through otherwise)."""
    if OmegaConf.is_config(cfg):
        return OmegaConf.to_container(cfg, resolve=True)
    return cfg
