"""Describe a cached artifact in a run directory: what `publish_*` does after building it."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf


def copy_into_run(artifact: Path, out_dir: Path, files: Sequence[str], cfg: DictConfig) -> None:
    """Copy the artifact's summary `files` (those it has) into `out_dir`, record the artifact's
    folder in `artifact.txt` and save the run's config, so the run directory is self-contained."""
    for name in files:
        if (artifact / name).is_file():
            shutil.copy2(artifact / name, out_dir / name)
    (out_dir / "artifact.txt").write_text(f"{artifact}\n")
    OmegaConf.save(cfg, out_dir / "config.yaml")
