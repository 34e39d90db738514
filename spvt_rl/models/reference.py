"""Loaders for the SPVT authors' released CARLA models (files are never copied into the project).

Conventions (from the release): the generator takes cat([z, (d_cm, psi_deg)]) and outputs one
8x16 image; the controller is an MLP with BatchNorm; states are centimetres and degrees. Here
both are wrapped to the project's conventions: the generator takes SI conditions (metres,
radians) and returns [B, 1, 8, 16]; the controller takes that image and returns a in [-1, 1]
(the task maps a to a steering angle, phi = a * 30 degrees).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from spvt_rl.models.checkpoint import load_state_into, read_torch_file
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator

REFERENCE_LATENT_DIM = 10
REFERENCE_LATENT_BOUND = 0.8
REFERENCE_IMAGE_SHAPE = (1, 8, 16)
# SI state (metres, radians) -> the authors' units (centimetres, degrees).
SI_TO_REFERENCE_UNITS = (100.0, 180.0 / math.pi)

GENERATOR_FILE = "mlp_generator.pth"
CONTROLLER_FILE = "pid_controller.pth"
STATES_FILE = "carla_states.pt"


def _load(path: Path) -> Any:
    return read_torch_file(path, "reference file")


def _load_into(module: nn.Module, state: Any, path: Path) -> None:
    load_state_into(module, state, path, type(module).__name__)


def reference_generator() -> MLPGenerator:
    """An untrained generator with the authors' architecture, taking SI conditions."""
    return MLPGenerator(
        REFERENCE_LATENT_DIM,
        2,
        REFERENCE_IMAGE_SHAPE,
        hidden=(256, 256, 256),
        condition_scale=SI_TO_REFERENCE_UNITS,
    )


def reference_controller() -> MLPController:
    """An untrained controller with the authors' architecture (BatchNorm, hidden 64-32-8)."""
    return MLPController(REFERENCE_IMAGE_SHAPE, 1, hidden=(64, 32, 8), batchnorm=True)


def load_reference_generator(path: str | Path) -> MLPGenerator:
    """The authors' generator in eval mode; `path` is the file or its folder."""
    path = Path(path)
    if path.is_dir():
        path = path / GENERATOR_FILE
    payload = _load(path)
    state = payload.get("generator_state_dict", payload) if isinstance(payload, dict) else payload
    gen = reference_generator()
    # The release stores only the Sequential's weights; our buffer keeps its own value.
    state = dict(state)
    state.setdefault("condition_scale", gen.condition_scale.clone())
    _load_into(gen, state, path)
    return gen.eval()


def load_reference_controller(path: str | Path) -> MLPController:
    """The authors' anchor controller in eval mode; `path` is the file or its folder."""
    path = Path(path)
    if path.is_dir():
        path = path / CONTROLLER_FILE
    ctrl = reference_controller()
    _load_into(ctrl, _load(path), path)
    return ctrl.eval()


def load_reference_states(path: str | Path) -> Tensor:
    """The authors' initial states converted to SI, [N, 2] (metres, radians)."""
    path = Path(path)
    if path.is_dir():
        path = path / STATES_FILE
    states = _load(path)
    if not isinstance(states, Tensor) or states.ndim != 2 or states.shape[1] != 2:
        raise ValueError(f"{path} must hold a float tensor [N, 2] of (d_cm, psi_deg)")
    if not torch.isfinite(states).all():
        raise ValueError(f"{path} contains NaN or infinite states")
    scale = torch.tensor(SI_TO_REFERENCE_UNITS, dtype=states.dtype)
    return states / scale
