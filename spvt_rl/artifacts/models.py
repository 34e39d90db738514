"""The models a command works on: the task's generator and anchor (shipped, given as a file, or
the cached stages), controllers named on the command line, and controller checkpoints.

`verify.image_eps=auto` is resolved here too: it reads `assumption1.json` in the generator's
artifact folder.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from torch import nn

from spvt_rl.artifacts.anchor import ANCHOR_FILE, ensure_anchor
from spvt_rl.artifacts.generator import ASSUMPTION1_FILE, ensure_generator
from spvt_rl.config import to_container
from spvt_rl.models.checkpoint import load_checkpoint, load_module, load_state_into, save_checkpoint
from spvt_rl.tasks.base import Task
from spvt_rl.verify.reach import check_controller_output, check_model_shapes

log = logging.getLogger(__name__)

ANCHOR = "anchor"


# ---- models --------------------------------------------------------------------------------------
def load_models(
    cfg: DictConfig, task: Task, need_anchor: bool = True
) -> tuple[nn.Module, nn.Module | None]:
    """(generator, anchor) for the task: `verify.generator` (a checkpoint path) when set, else
    its released models when it ships them (`task.pretrained_*`), otherwise the cached pipeline
    stages (fit_generator / pretrain)."""
    path = (cfg.get("verify") or {}).get("generator")
    generator = load_generator_file(path, task) if path else task.pretrained_generator()
    if generator is None:
        generator = ensure_generator(cfg)
    check_model_shapes(task, generator, generator_name=str(path) if path else None)
    anchor = None
    if need_anchor:
        anchor = task.pretrained_anchor()
        if anchor is None:
            anchor = ensure_anchor(cfg)
    return generator, anchor


def load_generator_file(path: str | Path, task: Task) -> nn.Module:
    """A generator checkpoint as `fit_generator` saves it (`verify.generator=.../generator.pt`);
    its folder becomes `artifact_dir`, so `verify.image_eps=auto` reads assumption1.json there."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"verify.generator: file not found: {path}")
    generator = load_module(path)
    latent_dim = getattr(generator, "latent_dim", task.latent_dim)
    if int(latent_dim) != task.latent_dim:
        raise ValueError(
            f"verify.generator {path} has latent size {latent_dim}, task {task.name!r} "
            f"{task.latent_dim}; pass the matching size (+task.params.latent_dim={latent_dim})"
        )
    generator.artifact_dir = path.parent
    generator.latent_bound = float(task.latent_bound)
    return generator


def generator_artifact_dir(task: Task, generator: nn.Module) -> Path | None:
    """Where the generator came from: `generator.artifact_dir` if the stage set it, else the
    task's reference folder."""
    for candidate in (
        getattr(generator, "artifact_dir", None),
        getattr(task, "reference_dir", None),
    ):
        if candidate is not None:
            return Path(candidate)
    return None


def resolve_image_eps(value: Any, task: Task, generator: nn.Module) -> float:
    """A number, or `auto`: `epsilon_linf` from assumption1.json next to the generator."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        folder = generator_artifact_dir(task, generator)
        path = None if folder is None else folder / ASSUMPTION1_FILE
        if path is None or not path.is_file():
            raise FileNotFoundError(
                f"verify.image_eps=auto needs {ASSUMPTION1_FILE} (key epsilon_linf) next to the "
                f"generator ({path or 'generator location unknown'}); run the Assumption-1 "
                "stage first or pass a number"
            )
        data = json.loads(path.read_text())
        if "epsilon_linf" not in data:
            raise ValueError(f"{path} has no key 'epsilon_linf'")
        value = data["epsilon_linf"]
    try:
        eps = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"verify.image_eps must be a number or 'auto', got {value!r}") from None
    if not math.isfinite(eps) or eps < 0:
        raise ValueError(f"verify.image_eps must be a finite number >= 0, got {eps}")
    return eps


def fallback_arch(cfg: DictConfig, task: Task) -> dict | None:
    """The controller architecture for bare state-dict checkpoints: the task's anchor's, else
    the configured MLP's (None when neither is known)."""
    arch = getattr(task, "anchor_architecture", None)
    if callable(arch):
        return arch()
    ctrl = to_container(cfg.get("controller")) or {}
    if ctrl.get("kind") == "mlp":
        params = {k: v for k, v in ctrl.items() if k in ("hidden", "batchnorm")}
        return {
            "kind": "mlp_controller",
            "image_shape": list(task.image_shape),
            "action_dim": task.action_dim,
            **params,
        }
    return None


# name=path, or name:path with a name of 2+ characters (so that C:\... stays a path)
_DRIVE_LIKE = re.compile(r"^[A-Za-z]:")
_NAMED_SPEC = re.compile(r"^(?:([A-Za-z_][\w.-]*)\s*=|([A-Za-z_][\w.-]+)\s*:)\s*(.+)$")


def parse_controller_specs(specs: Sequence[str] | None) -> list[tuple[str, str | None]]:
    """`[anchor, name=path, name:path, path]` -> [(name, path or None for the task's anchor)].

    On the command line `name=path` needs quotes (`'verify.controllers=[anchor,"b=x.pt"]'`);
    `name:path` does not. A bare path is named after its file stem.
    """
    specs = list(specs or [])
    if not specs:
        return [(ANCHOR, None)]
    out: list[tuple[str, str | None]] = []
    for spec in specs:
        spec = str(spec).strip()
        named = _NAMED_SPEC.match(spec)
        if spec == ANCHOR:
            out.append((ANCHOR, None))
        elif named:
            out.append((named.group(1) or named.group(2), named.group(3).strip()))
        elif "=" in spec:
            raise ValueError(f"verify.controllers entry {spec!r}: expected name=path")
        else:
            out.append((Path(spec).stem, spec))
    names = [n for n, _ in out]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"verify.controllers: duplicate controller names {dupes}; use name=path")
    return out


def _refuse_drive_letter_spec(path: str) -> None:
    """`d:/x.pt` reads as a path on drive d: (names before ':' need two or more characters);
    where no such file exists, say so instead of a bare "not found"."""
    if _DRIVE_LIKE.match(path) and not Path(path).is_file():
        raise FileNotFoundError(
            f"controller checkpoint not found: {path}. A one-letter name before ':' reads as a "
            f"Windows drive letter, so this entry is a path; name the controller with two or "
            f"more characters ({path[0]}{path[0]}:{path[2:]}) or write name=path"
        )


def load_controllers(
    cfg: DictConfig, task: Task, specs: Sequence[str] | None, anchor: nn.Module | None
) -> dict[str, nn.Module]:
    """Controllers by name (see `parse_controller_specs`), each checked against the task
    before any heavy work: its checkpoint, its input and output shapes, and an output bounded
    to the task's action range."""
    out: dict[str, nn.Module] = {}
    for name, path in parse_controller_specs(specs):
        if path is None:
            if anchor is None:
                raise ValueError("the task's anchor controller was requested but not loaded")
            controller, label = anchor, name
        else:
            _refuse_drive_letter_spec(path)
            controller = load_module(
                path, fallback_arch=fallback_arch(cfg, task), what="controller checkpoint"
            )
            label = f"{name} ({path})"
        check_model_shapes(task, controller=controller, controller_name=label)
        check_controller_output(controller, task, label)
        out[name] = controller
    return out


# ---- trained controllers -----------------------------------------------------------------------
def anchor_arch(task: Task, anchor: nn.Module, cfg: DictConfig) -> dict[str, Any] | None:
    """The anchor's architecture (the trained controller has the same)."""
    folder = getattr(anchor, "artifact_dir", None)
    if folder is not None:
        payload = load_checkpoint(Path(folder) / ANCHOR_FILE)
        if "arch" in payload:
            return dict(payload["arch"])
    return fallback_arch(cfg, task)


def load_initial_controller(controller: nn.Module, path: Path) -> None:
    """Start training from a controller checkpoint (e.g. an earlier run's controller.pt)."""
    payload = load_checkpoint(path, "train.init controller checkpoint")
    state = payload.get("state_dict", payload)
    load_state_into(controller, state, path, f"{type(controller).__name__} (the anchor's)")
    log.info(f"train: starting from {path} instead of the anchor")


def save_controller(
    path: Path, controller: nn.Module, task: Task, anchor: nn.Module, cfg: DictConfig
) -> Path:
    """The controller with its architecture (a bare state dict when none is known)."""
    arch = anchor_arch(task, anchor, cfg)
    if arch is not None:
        return save_checkpoint(path, controller, arch, task=task.name)
    torch.save(controller.state_dict(), path)
    return path
