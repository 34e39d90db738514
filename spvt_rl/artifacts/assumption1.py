"""The empirical check of Assumption 1, stored in the generator artifact.

For every held-out real image o = h(s, omega) of the generator's dataset (never seen in training)
projected Adam with restarts searches the latent box for the z minimising ||o - g(s, z)||
(`trainers/inversion.py`). The summary (mean/max MSE, L-inf and L2 residual quantiles) is saved
as `assumption1.json` inside the generator's artifact folder; its `epsilon_linf` (the largest
L-inf residual) is what `verify.image_eps=auto` widens generated images by.

`invert.latent_dims=[2,4,6,8,10,16,32,64]` trains (or reuses) one generator per latent size and
writes `mse_vs_latent_dim.csv/png`, the paper's Assumption-1 figure.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from spvt_rl import atomic
from spvt_rl.artifacts.generator import (
    ASSUMPTION1_FILE,
    ENCODER_FILE,
    GENERATOR_FILE,
    HELDOUT_FILE,
    generator_artifact,
    load_generator_data,
    resolve_latent_dim,
)
from spvt_rl.config import to_container
from spvt_rl.models.checkpoint import load_module
from spvt_rl.reports.assumption1 import plot_mse_vs_latent_dim, write_latent_table, write_per_image
from spvt_rl.runtime import make_generator, resolve_device, torch_threads
from spvt_rl.tasks import make_task
from spvt_rl.tasks.base import Task
from spvt_rl.trainers.inversion import InversionSettings, invert_latents

log = logging.getLogger(__name__)

_SETTING_KEYS = ("restarts", "steps", "lr", "encoder_init", "max_images")


def _settings(cfg: DictConfig) -> dict[str, Any]:
    """The invert settings a stored summary must match to be reused."""
    inv = to_container(cfg.invert)
    return {k: inv.get(k) for k in _SETTING_KEYS} | {"seed": int(cfg.seed)}


def assess_generator(
    cfg: DictConfig, task: Task, artifact: Path, *, force: bool = False
) -> tuple[dict[str, Any], dict[str, torch.Tensor] | None]:
    """Invert the held-out images of one generator artifact and store `assumption1.json` there.

    Reuses an existing `assumption1.json` computed with the same invert settings (says so).
    Returns (summary, per-image tensors or None when reused).
    """
    artifact = Path(artifact)
    target = artifact / ASSUMPTION1_FILE
    settings = _settings(cfg)
    if target.is_file() and not force:
        cached = json.loads(target.read_text())
        if cached.get("settings") == settings:
            log.info(f"invert: reusing {target}")
            return cached, None

    device = resolve_device(cfg.device)
    generator = load_module(artifact / GENERATOR_FILE).to(device)
    has_encoder = (artifact / ENCODER_FILE).is_file()  # a diffusion generator has none
    use_encoder = settings["encoder_init"] and has_encoder
    encoder = load_module(artifact / ENCODER_FILE).to(device) if use_encoder else None
    heldout = torch.load(artifact / HELDOUT_FILE, weights_only=True)
    data = load_generator_data(cfg, task)
    if settings["max_images"] is not None:
        heldout = heldout[: int(settings["max_images"])]
    images = data["images"][heldout].float().to(device)
    conditions = task.condition(data["states"][heldout].float()).to(device)
    latent_dim = int(generator.latent_dim)
    bound = float(task.latent_bound)
    init = None
    if encoder is not None:
        with torch.no_grad():
            init = torch.cat(
                [
                    encoder(images[i : i + 4096], conditions[i : i + 4096])
                    for i in range(0, len(images), 4096)
                ]
            )
    t0 = time.perf_counter()
    with torch_threads(cfg.invert.get("threads")):
        result = _invert(cfg, settings, generator, images, conditions, latent_dim, bound, init)
    summary: dict[str, Any] = result.summary()
    summary.update(
        {
            "task": task.name,
            "latent_dim": latent_dim,
            "latent_bound": bound,
            "norm": "pixels in [-1, 1]; epsilon_linf = max over held-out images of ||o - g(s, z*)||_inf",
            "seconds": round(time.perf_counter() - t0, 2),
            "generator": str(artifact),
            "settings": settings,
        }
    )
    atomic.write_text(target, json.dumps(summary, indent=2) + "\n")
    per_image = {
        "index": heldout,
        "mse": result.mse.cpu(),
        "linf": result.linf.cpu(),
        "l2": result.l2.cpu(),
    }
    return summary, per_image


def _invert(cfg, settings, generator, images, conditions, latent_dim, bound, init):
    """Projected Adam with restarts over the latent box (`trainers.inversion`)."""
    return invert_latents(
        generator,
        images,
        conditions,
        latent_dim,
        bound,
        InversionSettings(
            restarts=int(settings["restarts"]),
            steps=int(settings["steps"]),
            lr=float(settings["lr"]),
            chunk=int(cfg.invert.chunk),
        ),
        init=init,
        rng=make_generator(int(cfg.seed) + 7),
        progress=bool(cfg.invert.progress),
    )


def epsilon_for_generator(
    cfg: DictConfig, latent_dim: int | None = None, *, build: bool = True
) -> float:
    """Assumption 1's L-inf epsilon of the configured generator (`assumption1.json`).

    Runs the inversion first when the file is missing and `build` is true.
    """
    task = make_task(cfg.task)
    artifact = generator_artifact(cfg, latent_dim)
    target = artifact / ASSUMPTION1_FILE
    if not target.is_file():
        if not build:
            raise FileNotFoundError(f"{target} does not exist; run python -m spvt_rl.invert")
        assess_generator(cfg, task, artifact)
    return float(json.loads(target.read_text())["epsilon_linf"])


def publish_assumption1(cfg: DictConfig, out_dir: Path) -> list[dict[str, Any]]:
    """Assumption-1 summaries for the configured generator or a sweep of latent sizes, copied
    into the run directory `out_dir` (the body of `python -m spvt_rl.invert`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    task = make_task(cfg.task)
    if task.pretrained_generator() is not None:
        raise ValueError(
            f"task {task.name} ships a generator but no real held-out images to invert; "
            "run invert on a task with a camera"
        )
    dims = cfg.invert.latent_dims
    sweep = dims is not None
    dims = [int(d) for d in dims] if sweep else [resolve_latent_dim(cfg, task)]
    rows = []
    for dim in dims:
        t0 = time.perf_counter()
        log_dir = out_dir / f"latent_{dim}" if sweep else out_dir
        artifact = generator_artifact(cfg, latent_dim=dim, log_dir=log_dir)
        summary, per_image = assess_generator(cfg, task, artifact)
        rows.append(summary)
        name = f"assumption1_latent{dim}" if sweep else "assumption1"
        (out_dir / f"{name}.json").write_text(json.dumps(summary, indent=2) + "\n")
        if per_image is not None:
            write_per_image(out_dir / f"{name}_per_image.csv", per_image)
        log.info(
            f"invert {task.name} latent_dim={dim}: MSE mean {summary['mse_mean']:.5f} "
            f"max {summary['mse_max']:.5f}; L-inf residual q95 {summary['linf_q95']:.3f} "
            f"max (epsilon) {summary['epsilon_linf']:.3f} ({time.perf_counter() - t0:.1f} s)"
        )
    write_latent_table(out_dir / "mse_vs_latent_dim.csv", rows)
    if len(rows) > 1:
        plot_mse_vs_latent_dim(out_dir / "mse_vs_latent_dim.png", rows, task.name)
    OmegaConf.save(cfg, out_dir / "config.yaml")
    return rows
