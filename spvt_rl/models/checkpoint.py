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

from spvt_rl import atomic
from spvt_rl.models.cnn_generator import CNNGenerator
from spvt_rl.models.controller import MLPController
from spvt_rl.models.diffusion import DiffusionGenerator
from spvt_rl.models.generator import AdditiveLatentGenerator, MLPGenerator

FORMAT = "spvt-rl/1"

_BUILDERS: dict[str, Callable[..., nn.Module]] = {
    "mlp_generator": MLPGenerator,
    "cnn_generator": CNNGenerator,
    "additive_generator": AdditiveLatentGenerator,
    "diffusion_generator": DiffusionGenerator,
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
    """Write weights + architecture (+ JSON-like extras such as metrics) to `path` (atomic)."""
    payload = {"format": FORMAT, "arch": dict(arch), "state_dict": module.state_dict(), **extras}
    return atomic.torch_save(payload, path)


def _torch_reason(err: BaseException) -> str:
    """What torch found wrong with a file, without its advice to load with weights_only=False
    (which would run code from the file)."""
    text = str(err)
    marker = "WeightsUnpickler error:"
    if marker in text:
        detail = text.split(marker, 1)[1].strip().split("\n\n", 1)[0].strip()
        detail = detail.split(". ", 1)[0].rstrip(".")  # the fact, not torch's advice
        return f"torch's weights-only reader refused it ({detail})"
    first = text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return f"{type(err).__name__}: {first}"


def read_torch_file(path: str | Path, what: str = "checkpoint") -> Any:
    """`torch.load(path, weights_only=True)` on CPU. A missing file, or one that is not a
    weights-only torch file (another format, truncated, pickled code), raises an error that
    names the file and what was expected."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError, RuntimeError (zip reader), EOFError, ...
        raise ValueError(
            f"{path} is not a readable {what}: expected a file written by torch.save that holds "
            f"only tensors and plain containers (spvt-rl never runs code from a file); "
            f"{_torch_reason(err)}"
        ) from None


def load_checkpoint(path: str | Path, what: str = "checkpoint") -> dict[str, Any]:
    """Read a checkpoint file safely (weights only, mapped to CPU); it must hold a dict."""
    payload = read_torch_file(path, what)
    if not isinstance(payload, dict):
        raise ValueError(
            f"{path} is not a {what}: expected a dict (an spvt-rl checkpoint or a state dict), "
            f"got {type(payload).__name__}"
        )
    return payload


def _shape(value: Any) -> str:
    return str(list(value.shape)) if isinstance(value, torch.Tensor) else type(value).__name__


def _listed(keys: list[str], most: int = 4) -> str:
    more = f" and {len(keys) - most} more" if len(keys) > most else ""
    return ", ".join(keys[:most]) + more


def describe_mismatch(module: nn.Module, state: Mapping[str, Any]) -> str:
    """Expected vs found for a state dict that does not fit `module`: missing and unexpected
    keys, differing shapes, and the first tensors of each side."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [str(k) for k in state if k not in expected]
    shapes = [
        f"{k} {_shape(state[k])} in the file vs {_shape(v)}"
        for k, v in expected.items()
        if k in state and _shape(state[k]) != _shape(v)
    ]
    parts = []
    if missing:
        parts.append(f"missing {len(missing)} tensor(s): {_listed(missing)}")
    if unexpected:
        parts.append(f"unexpected {len(unexpected)} key(s): {_listed(unexpected)}")
    if shapes:
        parts.append(f"different shapes: {_listed(shapes, 3)}")
    want = _listed([f"{k} {_shape(v)}" for k, v in expected.items()], 3)
    found = _listed([f"{k} {_shape(v)}" for k, v in state.items()], 3) or "nothing"
    return f"{'; '.join(parts)}. Expected {want}; the file holds {found}"


def load_state_into(module: nn.Module, state: Any, path: str | Path, arch: Any) -> None:
    """`module.load_state_dict(state, strict=True)`; a mismatch raises a ValueError that names
    the file and the architecture expected vs found."""
    if not isinstance(state, Mapping):
        raise ValueError(f"{path}: expected a state dict for {arch}, got {type(state).__name__}")
    try:
        module.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, KeyError) as err:
        raise ValueError(
            f"checkpoint {path} does not match the expected architecture {arch}: "
            f"{describe_mismatch(module, state)}"
        ) from err


def load_module(
    path: str | Path,
    fallback_arch: Mapping[str, Any] | None = None,
    *,
    eval_mode: bool = True,
    what: str = "checkpoint",
) -> nn.Module:
    """Rebuild and load a module from `path`.

    spvt-rl checkpoints carry their architecture; a bare state dict needs `fallback_arch`.
    Any mismatch between weights and architecture raises a ValueError naming the file.
    """
    payload = load_checkpoint(path, what)
    if payload.get("format") == FORMAT:
        if "arch" not in payload or "state_dict" not in payload:
            raise ValueError(f"{path}: an {FORMAT} checkpoint needs 'arch' and 'state_dict'")
        arch, state = payload["arch"], payload["state_dict"]
    elif fallback_arch is not None:
        arch, state = fallback_arch, payload
    else:
        raise ValueError(
            f"{path} is a bare state dict; say which architecture it has (fallback_arch)"
        )
    try:
        module = build_module(arch)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: architecture {dict(arch)} cannot be built ({err})") from err
    load_state_into(module, state, path, dict(arch))
    return module.eval() if eval_mode else module
