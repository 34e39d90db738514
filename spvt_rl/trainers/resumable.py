"""Checkpoint save / resume shared by the SPVT trainers (`train.resume`, killed runs)."""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from spvt_rl import atomic
from spvt_rl.models.checkpoint import load_checkpoint


def trainable_copy(anchor: nn.Module) -> nn.Module:
    """The controller a trainer trains: a deep copy of the anchor in eval mode (BatchNorm
    keeps its running statistics, which bounds need) with gradients on every parameter."""
    controller = copy.deepcopy(anchor).eval()
    for p in controller.parameters():
        p.requires_grad_(True)
    return controller


def rng_states(*generators: torch.Generator) -> dict[str, Any]:
    """Global torch RNG plus the given generators' states (for checkpoints)."""
    return {"torch": torch.get_rng_state(), "generators": [g.get_state() for g in generators]}


def set_rng_states(state: Mapping[str, Any], *generators: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    for g, s in zip(generators, state["generators"], strict=True):
        g.set_state(s)


class Resumable:
    """`save()` writes `{"kind": CHECKPOINT_KIND, "trainer": state_dict()}` atomically to
    `self.checkpoint` (None: no checkpoints); `resume_from(path)` loads one back and says
    clearly when the file is another trainer's or does not fit this run's controller/config.

    Subclasses set `CHECKPOINT_KIND` and `CHECKPOINT_WHAT` (words for the error) and provide
    `state_dict` / `load_state_dict`.
    """

    CHECKPOINT_KIND: str
    CHECKPOINT_WHAT: str
    checkpoint: Path | None

    def state_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        raise NotImplementedError

    def resume_from(self, path: Path) -> bool:
        """Load `path` when it exists; True if training continues from it."""
        if not path.is_file():
            return False
        state = load_checkpoint(path, "train.resume checkpoint")
        if state.get("kind") != self.CHECKPOINT_KIND:
            raise ValueError(f"{path} is not {self.CHECKPOINT_WHAT}")
        try:
            self.load_state_dict(state["trainer"])
        except (RuntimeError, KeyError, ValueError) as err:
            raise ValueError(
                f"checkpoint {path} does not match this run's controller/config: {err}"
            ) from err
        return True

    def save(self) -> None:
        if self.checkpoint is not None:
            atomic.torch_save(
                {"kind": self.CHECKPOINT_KIND, "trainer": self.state_dict()}, self.checkpoint
            )
