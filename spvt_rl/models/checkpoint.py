"""Self-describing checkpoints: weights plus the architecture needed to rebuild the module.

A checkpoint is a dict {"format": "spvt-rl/1", "arch": {...}, "state_dict": {...}, ...extras}.
`arch["kind"]` selects a builder registered below; other keys are its constructor arguments.
A bare state dict (like the authors' release) is accepted when the caller supplies the
architecture it must match.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from spvt_rl.models.cnn_generator import CNNGenerator
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import AdditiveLatentGenerator, MLPGenerator

FORMAT = "spvt-rl/1"

_BUILDERS: dict[str, Callable[..., nn.Module]] = {
    "mlp_generator": MLPGenerator,
    "cnn_generator": CNNGenerator,
    "additive_generator": AdditiveLatentGenerator,
    "mlp_controller": MLPController,
}


def register_architecture(kind: str, builder: Callable[..., nn.Module]) -> None:
    """Make `build_module({"kind": kind, ...})` call `builder(**rest)`."""
    _BUILDERS[kind] = builder


def build_module(arch: Mapping[str, Any]) -> nn.Module:
    """Instantiate the module an architecture dict describes."""
    arch = dict(arch)
    kind = arch.pop("kind", None)
    if kind not in _BUILDERS:
        raise ValueError(f"unknown architecture kind {kind!r}; known: {sorted(_BUILDERS)}")
    return _BUILDERS[kind](**arch)


def save_checkpoint(
    path: str | Path, module: nn.Module, arch: Mapping[str, Any], **extras: Any
) -> Path:
    """Write weights + architecture (+ JSON-like extras such as metrics) to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "arch": dict(arch), "state_dict": module.state_dict(), **extras}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint file safely (weights only, mapped to CPU)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict):
        raise ValueError(f"{path} is not a checkpoint dict (got {type(payload).__name__})")
    return payload


def load_module(
    path: str | Path, fallback_arch: Mapping[str, Any] | None = None, *, eval_mode: bool = True
) -> nn.Module:
    """Rebuild and load a module from `path`.

    spvt-rl checkpoints carry their architecture; a bare state dict needs `fallback_arch`.
    Any mismatch between weights and architecture raises a ValueError naming the file.
    """
    payload = load_checkpoint(path)
    if payload.get("format") == FORMAT:
        arch, state = payload["arch"], payload["state_dict"]
    elif fallback_arch is not None:
        arch, state = fallback_arch, payload
    else:
        raise ValueError(
            f"{path} is a bare state dict; say which architecture it has (fallback_arch)"
        )
    module = build_module(arch)
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(
            f"checkpoint {path} does not match architecture {dict(arch)}: {err}"
        ) from err
    return module.eval() if eval_mode else module
