"""`python -m spvt_rl.collect task=lane data.n=20000`: build (or reuse) a task's image-state set.

Renders `data.n` images with the task's MuJoCo camera (or imports `data.source=folder
data.path=DIR`) into the cached `dataset` stage, then copies the preview grid into the run
directory and writes `collect.md` (what, where, how fast).
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from spvt_rl.artifacts.dataset import publish_dataset
from spvt_rl.config import hydra_command


def run(cfg: DictConfig, out_dir: Path) -> Path:
    """Build or reuse the dataset of `cfg`; returns its folder."""
    return publish_dataset(cfg, out_dir)


main = hydra_command(run)

if __name__ == "__main__":
    main()
